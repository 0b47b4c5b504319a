"""Durable federation state: SQLite for records and the update journal, files for models.

The server process keeps nothing that matters only in memory: model versions (with hashes),
the round counter, strategy state and the journal of accepted updates are all here, so a
``kill -9`` at any moment loses nothing that was acknowledged. An accepted update is journaled
as the bytes the client sent (compressed encodings stay compressed), in a reusable slot file
(:mod:`fedvru.server.slots`) written outside any lock, then recorded by a row naming the slot
and the length; concurrent rows share one transaction and one fsync (group commit). A slot's
data is durable before the row that refers to it is committed, and a slot is reused only once
the round of its row is closed.
"""

from __future__ import annotations

import json
import sqlite3
import threading
import time
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import torch

from fedvru.common.codec import decode_state, encode_state, state_sha256
from fedvru.proto import tensor_pb2
from fedvru.server.slots import SlotFiles, overwrite, read_prefix

SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS models (
    version INTEGER PRIMARY KEY, sha256 TEXT NOT NULL, round INTEGER NOT NULL, created_unix REAL NOT NULL,
    model_bytes INTEGER NOT NULL, strategy_bytes INTEGER);
CREATE TABLE IF NOT EXISTS clients (
    client_id TEXT PRIMARY KEY, num_train_examples INTEGER NOT NULL, num_test_examples INTEGER NOT NULL,
    domain TEXT NOT NULL, encodings TEXT NOT NULL, registered_unix REAL NOT NULL, left INTEGER NOT NULL DEFAULT 0);
CREATE TABLE IF NOT EXISTS rounds (
    round INTEGER NOT NULL, attempt INTEGER NOT NULL, phase TEXT NOT NULL,
    model_version INTEGER NOT NULL, results_wanted INTEGER NOT NULL, deadline_unix REAL NOT NULL,
    started_unix REAL NOT NULL, closed_unix REAL, stats TEXT NOT NULL DEFAULT '{}',
    PRIMARY KEY (round, attempt));
CREATE TABLE IF NOT EXISTS tasks (
    task_id TEXT PRIMARY KEY, round INTEGER NOT NULL, attempt INTEGER NOT NULL, kind TEXT NOT NULL,
    client_id TEXT NOT NULL, model_version INTEGER NOT NULL);
CREATE TABLE IF NOT EXISTS updates (
    task_id TEXT PRIMARY KEY REFERENCES tasks(task_id), client_id TEXT NOT NULL, round INTEGER NOT NULL,
    attempt INTEGER NOT NULL, num_examples INTEGER NOT NULL, train_loss REAL, bytes_up INTEGER NOT NULL,
    accepted_unix REAL NOT NULL, journal_slot INTEGER NOT NULL);
CREATE TABLE IF NOT EXISTS evaluations (
    task_id TEXT PRIMARY KEY REFERENCES tasks(task_id), client_id TEXT NOT NULL, round INTEGER NOT NULL,
    num_examples INTEGER NOT NULL, ade_m REAL NOT NULL, fde_m REAL NOT NULL, loss REAL NOT NULL);
"""
# PRAGMA user_version of the schema above; folders of older versions are refused, not guessed at.
SCHEMA_VERSION = 2

PHASE_FIT = "fit"
PHASE_EVALUATE = "evaluate"
PHASE_DONE = "done"
PHASE_FAILED = "failed"
OPEN_PHASES = (PHASE_FIT, PHASE_EVALUATE)

# The meta key of the privacy state (fedvru.server.privacy) committed with each model under DP.
PRIVACY_STATE_KEY = "privacy_state"

# Model versions live in a ring of this many files, each overwritten in place (see
# fedvru.server.slots): the latest version is all a restart needs, the others are history.
KEEP_MODEL_FILES = 5


@dataclass(frozen=True)
class ClientRecord:
    client_id: str
    num_train_examples: int
    num_test_examples: int
    domain: str
    encodings: tuple[int, ...]


@dataclass(frozen=True)
class TaskRecord:
    task_id: str
    round: int
    attempt: int
    kind: str
    client_id: str
    model_version: int


@dataclass(frozen=True)
class AcceptedUpdate:
    task_id: str
    client_id: str
    num_examples: int
    train_loss: float | None
    bytes_up: int


@dataclass(frozen=True)
class EvaluationRecord:
    task_id: str
    client_id: str
    num_examples: int
    ade_m: float
    fde_m: float
    loss: float


@dataclass
class _QueuedRow:
    """One row a caller waits to see committed, in a transaction it may share with others."""

    statement: str
    params: tuple[object, ...]
    done: bool = False
    error: sqlite3.Error | None = None


@dataclass
class RoundRecord:
    round: int
    attempt: int
    phase: str
    model_version: int
    results_wanted: int
    deadline_unix: float
    started_unix: float
    closed_unix: float | None
    stats: dict[str, object] = field(default_factory=dict)


@dataclass(frozen=True)
class ModelSnapshot:
    version: int
    sha256: str
    round: int
    state: dict[str, torch.Tensor]
    model_name: str
    model_hparams_json: str


class StateStore:
    """The SQLite-backed store of one federation run (thread-safe)."""

    def __init__(self, state_dir: Path) -> None:
        self.state_dir = Path(state_dir)
        self._models_dir = self.state_dir / "models"
        self._updates_dir = self.state_dir / "updates"
        for folder in (self._models_dir, self._updates_dir):
            folder.mkdir(parents=True, exist_ok=True)
        self._lock = threading.RLock()
        self._group_cond = threading.Condition()
        self._group_pending: list[_QueuedRow] = []
        self._group_flushing = False
        self._db = sqlite3.connect(self.state_dir / "federation.sqlite3", check_same_thread=False, isolation_level=None)
        self._db.execute("PRAGMA journal_mode=WAL")
        self._db.execute("PRAGMA synchronous=FULL")
        self._create_schema()
        busy = self._query(
            "SELECT u.journal_slot FROM updates u JOIN rounds r ON u.round=r.round AND u.attempt=r.attempt "
            "WHERE r.phase=?",
            (PHASE_FIT,),
        )
        self._slots = SlotFiles(self._updates_dir, in_use=(slot for (slot,) in busy))

    def _create_schema(self) -> None:
        version = self._db.execute("PRAGMA user_version").fetchone()[0]
        has_tables = self._db.execute("SELECT COUNT(*) FROM sqlite_master WHERE type='table'").fetchone()[0] > 0
        if version > SCHEMA_VERSION or (has_tables and version < SCHEMA_VERSION):
            raise RuntimeError(
                f"state folder {self.state_dir} has schema version {version}; this fedvru reads version "
                f"{SCHEMA_VERSION} only: finish that run with the fedvru that started it, or use another state_dir"
            )
        self._db.executescript(SCHEMA)
        self._db.execute(f"PRAGMA user_version={SCHEMA_VERSION}")

    def close(self) -> None:
        with self._lock:
            self._db.close()

    @contextmanager
    def _transaction(self) -> Iterator[sqlite3.Connection]:
        with self._lock:
            self._db.execute("BEGIN IMMEDIATE")
            try:
                yield self._db
            except BaseException:
                self._db.execute("ROLLBACK")
                raise
            self._db.execute("COMMIT")

    def _query(self, sql: str, params: tuple[object, ...] = ()) -> list[tuple]:
        with self._lock:
            return self._db.execute(sql, params).fetchall()

    # -- models -------------------------------------------------------------------------

    def _model_path(self, version: int) -> Path:
        return self._models_dir / f"model-{version % KEEP_MODEL_FILES}.bin"

    def _strategy_path(self, version: int) -> Path:
        return self._models_dir / f"strategy-{version % KEEP_MODEL_FILES}.bin"

    @staticmethod
    def _write_tensors(path: Path, state: Mapping[str, torch.Tensor], **fields: object) -> bytes:
        payload = tensor_pb2.ModelState(tensors=encode_state(state, tensor_pb2.ENCODING_RAW), **fields).SerializeToString()
        overwrite(path, payload)
        return payload

    def _model_row(self, version: int) -> tuple[str, int, int, int | None]:
        rows = self._query("SELECT sha256, round, model_bytes, strategy_bytes FROM models WHERE version=?", (version,))
        if not rows:
            raise RuntimeError(f"state folder {self.state_dir} has no model version {version}")
        return rows[0]

    def initialize(self, model_name: str, model_hparams_json: str, state: Mapping[str, torch.Tensor]) -> None:
        """Record the run's model and version 0, unless the state folder already has a run."""
        existing = dict(self._query("SELECT key, value FROM meta"))
        if existing:
            if (existing["model_name"], existing["model_hparams_json"]) != (model_name, model_hparams_json):
                raise ValueError(
                    f"state folder {self.state_dir} holds a run of model {existing['model_name']} "
                    f"{existing['model_hparams_json']}, not {model_name} {model_hparams_json}; use another state_dir"
                )
            return
        digest = state_sha256(state)
        payload = self._write_tensors(
            self._model_path(0), state, version=0, sha256=digest, model_name=model_name, model_hparams_json=model_hparams_json
        )
        with self._transaction() as db:
            db.executemany(
                "INSERT INTO meta VALUES (?, ?)", [("model_name", model_name), ("model_hparams_json", model_hparams_json)]
            )
            db.execute("INSERT INTO models VALUES (0, ?, 0, ?, ?, NULL)", (digest, time.time(), len(payload)))

    def _latest_version(self) -> int:
        return int(self._query("SELECT MAX(version) FROM models")[0][0])

    def latest_model(self) -> ModelSnapshot:
        version = self._latest_version()
        digest, round_number, model_bytes, _ = self._model_row(version)
        message = tensor_pb2.ModelState.FromString(read_prefix(self._model_path(version), model_bytes))
        state = decode_state(message.tensors)
        if state_sha256(state) != digest:
            raise RuntimeError(f"model file of version {version} does not match its recorded hash {digest}")
        return ModelSnapshot(version, digest, round_number, state, message.model_name, message.model_hparams_json)

    def strategy_state(self, version: int) -> dict[str, torch.Tensor]:
        num_bytes = self._model_row(version)[3]
        if num_bytes is None:
            return {}
        return decode_state(tensor_pb2.ModelState.FromString(read_prefix(self._strategy_path(version), num_bytes)).tensors)

    def model_file_bytes(self, version: int) -> bytes:
        """The serialized ModelState of one of the last KEEP_MODEL_FILES versions, as stored."""
        if version <= self._latest_version() - KEEP_MODEL_FILES:
            raise RuntimeError(f"model version {version} was overwritten; the last {KEEP_MODEL_FILES} versions are kept")
        return read_prefix(self._model_path(version), self._model_row(version)[2])

    # -- clients ------------------------------------------------------------------------

    def save_client(self, client: ClientRecord) -> None:
        """Durable on return; registrations arriving together share one commit (a fleet registers at once)."""
        self._commit_grouped(
            "INSERT INTO clients VALUES (?, ?, ?, ?, ?, ?, 0) ON CONFLICT(client_id) DO UPDATE SET "
            "num_train_examples=excluded.num_train_examples, num_test_examples=excluded.num_test_examples, "
            "domain=excluded.domain, encodings=excluded.encodings, left=0",
            (
                client.client_id,
                client.num_train_examples,
                client.num_test_examples,
                client.domain,
                json.dumps(list(client.encodings)),
                time.time(),
            ),
        )

    def mark_left(self, client_id: str) -> None:
        with self._transaction() as db:
            db.execute("UPDATE clients SET left=1 WHERE client_id=?", (client_id,))

    def clients(self) -> dict[str, ClientRecord]:
        rows = self._query(
            "SELECT client_id, num_train_examples, num_test_examples, domain, encodings FROM clients WHERE left=0"
        )
        return {row[0]: ClientRecord(row[0], row[1], row[2], row[3], tuple(json.loads(row[4]))) for row in rows}

    # -- rounds -------------------------------------------------------------------------

    def open_round(self, record: RoundRecord, tasks: list[TaskRecord]) -> None:
        with self._transaction() as db:
            db.execute(
                "INSERT INTO rounds VALUES (?, ?, ?, ?, ?, ?, ?, NULL, ?)",
                (
                    record.round,
                    record.attempt,
                    record.phase,
                    record.model_version,
                    record.results_wanted,
                    record.deadline_unix,
                    record.started_unix,
                    json.dumps(record.stats),
                ),
            )
            self._insert_tasks(db, tasks)

    @staticmethod
    def _insert_tasks(db: sqlite3.Connection, tasks: list[TaskRecord]) -> None:
        db.executemany(
            "INSERT INTO tasks VALUES (?, ?, ?, ?, ?, ?)",
            [(t.task_id, t.round, t.attempt, t.kind, t.client_id, t.model_version) for t in tasks],
        )

    def start_evaluation(self, record: RoundRecord, tasks: list[TaskRecord]) -> None:
        with self._transaction() as db:
            db.execute(
                "UPDATE rounds SET phase=?, deadline_unix=?, results_wanted=? WHERE round=? AND attempt=?",
                (PHASE_EVALUATE, record.deadline_unix, record.results_wanted, record.round, record.attempt),
            )
            self._insert_tasks(db, tasks)

    def _round_from_row(self, row: tuple) -> RoundRecord:
        return RoundRecord(*row[:8], stats=json.loads(row[8]))

    def open_round_record(self) -> RoundRecord | None:
        placeholders = ",".join("?" for _ in OPEN_PHASES)
        rows = self._query(f"SELECT * FROM rounds WHERE phase IN ({placeholders})", OPEN_PHASES)
        if len(rows) > 1:
            raise RuntimeError(f"state folder {self.state_dir} has {len(rows)} open rounds; it is corrupt")
        return self._round_from_row(rows[0]) if rows else None

    def completed_rounds(self) -> int:
        return int(self._query("SELECT COALESCE(MAX(round), 0) FROM rounds WHERE phase=?", (PHASE_DONE,))[0][0])

    def failed_attempts(self, round_number: int) -> int:
        return int(self._query("SELECT COUNT(*) FROM rounds WHERE round=? AND phase=?", (round_number, PHASE_FAILED))[0][0])

    def tasks(self, round_number: int, attempt: int, kind: str) -> list[TaskRecord]:
        rows = self._query(
            "SELECT * FROM tasks WHERE round=? AND attempt=? AND kind=? ORDER BY task_id", (round_number, attempt, kind)
        )
        return [TaskRecord(*row) for row in rows]

    def task(self, task_id: str) -> TaskRecord | None:
        rows = self._query("SELECT * FROM tasks WHERE task_id=?", (task_id,))
        return TaskRecord(*rows[0]) if rows else None

    def task_round_phase(self, task: TaskRecord) -> str:
        return str(self._query("SELECT phase FROM rounds WHERE round=? AND attempt=?", (task.round, task.attempt))[0][0])

    # -- the journal of accepted work ----------------------------------------------------

    def journal_update(self, task: TaskRecord, update: AcceptedUpdate, payload: bytes) -> None:
        """Make an accepted update durable: once this returns it survives any crash.

        The payload goes into a free slot from the caller's thread, then its row is committed
        with whatever other rows are waiting (:meth:`_commit_grouped`), so ten simultaneous
        uploads share one database fsync.
        """
        slot = self._slots.take()
        try:
            self._slots.write(slot, payload)
            self._commit_grouped(
                "INSERT INTO updates VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)",
                (task.task_id, task.client_id, task.round, task.attempt, update.num_examples, update.train_loss,
                 update.bytes_up, time.time(), slot),
            )
        except BaseException:
            self._slots.release([slot])
            raise

    def _commit_grouped(self, statement: str, params: tuple[object, ...]) -> None:
        """Commit one row, durably, in a transaction shared with the rows of concurrent callers (group commit).

        Rows of callers arriving while a commit is under way queue up, and the next caller to
        find no commit running commits the whole queue at once: one fsync for all of them. A
        failed transaction fails every row in it.
        """
        entry = _QueuedRow(statement, params)
        with self._group_cond:
            self._group_pending.append(entry)
            while not entry.done:
                if self._group_flushing:
                    self._group_cond.wait()
                    continue
                batch, self._group_pending = self._group_pending, []
                self._group_flushing = True
                self._group_cond.release()
                try:
                    self._write_group(batch)
                finally:
                    self._group_cond.acquire()
                    self._group_flushing = False
                    self._group_cond.notify_all()
        if entry.error is not None:
            raise entry.error

    def _write_group(self, batch: list[_QueuedRow]) -> None:
        try:
            with self._transaction() as db:
                for entry in batch:
                    db.execute(entry.statement, entry.params)
        except sqlite3.Error as error:
            for entry in batch:
                entry.error = error
        for entry in batch:
            entry.done = True

    def accepted_updates(self, round_number: int, attempt: int) -> list[AcceptedUpdate]:
        rows = self._query(
            "SELECT task_id, client_id, num_examples, train_loss, bytes_up FROM updates "
            "WHERE round=? AND attempt=? ORDER BY accepted_unix",
            (round_number, attempt),
        )
        return [AcceptedUpdate(*row) for row in rows]

    def is_accepted(self, task_id: str) -> bool:
        return bool(self._query("SELECT 1 FROM updates WHERE task_id=?", (task_id,)))

    def update_payload(self, task_id: str) -> bytes:
        """The journaled bytes of an update of an open round."""
        slot, num_bytes = self._query("SELECT journal_slot, bytes_up FROM updates WHERE task_id=?", (task_id,))[0]
        return self._slots.read(slot, num_bytes)

    def release_update_slots(self, record: RoundRecord) -> None:
        """Let a closed round's journal slots be reused: the close is committed, nothing reads them."""
        rows = self._query("SELECT journal_slot FROM updates WHERE round=? AND attempt=?", (record.round, record.attempt))
        self._slots.release(slot for (slot,) in rows)

    def record_evaluation(self, task: TaskRecord, result: EvaluationRecord) -> None:
        with self._transaction() as db:
            db.execute(
                "INSERT INTO evaluations VALUES (?, ?, ?, ?, ?, ?, ?)",
                (task.task_id, task.client_id, task.round, result.num_examples, result.ade_m, result.fde_m, result.loss),
            )

    def evaluations(self, round_number: int) -> list[EvaluationRecord]:
        rows = self._query(
            "SELECT task_id, client_id, num_examples, ade_m, fde_m, loss FROM evaluations WHERE round=?", (round_number,)
        )
        return [EvaluationRecord(*row) for row in rows]

    def is_evaluated(self, task_id: str) -> bool:
        return bool(self._query("SELECT 1 FROM evaluations WHERE task_id=?", (task_id,)))

    # -- closing rounds -----------------------------------------------------------------

    def commit_round(
        self,
        record: RoundRecord,
        new_state: Mapping[str, torch.Tensor],
        strategy_state: Mapping[str, torch.Tensor],
        next_phase: str,
        privacy_state: str | None = None,
    ) -> tuple[ModelSnapshot, bytes]:
        """Store the aggregated model as the next version, close the fit phase, drop its journal bytes.

        ``privacy_state`` (DP on: the noise generator and the next clip norm) is committed in the
        same transaction as the model and the round's stats, which hold its epsilon: a model,
        the budget it spent and the noise state after it are durable together or not at all.
        Returns the new snapshot and its serialized ModelState, so nothing is read back.
        """
        version = record.model_version + 1
        digest = state_sha256(new_state)
        meta = dict(self._query("SELECT key, value FROM meta"))
        payload = self._write_tensors(
            self._model_path(version),
            new_state,
            version=version,
            sha256=digest,
            model_name=meta["model_name"],
            model_hparams_json=meta["model_hparams_json"],
        )
        strategy_bytes = len(self._write_tensors(self._strategy_path(version), strategy_state)) if strategy_state else None
        with self._transaction() as db:
            db.execute(
                "INSERT OR REPLACE INTO models VALUES (?, ?, ?, ?, ?, ?)",
                (version, digest, record.round, time.time(), len(payload), strategy_bytes),
            )
            if privacy_state is not None:
                db.execute("INSERT OR REPLACE INTO meta VALUES (?, ?)", (PRIVACY_STATE_KEY, privacy_state))
            self._close_row(db, record, next_phase)
        snapshot = ModelSnapshot(
            version, digest, record.round, dict(new_state), meta["model_name"], meta["model_hparams_json"]
        )
        return snapshot, payload

    def privacy_state(self) -> str | None:
        """The privacy state committed with the latest model (None before the first DP round)."""
        rows = self._query("SELECT value FROM meta WHERE key=?", (PRIVACY_STATE_KEY,))
        return str(rows[0][0]) if rows else None

    def committed_round_stats(self) -> list[dict[str, object]]:
        """The stats of every fit attempt that committed a model, in round order: what the privacy ledger is rebuilt from."""
        rows = self._query(
            "SELECT stats FROM rounds WHERE phase IN (?, ?) ORDER BY round, attempt", (PHASE_EVALUATE, PHASE_DONE)
        )
        return [json.loads(stats) for (stats,) in rows]

    def update_round_stats(self, record: RoundRecord) -> None:
        """Rewrite a round's stats (timings known only after its commit)."""
        with self._transaction() as db:
            db.execute(
                "UPDATE rounds SET stats=? WHERE round=? AND attempt=?", (json.dumps(record.stats), record.round, record.attempt)
            )

    def close_round(self, record: RoundRecord, phase: str) -> None:
        """Close a round with no new model: a failed fit attempt or a finished evaluation."""
        with self._transaction() as db:
            self._close_row(db, record, phase)

    @staticmethod
    def _close_row(db: sqlite3.Connection, record: RoundRecord, phase: str) -> None:
        closed = record.closed_unix if record.closed_unix is not None else time.time()
        db.execute(
            "UPDATE rounds SET phase=?, closed_unix=?, stats=? WHERE round=? AND attempt=?",
            (phase, closed, json.dumps(record.stats), record.round, record.attempt),
        )

    def add_to_round_stat(self, round_number: int, attempt: int, stat: str, amount: int) -> None:
        """Count something that happens after a round closed (a late update) in that round."""
        with self._transaction() as db:
            row = db.execute("SELECT stats FROM rounds WHERE round=? AND attempt=?", (round_number, attempt)).fetchone()
            stats = json.loads(row[0])
            stats[stat] = int(stats.get(stat, 0)) + amount
            db.execute(
                "UPDATE rounds SET stats=? WHERE round=? AND attempt=?", (json.dumps(stats), round_number, attempt)
            )

    def rounds(self) -> list[RoundRecord]:
        return [self._round_from_row(row) for row in self._query("SELECT * FROM rounds ORDER BY round, attempt")]

    def model_versions(self) -> list[tuple[int, str, int]]:
        return [tuple(row) for row in self._query("SELECT version, sha256, round FROM models ORDER BY version")]
