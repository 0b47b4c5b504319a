"""Fault drill: the server is killed with SIGKILL at chosen phases of its rounds while vehicles train.

Why: the server journals every accepted update before acknowledging it, so whatever the moment
of a ``kill -9``, each committed model must be the previous one plus the example-weighted mean of
exactly the updates the vehicles saw acknowledged in the committing attempt: nothing acknowledged
lost, nothing counted twice, no round lost, repeated or reordered by a restart.

The vehicles are threads of this test speaking the raw protocol, each upload a seeded random delta
of its task (so every update is distinguishable) weighted by the vehicle's own example count. They
ride out a dead server as a real vehicle does, retrying on UNAVAILABLE. An upload whose call the
server died in is ambiguous to its vehicle: the retry is either accepted or answered
ALREADY_EXISTS, which means the first attempt was journaled, so it counts as acknowledged.

Five kills, one per phase, in a seeded random order and each a seeded random delay after its phase
was seen, always on a server that is serving: while a round waits for uploads, right after some
updates were journaled, while an upload is in flight, just after a round closed, and during an
evaluation. The seed is printed (and can be set with FEDVRU_DRILL_SEED) so that a failure
reproduces as closely as thread timing allows.
"""

from __future__ import annotations

import os
import random
import signal
import sqlite3
import threading
import time
import zlib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TypeVar

import grpc
import pytest
import torch
from grpc_health.v1 import health_pb2, health_pb2_grpc

from conftest import fedvru_process
from fedvru.common.codec import decode_state, encode_state, state_sha256
from fedvru.common.retry_policy import grpc_reconnect_options
from fedvru.proto import federation_pb2, federation_pb2_grpc, tensor_pb2
from fedvru.server.privacy import RoundPrivacy, epsilon_spent
from fedvru.server.store import KEEP_MODEL_FILES, OPEN_PHASES, PHASE_DONE, PHASE_EVALUATE, PHASE_FIT, RoundRecord, StateStore

pytestmark = [pytest.mark.slow, pytest.mark.timeout(300)]

ROUNDS = 6
EXAMPLES = (10, 25, 40)  # each vehicle's num_examples: distinct aggregation weights
NUM_TRAIN = 100
NUM_TEST = 20
DELTA_STD = 0.01
TRAIN_S = (0.2, 1.0)  # a vehicle's simulated local training time, drawn per task
EVALUATE_S = (0.1, 0.5)  # ... and evaluation time: long enough for the drill to see the phase
RETRY_PAUSE_S = (0.05, 0.25)
# gRPC's default reconnect backoff grows to minutes; a vehicle here reconnects within half a second
RECONNECT_OPTIONS = grpc_reconnect_options(0.1, 0.5)
RPC_TIMEOUT_S = 10.0
NETWORK_FAILURES = frozenset({grpc.StatusCode.UNAVAILABLE, grpc.StatusCode.DEADLINE_EXCEEDED})
PHASE_TIMEOUT_S = 60.0
FINISH_TIMEOUT_S = 120.0
POLL_S = 0.01
STEP_TOLERANCE = 1e-6  # float32 rounding of a weighted mean of deltas of size ~0.01
R = TypeVar("R")


# central DP: every vehicle sampled (q = 1), so each committed round spends a known budget
DP_NOISE_MULTIPLIER = 1.0
DP_DELTA = 1e-5
DP_ARGS = ("--fraction-fit=1.0", f"--dp-noise-multiplier={DP_NOISE_MULTIPLIER}", "--dp-clip-norm=1.0", f"--dp-delta={DP_DELTA}")


def _server_args(state_dir: Path, port: int, extra: tuple[str, ...]) -> list[str]:
    """Every round takes all three vehicles; evaluation every round, so that there is an evaluation to kill."""
    return [
        "fedvru.server", f"--state-dir={state_dir}", f"--listen-address=127.0.0.1:{port}", f"--num-rounds={ROUNDS}",
        "--strategy=fedavg", f"--min-available-clients={len(EXAMPLES)}", f"--min-fit-clients={len(EXAMPLES)}",
        "--min-fit-results=1", "--round-timeout-s=10", "--eval-every=1", "--eval-timeout-s=10",
        "--heartbeat-interval-s=1", "--max-long-poll-s=1", "--resume-grace-s=3", "--metrics-port=0",
        '--model-hparams-json={"hidden_dim": 16, "embedding_dim": 8}', "--insecure", *extra,
    ]


def task_delta(task_id: str, reference: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """The update of a task: random, but the same whenever the task is retried."""
    generator = torch.Generator().manual_seed(zlib.crc32(task_id.encode()))
    return {name: torch.randn(t.shape, generator=generator) * DELTA_STD for name, t in reference.items()}


@dataclass(frozen=True)
class Acknowledged:
    task_id: str
    num_examples: int
    delta: dict[str, torch.Tensor]
    ambiguous: bool  # acknowledged as ALREADY_EXISTS after a call the server died in


@dataclass
class Ledger:
    """What the vehicles saw, shared by their threads."""

    updates: dict[str, Acknowledged] = field(default_factory=dict)
    evaluations: set[str] = field(default_factory=set)
    models: dict[int, dict[str, torch.Tensor]] = field(default_factory=dict)  # downloaded versions
    refusals: list[str] = field(default_factory=list)
    violations: list[str] = field(default_factory=list)
    uploads_started: int = 0  # upload calls begun, retries included: what the kill "upload in flight" waits for
    lock: threading.Lock = field(default_factory=threading.Lock)

    def model(self, version: int, sha256: str, state: dict[str, torch.Tensor]) -> None:
        """Record a downloaded version; it must match its task's hash and every other download of it."""
        with self.lock:
            if state_sha256(state) != sha256:
                self.violations.append(f"model v{version} does not hash to its task's sha256 {sha256[:12]}")
            known = self.models.setdefault(version, state)
            if any(not torch.equal(known[name], state[name]) for name in state):
                self.violations.append(f"model v{version} was served with two different contents")


class Stopped(Exception):
    """The drill is over (or failed) while a vehicle waited."""


class Vehicle(threading.Thread):
    """One vehicle: register, then pull, train, upload and evaluate until the federation finishes."""

    def __init__(self, index: int, port: int, ledger: Ledger, stop: threading.Event, seed: int) -> None:
        super().__init__(name=f"vehicle-{index}", daemon=True)
        self.client_id = f"vehicle-{index}"
        self._examples = EXAMPLES[index]
        self._channel = grpc.insecure_channel(f"127.0.0.1:{port}", options=RECONNECT_OPTIONS)
        self._stub = federation_pb2_grpc.FederationStub(self._channel)
        self._ledger = ledger
        self._drill_over = stop
        self._rng = random.Random(f"{seed}:{index}")
        self.error: BaseException | None = None
        self.finished = False

    def run(self) -> None:
        try:
            self._call(lambda: self._stub.Register(
                federation_pb2.RegisterRequest(
                    client_id=self.client_id, num_train_examples=NUM_TRAIN, num_test_examples=NUM_TEST, domain="drill"
                ),
                timeout=RPC_TIMEOUT_S,
            ))
            while not self.finished:
                response = self._call(lambda: self._stub.PullTask(
                    federation_pb2.PullTaskRequest(client_id=self.client_id, max_wait_ms=1000), timeout=RPC_TIMEOUT_S
                ))
                self.finished = response.federation_finished
                if response.HasField("task"):
                    (self._fit if response.task.kind == federation_pb2.TASK_KIND_FIT else self._evaluate)(response.task)
        except Stopped:
            pass
        except BaseException as error:  # reported by the test, which cannot see a thread's exception
            self.error = error
        finally:
            self._channel.close()

    def _attempts(self, call: Callable[[], R]) -> tuple[R | None, grpc.RpcError | None, bool]:
        """Call until it returns or is refused: (result, refusal, whether an attempt failed on the network)."""
        failed = False
        while not self._drill_over.is_set():
            try:
                return call(), None, failed
            except grpc.RpcError as error:
                if error.code() not in NETWORK_FAILURES:
                    return None, error, failed
                failed = True
                self._drill_over.wait(self._rng.uniform(*RETRY_PAUSE_S))
        raise Stopped()

    def _call(self, call: Callable[[], R]) -> R:
        result, refusal, _ = self._attempts(call)
        if refusal is not None:
            raise refusal
        return result  # type: ignore[return-value]

    def _deliver(self, task: federation_pb2.Task, call: Callable[[], object]) -> tuple[bool, bool]:
        """(acknowledged, ambiguous): a result counts once its call returned, or its retry found it already taken."""
        _, refusal, failed = self._attempts(call)
        if refusal is None:
            return True, False
        if refusal.code() == grpc.StatusCode.ALREADY_EXISTS:
            if not failed:
                with self._ledger.lock:
                    self._ledger.violations.append(f"{self.client_id}: task {task.task_id} ALREADY_EXISTS on its first upload")
            return failed, True
        with self._ledger.lock:
            self._ledger.refusals.append(f"{self.client_id} round {task.round}: {refusal.code().name} {refusal.details()}")
        return False, False

    def _work(self, duration_s: tuple[float, float]) -> None:
        if self._drill_over.wait(self._rng.uniform(*duration_s)):
            raise Stopped()

    def _download(self, task: federation_pb2.Task) -> dict[str, torch.Tensor] | None:
        request = federation_pb2.DownloadModelRequest(client_id=self.client_id, version=task.model_version)
        try:
            payload = self._call(
                lambda: b"".join(chunk.data for chunk in self._stub.DownloadModel(request, timeout=RPC_TIMEOUT_S))
            )
        except grpc.RpcError as error:  # the version moved on while the server restarted: the task is over
            with self._ledger.lock:
                self._ledger.refusals.append(f"{self.client_id} download v{task.model_version}: {error.code().name}")
            return None
        state = decode_state(tensor_pb2.ModelState.FromString(payload).tensors)
        self._ledger.model(task.model_version, task.model_sha256, state)
        return state

    def _fit(self, task: federation_pb2.Task) -> None:
        base = self._download(task)
        if base is None:
            return
        self._work(TRAIN_S)
        delta = task_delta(task.task_id, base)
        payload = tensor_pb2.ModelUpdate(
            round=task.round, task_id=task.task_id, base_model_version=task.model_version,
            kind=tensor_pb2.UPDATE_KIND_DELTA, tensors=encode_state(delta, tensor_pb2.ENCODING_RAW),
            num_examples=self._examples, local_steps=1,
        ).SerializeToString()

        def upload() -> federation_pb2.UploadResponse:
            with self._ledger.lock:
                self._ledger.uploads_started += 1
            header = federation_pb2.UpdateHeader(client_id=self.client_id, task_id=task.task_id, total_bytes=len(payload))
            chunks = [federation_pb2.UpdateChunk(header=header), federation_pb2.UpdateChunk(data=payload)]
            return self._stub.UploadUpdate(iter(chunks), timeout=RPC_TIMEOUT_S)

        acknowledged, ambiguous = self._deliver(task, upload)
        if acknowledged:
            with self._ledger.lock:
                self._ledger.updates[task.task_id] = Acknowledged(task.task_id, self._examples, delta, ambiguous)

    def _evaluate(self, task: federation_pb2.Task) -> None:
        self._work(EVALUATE_S)
        report = federation_pb2.EvaluationReport(
            client_id=self.client_id, task_id=task.task_id, round=task.round, num_examples=NUM_TEST,
            ade_m=0.5, fde_m=1.0, loss=0.1,
        )
        acknowledged, _ = self._deliver(task, lambda: self._stub.ReportEvaluation(report, timeout=RPC_TIMEOUT_S))
        if acknowledged:
            with self._ledger.lock:
                self._ledger.evaluations.add(task.task_id)


# -- when to kill -------------------------------------------------------------------------------


@dataclass(frozen=True)
class Snapshot:
    """The durable state as a reader of the store sees it."""

    phase: str | None  # of the open round: fit, evaluate, or None between rounds
    round: int
    journaled: int  # updates of the open fit attempt
    models: int  # committed model versions
    uploads_started: int  # by the vehicles, from the ledger


def read_snapshot(db_path: Path, uploads_started: int) -> Snapshot | None:
    if not db_path.exists():
        return None
    try:
        with sqlite3.connect(f"file:{db_path}?mode=ro", uri=True, timeout=5) as db:
            row = db.execute(
                f"SELECT round, attempt, phase FROM rounds WHERE phase IN ({','.join('?' * len(OPEN_PHASES))})", OPEN_PHASES
            ).fetchone()
            models = db.execute("SELECT COUNT(*) FROM models").fetchone()[0]
            if row is None:
                return Snapshot(None, 0, 0, models, uploads_started)
            journaled = db.execute("SELECT COUNT(*) FROM updates WHERE round=? AND attempt=?", row[:2]).fetchone()[0]
    except sqlite3.OperationalError:  # no schema yet
        return None
    return Snapshot(row[2], row[0], journaled, models, uploads_started)


@dataclass(frozen=True)
class KillPhase:
    name: str
    reached: Callable[[Snapshot, Snapshot], bool]  # (now, when the wait began)
    max_delay_s: float  # the kill comes up to this long after the phase was seen


KILL_PHASES = (
    KillPhase("waiting for uploads", lambda now, start: now.phase == PHASE_FIT and now.journaled == 0, 0.4),
    KillPhase("updates journaled", lambda now, start: now.phase == PHASE_FIT and 0 < now.journaled < len(EXAMPLES), 0.05),
    KillPhase("just after a close", lambda now, start: now.models > start.models, 0.03),
    KillPhase("during evaluation", lambda now, start: now.phase == PHASE_EVALUATE, 0.3),
    # the window between journaling and the acknowledgement is where an upload becomes ambiguous
    KillPhase("upload in flight", lambda now, start: now.uploads_started > start.uploads_started, 0.01),
)


@dataclass(frozen=True)
class Kill:
    phase: str
    seen: Snapshot
    after_s: float


class DrillServer:
    """The server process, restarted on the same port and state folder after every kill."""

    def __init__(self, tmp_path: Path, port: int, extra_args: tuple[str, ...]) -> None:
        self._tmp_path = tmp_path
        self._port = port
        self._extra_args = extra_args
        self.state_dir = tmp_path / "state"
        self.starts = 0
        self._start()

    def _start(self) -> None:
        self.log_path = self._tmp_path / f"server-{self.starts}.log"
        self.process = fedvru_process(_server_args(self.state_dir, self._port, self._extra_args), self.log_path)
        self.starts += 1

    def _check_running(self, what: str) -> None:
        if self.process.poll() is not None:
            raise AssertionError(f"the server exited ({self.process.returncode}) {what}: {self.log_path.read_text()[-3000:]}")

    def wait_until_serving(self) -> None:
        """Until its health service answers: a kill before that would hit an interpreter still importing."""
        give_up_at = time.monotonic() + PHASE_TIMEOUT_S
        with grpc.insecure_channel(f"127.0.0.1:{self._port}", options=RECONNECT_OPTIONS) as channel:
            health = health_pb2_grpc.HealthStub(channel)
            while time.monotonic() < give_up_at:
                self._check_running("while starting")
                try:
                    if health.Check(health_pb2.HealthCheckRequest(), timeout=1).status == health_pb2.HealthCheckResponse.SERVING:
                        return
                except grpc.RpcError:
                    time.sleep(POLL_S)
        raise AssertionError(f"the server did not serve within {PHASE_TIMEOUT_S:.0f} s: {self.log_path.read_text()[-3000:]}")

    def wait_for(self, phase: KillPhase, ledger: Ledger) -> Snapshot:
        """The state once this server reached ``phase``."""
        self.wait_until_serving()
        db_path = self.state_dir / "federation.sqlite3"
        give_up_at = time.monotonic() + PHASE_TIMEOUT_S
        start = None
        while time.monotonic() < give_up_at:
            self._check_running(f"before the kill '{phase.name}'")
            now = read_snapshot(db_path, ledger.uploads_started)
            if now is not None:
                start = start or now
                if phase.reached(now, start):
                    return now
            time.sleep(POLL_S)
        raise AssertionError(f"phase '{phase.name}' not reached in {PHASE_TIMEOUT_S:.0f} s")

    def kill_and_restart(self) -> None:
        os.kill(self.process.pid, signal.SIGKILL)
        self.process.wait()
        self._start()

    def wait_finished(self) -> None:
        """The federation ends and the server exits by itself, successfully."""
        assert self.process.wait(timeout=FINISH_TIMEOUT_S) == 0, self.log_path.read_text()[-3000:]

    def kill(self) -> None:
        if self.process.poll() is None:
            self.process.kill()


# -- the drill ----------------------------------------------------------------------------------


def _stored_models(store: StateStore, ledger: Ledger) -> dict[int, dict[str, torch.Tensor]]:
    """Every version: from the store's ring of files where it still holds it (checked against downloads), else downloaded."""
    models = dict(ledger.models)
    latest = store.latest_model().version
    for version in range(max(0, latest - KEEP_MODEL_FILES + 1), latest + 1):
        state = decode_state(tensor_pb2.ModelState.FromString(store.model_file_bytes(version)).tensors)
        downloaded = models.setdefault(version, state)
        assert all(torch.equal(downloaded[n], state[n]) for n in state), f"stored v{version} differs from the one served"
    return models


@dataclass(frozen=True)
class Drill:
    """A finished drill: where its state is, what the vehicles saw, and when the server was killed."""

    state_dir: Path
    ledger: Ledger
    kills: list[Kill]
    context: str  # for assertion messages: the seed and the kills


def run_drill(tmp_path: Path, port: int, extra_args: tuple[str, ...] = ()) -> Drill:
    """Run the federation to its end, killing the server once at every phase, in a seeded order."""
    seed = int(os.environ.get("FEDVRU_DRILL_SEED", random.randrange(1 << 32)))
    print(f"fault drill seed {seed} (FEDVRU_DRILL_SEED={seed} repeats the kill plan)")
    rng = random.Random(seed)
    plan = rng.sample(KILL_PHASES, len(KILL_PHASES))
    started = time.monotonic()
    server = DrillServer(tmp_path, port, extra_args)
    ledger = Ledger()
    stop = threading.Event()
    vehicles = [Vehicle(i, port, ledger, stop, seed) for i in range(len(EXAMPLES))]
    for vehicle in vehicles:
        vehicle.start()
    kills: list[Kill] = []
    try:
        for phase in plan:
            seen = server.wait_for(phase, ledger)
            time.sleep(rng.uniform(0.0, phase.max_delay_s))
            kills.append(Kill(phase.name, seen, time.monotonic() - started))
            server.kill_and_restart()
        server.wait_finished()
        for vehicle in vehicles:
            vehicle.join(timeout=30)
    finally:
        stop.set()
        server.kill()
    duration_s = time.monotonic() - started
    for kill in kills:
        print(f"kill at {kill.after_s:5.1f} s, {kill.phase}: {kill.seen}")
    ambiguous = sum(a.ambiguous for a in ledger.updates.values())
    print(f"{len(kills)} kills, {len(ledger.updates)} updates acknowledged ({ambiguous} only by ALREADY_EXISTS after "
          f"the server died in the call), {len(ledger.refusals)} refusals {ledger.refusals}, {duration_s:.1f} s")
    context = f"seed {seed}, kills {kills}"
    assert [v.error for v in vehicles] == [None] * len(vehicles), context
    assert all(v.finished for v in vehicles), context
    assert not ledger.violations, f"{ledger.violations}; {context}"
    assert len(kills) == len(plan) >= 4
    return Drill(server.state_dir, ledger, kills, context)


def _committed_rounds(store: StateStore, context: str) -> list[RoundRecord]:
    """The rounds, checked: each committed once, in order, each on the previous one's model; none left open."""
    rounds = store.rounds()
    done = [r for r in rounds if r.phase == PHASE_DONE]
    assert not [r for r in rounds if r.phase in OPEN_PHASES], context
    assert [r.round for r in done] == list(range(1, ROUNDS + 1)), context  # every round, once
    assert [r.closed_unix for r in done] == sorted(r.closed_unix for r in done), context  # in order
    assert [r.model_version for r in done] == list(range(ROUNDS)), context  # each on the previous one's model
    assert [(v, r) for v, _, r in store.model_versions()] == [(v, v) for v in range(ROUNDS + 1)], context
    return done


def test_kill_9_at_every_phase_loses_and_double_counts_nothing(tmp_path: Path, unused_tcp_port: int) -> None:
    drill = run_drill(tmp_path, unused_tcp_port)
    ledger, context = drill.ledger, drill.context
    store = StateStore(drill.state_dir)
    try:
        done = _committed_rounds(store, context)
        models = _stored_models(store, ledger)
        attempt_of = {task_id: (task.round, task.attempt) for task_id in ledger.updates if (task := store.task(task_id))}
        committing = {(r.round, r.attempt) for r in done}
        lost = [t for t in ledger.updates if attempt_of.get(t) not in committing]
        assert not lost, f"acknowledged updates outside any committed attempt: {lost}; {context}"
        for record in done:
            acknowledged = [a for t, a in ledger.updates.items() if attempt_of[t] == (record.round, record.attempt)]
            journaled = {u.task_id: u.num_examples for u in store.accepted_updates(record.round, record.attempt)}
            assert journaled == {a.task_id: a.num_examples for a in acknowledged}, f"round {record.round}; {context}"
            total = sum(a.num_examples for a in acknowledged)
            assert (record.stats["completed"], record.stats["num_examples"]) == (len(acknowledged), total), context
            before, after = models[record.round - 1], models[record.round]
            for name, tensor in before.items():
                step = sum(a.num_examples * a.delta[name] for a in acknowledged) / total
                error = float((after[name] - tensor - step).abs().max())
                assert error <= STEP_TOLERANCE, f"round {record.round} {name}: off by {error}; {context}"
            evaluated = {e.task_id for e in store.evaluations(record.round)}
            reported = {t for t in ledger.evaluations if (task := store.task(t)) is not None and task.round == record.round}
            assert evaluated == reported, f"round {record.round} evaluations; {context}"
    finally:
        store.close()


def test_kill_9_under_dp_spends_the_budget_of_each_committed_round_once(tmp_path: Path, unused_tcp_port: int) -> None:
    """A killed round released no noised model, so it spends nothing; a committed one is never forgotten by a restart."""
    drill = run_drill(tmp_path, unused_tcp_port, DP_ARGS)
    store = StateStore(drill.state_dir)
    try:
        done = _committed_rounds(store, drill.context)
    finally:
        store.close()
    expected = [epsilon_spent([RoundPrivacy(1.0, DP_NOISE_MULTIPLIER)] * r, DP_DELTA) for r in range(1, ROUNDS + 1)]
    assert [record.stats["epsilon"] for record in done] == pytest.approx(expected, rel=1e-9), drill.context
    assert all(record.stats["dp_sampling_rate"] == 1.0 for record in done), drill.context
