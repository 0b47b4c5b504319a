"""The federation service: rounds, tasks, validation and durability, with no transport in it.

A round driver thread opens a round when enough clients are connected, samples who takes part,
waits until the wanted results arrived or the deadline passed, and closes it: aggregate and
commit a new model version if the quorum was met, otherwise count the failure and retry.
Clients long-poll for tasks; every accepted update is journaled before it is acknowledged.
"""

from __future__ import annotations

import logging
import math
import threading
import time
import uuid
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace

from fedvru.proto import tensor_pb2
from fedvru.server.config import ServerConfig
from fedvru.server.errors import ErrorKind, RequestRejected
from fedvru.server.selection import sample_clients
from fedvru.server.store import (
    PHASE_DONE,
    PHASE_EVALUATE,
    PHASE_FAILED,
    PHASE_FIT,
    AcceptedUpdate,
    ClientRecord,
    EvaluationRecord,
    ModelSnapshot,
    RoundRecord,
    StateStore,
    TaskRecord,
)
from fedvru.server.strategy import AggregationError, Aggregator, ClientFitSettings, EvaluationResult, Strategy
from fedvru.server.telemetry import ServerTelemetry
from fedvru.server.validation import (
    check_evaluation_values,
    check_registration,
    check_update_message,
    decode_delta,
    first_non_finite,
    parse_update,
    update_size_bound,
)

log = logging.getLogger(__name__)

KIND_FIT = "fit"
KIND_EVALUATE = "evaluate"
_LONG_POLL_SLICE_S = 0.5


@dataclass(frozen=True)
class TaskOffer:
    task: TaskRecord
    settings: ClientFitSettings
    model_sha256: str
    deadline_in_s: float


@dataclass(frozen=True)
class PullResult:
    offer: TaskOffer | None
    retry_after_s: float
    finished: bool


@dataclass(frozen=True)
class EvaluationReport:
    client_id: str
    task_id: str
    round: int
    num_examples: int
    ade_m: float
    fde_m: float
    loss: float


@dataclass
class _OpenPhase:
    """The in-memory view of the open round phase; the store holds the durable truth."""

    record: RoundRecord
    tasks: dict[str, TaskRecord]
    done: set[str] = field(default_factory=set)
    journaling: set[str] = field(default_factory=set)  # validated, being made durable
    accumulator: Aggregator | None = None
    loss_weighted_sum: float = 0.0
    loss_examples: int = 0

    def task_for(self, client_id: str) -> TaskRecord | None:
        for task in self.tasks.values():
            if task.client_id == client_id and task.task_id not in self.done:
                return task
        return None

    def enough_results(self) -> bool:
        return len(self.done) >= min(self.record.results_wanted, len(self.tasks))

    def bump(self, stat: str, amount: float = 1) -> None:
        self.record.stats[stat] = self.record.stats.get(stat, 0) + amount


def _reject(kind: ErrorKind, reason: str, message: str) -> RequestRejected:
    return RequestRejected(kind, reason, message)


def _check_example_count(claimed: int, registered: int) -> None:
    """A client may not weigh more than the examples it registered with."""
    if not 0 < claimed <= registered:
        raise _reject(
            ErrorKind.INVALID_ARGUMENT, "bad_num_examples", f"num_examples {claimed} is outside 1..{registered} (registered)"
        )


class FederationService:
    """Everything the server does, called by the transport and by the round driver thread."""

    def __init__(
        self,
        config: ServerConfig,
        store: StateStore,
        strategy: Strategy,
        telemetry: ServerTelemetry,
        clock: Callable[[], float] = time.time,
    ) -> None:
        self.config = config
        self._store = store
        self._strategy = strategy
        self._telemetry = telemetry
        self._clock = clock
        self._cond = threading.Condition(threading.RLock())
        # Parsing, decoding and accumulating an update are CPU-bound and hold the GIL between
        # torch calls: several at once only thrash (and multiply the decoded deltas held), so
        # they take turns. Journaling, which waits on the disk, stays concurrent.
        self._compute_lock = threading.Lock()
        self._clients: dict[str, ClientRecord] = store.clients()
        self._last_seen: dict[str, float] = {}
        self._told_finished: set[str] = set()
        self._late_tasks: set[str] = set()
        snapshot = store.latest_model()
        self._install_model(snapshot, store.model_file_bytes(snapshot.version))
        # Versions share the architecture, so the bound of the first holds for all.
        self.max_update_bytes = min(config.max_update_bytes, update_size_bound(snapshot.state))
        strategy.load_state_dict(store.strategy_state(snapshot.version))
        self._completed_rounds = store.completed_rounds()
        self._open: _OpenPhase | None = None
        self._resume()
        self._refresh_gauges()

    # -- queries --------------------------------------------------------------------

    @property
    def finished(self) -> bool:
        return self.config.num_rounds > 0 and self._completed_rounds >= self.config.num_rounds and self._open is None

    @property
    def completed_rounds(self) -> int:
        return self._completed_rounds

    @property
    def model_version(self) -> int:
        return self._global_version

    def all_connected_told_finished(self) -> bool:
        with self._cond:
            return set(self._connected_ids()) <= self._told_finished

    def _connected_ids(self) -> list[str]:
        window_s = self.config.heartbeat_interval_s * self.config.offline_after_missed_heartbeats
        now = self._clock()
        return [cid for cid, seen in self._last_seen.items() if cid in self._clients and now - seen <= window_s]

    def _refresh_gauges(self) -> None:
        self._telemetry.clients_connected.set(len(self._connected_ids()))
        self._telemetry.current_round.set(self._open.record.round if self._open else self._completed_rounds)
        self._telemetry.model_version.set(self._global_version)

    # -- client lifecycle -------------------------------------------------------------

    def register(self, registration: ClientRecord) -> str:
        """Admit a client (an empty id gets a fresh one); returns its id."""
        client_id = registration.client_id or uuid.uuid4().hex
        check_registration(
            client_id,
            registration.domain,
            (registration.num_train_examples, registration.num_test_examples),
            self.config.max_examples_per_client,
        )
        encodings = set(registration.encodings)
        known_encodings = set(tensor_pb2.Encoding.values()) - {tensor_pb2.ENCODING_UNSPECIFIED}
        if not encodings <= known_encodings:
            raise _reject(ErrorKind.INVALID_ARGUMENT, "bad_encoding", f"unknown encoding(s) {sorted(encodings - known_encodings)[:5]}")
        record = replace(registration, client_id=client_id, encodings=tuple(sorted(encodings)))
        self._store.save_client(record)
        with self._cond:
            self._clients[client_id] = record
            self._touch(client_id)
        log.info("client %s registered (%d train / %d test examples, domain %s)", client_id, record.num_train_examples,
                 record.num_test_examples, record.domain or "-")
        return client_id

    def _require_client(self, client_id: str) -> ClientRecord:
        record = self._clients.get(client_id)
        if record is None:
            raise _reject(ErrorKind.NOT_FOUND, "unknown_client", f"unknown client id {client_id[:80]!r}; register first")
        return record

    def _touch(self, client_id: str) -> None:
        self._last_seen[client_id] = self._clock()
        self._cond.notify_all()
        self._refresh_gauges()

    def heartbeat(self, client_id: str) -> None:
        with self._cond:
            self._require_client(client_id)
            self._touch(client_id)

    def leave(self, client_id: str) -> None:
        with self._cond:
            self._require_client(client_id)
            del self._clients[client_id]
            self._last_seen.pop(client_id, None)
            self._refresh_gauges()
        self._store.mark_left(client_id)

    # -- tasks ------------------------------------------------------------------------

    def pull_task(self, client_id: str, max_wait_s: float, is_active: Callable[[], bool] = lambda: True) -> PullResult:
        """Answer at once when there is work for this client, else hold the call up to ``max_wait_s``."""
        give_up_at = time.monotonic() + max(0.0, min(max_wait_s, self.config.max_long_poll_s))
        with self._cond:
            self._require_client(client_id)
            self._touch(client_id)
            while True:
                if self.finished:
                    self._told_finished.add(client_id)
                    return PullResult(None, 0.0, True)
                offer = self._offer_for(client_id)
                if offer is not None:
                    return PullResult(offer, 0.0, False)
                remaining_s = give_up_at - time.monotonic()
                if remaining_s <= 0 or not is_active():
                    return PullResult(None, self.config.no_task_retry_s, False)
                self._cond.wait(min(remaining_s, _LONG_POLL_SLICE_S))
                self._last_seen[client_id] = self._clock()

    def _offer_for(self, client_id: str) -> TaskOffer | None:
        if self._open is None:
            return None
        task = self._open.task_for(client_id)
        if task is None:
            return None
        return TaskOffer(
            task=task,
            settings=self._strategy.configure_fit(task.round),
            model_sha256=self._global_sha256,
            deadline_in_s=max(0.0, self._open.record.deadline_unix - self._clock()),
        )

    def model_payload(self, client_id: str, version: int) -> bytes:
        """The serialized ModelState of the current global model (raw float32 tensors)."""
        with self._cond:
            self._require_client(client_id)
            if version != self._global_version:
                raise _reject(
                    ErrorKind.NOT_FOUND,
                    "model_version_unavailable",
                    f"model version {version} is not served; the current version is {self._global_version}",
                )
            payload = self._global_payload
            self._telemetry.bytes_down.inc(len(payload))
            if self._open is not None:
                self._open.bump("bytes_down", len(payload))
            return payload

    # -- updates ----------------------------------------------------------------------

    def _count_rejection(self, error: RequestRejected, task: TaskRecord | None) -> RequestRejected:
        self._telemetry.updates_rejected.labels(reason=error.reason).inc()
        with self._cond:
            if task is not None and self._is_open_task(task):
                self._open.bump("rejected")
        return error

    def _is_open_task(self, task: TaskRecord) -> bool:
        return self._open is not None and task.task_id in self._open.tasks

    def _find_task(self, task_id: str) -> TaskRecord | None:
        """The open phase's tasks from memory (the store's lock may be held by a group commit's
        fsync); only tasks of closed phases are looked up in the store."""
        with self._cond:
            task = self._open.tasks.get(task_id) if self._open is not None else None
        return task if task is not None else self._store.task(task_id)

    def _check_task(self, client_id: str, task_id: str, kind: str, round_number: int) -> TaskRecord:
        task = self._find_task(task_id)
        if task is None:
            raise _reject(ErrorKind.NOT_FOUND, "unknown_task", f"unknown task id {task_id[:80]!r}")
        if task.client_id != client_id:
            raise _reject(ErrorKind.PERMISSION_DENIED, "task_not_assigned", f"task {task_id} was not assigned to client {client_id}")
        if task.kind != kind:
            raise _reject(ErrorKind.INVALID_ARGUMENT, "wrong_task_kind", f"task {task_id} is a {task.kind} task, not {kind}")
        if round_number != task.round:
            raise _reject(
                ErrorKind.FAILED_PRECONDITION, "wrong_round", f"task {task_id} belongs to round {task.round}, not {round_number}"
            )
        return task

    def _check_still_open(self, task: TaskRecord, already_done: Callable[[str], bool]) -> None:
        """Refuse duplicates and late arrivals; call with the lock held.

        A task of the open phase is answered from memory: whatever the store has accepted for it
        is in ``done`` or still in ``journaling``. Asking the store instead would hold the lock
        across its group commit's fsync and stall every other request. Only tasks of closed
        phases (late or repeated uploads) go to the store.
        """
        open_task = self._is_open_task(task)
        if open_task:
            assert self._open is not None
            duplicate = task.task_id in self._open.done or task.task_id in self._open.journaling
        else:
            duplicate = already_done(task.task_id)
        if duplicate:
            raise _reject(ErrorKind.ALREADY_EXISTS, "duplicate", f"task {task.task_id} already has an accepted result")
        if not open_task:
            if task.task_id not in self._late_tasks:  # a vehicle repeating its late upload counts once
                self._late_tasks.add(task.task_id)
                self._telemetry.updates_late.inc()
                record = self._open.record if self._open is not None else None
                if record is not None and (record.round, record.attempt) == (task.round, task.attempt):
                    self._open.bump("late")  # the fit phase closed; its row is rewritten when evaluation closes
                else:
                    self._store.add_to_round_stat(task.round, task.attempt, "late", 1)
            raise _reject(
                ErrorKind.FAILED_PRECONDITION, "late", f"round {task.round} closed before task {task.task_id} reported"
            )

    def submit_update(self, client_id: str, task_id: str, payload: bytes) -> None:
        """Validate, journal and accumulate one client update; raise RequestRejected otherwise.

        The payload is parsed and checked without any lock held: its size was bounded by the
        model's (``max_update_bytes``) before it was read, so one vehicle's hostile update costs
        at most what an honest one does, and never delays another vehicle's.
        """
        task: TaskRecord | None = None
        try:
            client = self._require_client(client_id)
            if len(payload) > self.max_update_bytes:
                raise _reject(
                    ErrorKind.RESOURCE_EXHAUSTED,
                    "oversized_update",
                    f"update of {len(payload)} bytes exceeds the {self.max_update_bytes} bytes any update of this model can take",
                )
            update = parse_update(payload)
            if update.task_id != task_id:
                raise _reject(
                    ErrorKind.INVALID_ARGUMENT, "task_mismatch", f"update names task {update.task_id[:80]!r}, header {task_id[:80]!r}"
                )
            task = self._check_task(client_id, task_id, KIND_FIT, update.round)
            if update.base_model_version != task.model_version:
                raise _reject(
                    ErrorKind.FAILED_PRECONDITION,
                    "stale_base",
                    f"update is based on model version {update.base_model_version}, the task's is {task.model_version}",
                )
            _check_example_count(update.num_examples, client.num_train_examples)
            with self._cond:
                self._check_still_open(task, self._store.is_accepted)
                base_state = self._global_state
            check_update_message(update, base_state)
            train_loss = update.metrics.get("train_loss")
            with self._compute_lock:
                started = time.perf_counter()
                delta = decode_delta(update, base_state, self.config.max_update_l2_norm)
            accepted = AcceptedUpdate(task.task_id, client_id, int(update.num_examples), train_loss, len(payload))
            with self._cond:
                self._check_still_open(task, self._store.is_accepted)
                phase = self._open
                assert phase is not None and phase.accumulator is not None
                phase.journaling.add(task.task_id)  # the round now waits for this update before closing
            try:
                self._store.journal_update(task, accepted, payload)
                with self._compute_lock:
                    phase.accumulator.add(delta, accepted.num_examples)
            except BaseException:
                with self._cond:
                    phase.journaling.discard(task.task_id)
                    self._cond.notify_all()
                raise
            with self._cond:  # one critical section: the round cannot close between these two
                phase.journaling.discard(task.task_id)
                self._record_accepted(phase, accepted)
                self._telemetry.updates_accepted.inc()
                self._telemetry.bytes_up.inc(len(payload))
                self._telemetry.update_seconds.observe(time.perf_counter() - started)
                self._cond.notify_all()
        except RequestRejected as error:
            raise self._count_rejection(error, task) from None

    @staticmethod
    def _record_accepted(phase: _OpenPhase, accepted: AcceptedUpdate) -> None:
        """Count an update whose delta is in the phase's accumulator."""
        phase.done.add(accepted.task_id)
        phase.bump("bytes_up", accepted.bytes_up)
        if accepted.train_loss is not None:
            phase.loss_weighted_sum += accepted.train_loss * accepted.num_examples
            phase.loss_examples += accepted.num_examples

    def report_evaluation(self, report: EvaluationReport) -> None:
        task: TaskRecord | None = None
        try:
            client = self._require_client(report.client_id)
            task = self._check_task(report.client_id, report.task_id, KIND_EVALUATE, report.round)
            check_evaluation_values(report.ade_m, report.fde_m, report.loss)
            _check_example_count(report.num_examples, client.num_test_examples)
            with self._cond:
                self._check_still_open(task, self._store.is_evaluated)
                record = EvaluationRecord(task.task_id, report.client_id, report.num_examples, report.ade_m, report.fde_m, report.loss)
                self._store.record_evaluation(task, record)
                self._open.done.add(task.task_id)
                self._cond.notify_all()
        except RequestRejected as error:
            raise self._count_rejection(error, task) from None

    # -- the round driver -------------------------------------------------------------

    def run(self, stop: threading.Event) -> None:
        """Drive rounds until the federation is finished or ``stop`` is set."""
        with self._cond:
            while not stop.is_set() and not self.finished:
                if self._open is None:
                    self._start_fit(stop)
                    continue
                phase = self._open
                remaining_s = phase.record.deadline_unix - self._clock()
                if phase.enough_results() or remaining_s <= 0:
                    self._close_phase()
                else:
                    self._cond.wait(min(remaining_s, 1.0))
            self._cond.notify_all()

    def wake_all(self) -> None:
        """Wake every waiting call, e.g. so that pulls see that the federation finished."""
        with self._cond:
            self._cond.notify_all()

    def _fit_candidates(self) -> list[str]:
        return [cid for cid in self._connected_ids() if self._clients[cid].num_train_examples > 0]

    def _start_fit(self, stop: threading.Event) -> None:
        wait_until = time.monotonic() + self.config.min_available_timeout_s
        while len(self._fit_candidates()) < self.config.min_available_clients:
            remaining_s = wait_until - time.monotonic()
            if stop.is_set():
                return
            if remaining_s <= 0:
                self._telemetry.availability_timeouts.inc()
                log.warning(
                    "only %d of %d required clients available after %.0f s; still waiting",
                    len(self._fit_candidates()), self.config.min_available_clients, self.config.min_available_timeout_s,
                )
                return
            self._cond.wait(min(remaining_s, 1.0))
        round_number = self._completed_rounds + 1
        attempt = self._store.failed_attempts(round_number) + 1
        selection = sample_clients(
            self._fit_candidates(),
            fraction=self.config.fraction_fit,
            minimum=self.config.min_fit_clients,
            over_selection=self.config.over_selection,
            seed=self.config.seed,
            round_number=round_number,
            attempt=attempt,
            phase=KIND_FIT,
        )
        now = self._clock()
        record = RoundRecord(
            round=round_number,
            attempt=attempt,
            phase=PHASE_FIT,
            model_version=self._global_version,
            results_wanted=selection.results_wanted,
            deadline_unix=now + self.config.round_timeout_s,
            started_unix=now,
            closed_unix=None,
            stats={"selected": len(selection.client_ids)},
        )
        tasks = [
            TaskRecord(uuid.uuid4().hex, round_number, attempt, KIND_FIT, cid, self._global_version)
            for cid in selection.client_ids
        ]
        self._store.open_round(record, tasks)
        self._open = _OpenPhase(record, {t.task_id: t for t in tasks}, accumulator=self._strategy.aggregator(self._global_state))
        self._telemetry.clients_selected.set(len(tasks))
        self._refresh_gauges()
        log.info("round %d (attempt %d): %d clients selected", round_number, attempt, len(tasks))
        self._cond.notify_all()

    def _close_phase(self) -> None:
        phase = self._open
        assert phase is not None
        while phase.journaling:  # validated before the close: let them land (an fsync away)
            self._cond.wait(0.05)
        started = time.perf_counter()
        if phase.record.phase == PHASE_FIT:
            self._close_fit(phase)
        else:
            self._close_evaluation(phase)
        self._telemetry.close_seconds.observe(time.perf_counter() - started)
        self._refresh_gauges()
        self._cond.notify_all()

    def _close_fit(self, phase: _OpenPhase) -> None:
        record = phase.record
        now = self._clock()
        record.closed_unix = now
        accepted = len(phase.done)
        unfinished = len(phase.tasks) - accepted
        deadline_passed = not phase.enough_results()
        stats = record.stats
        stats.update(
            completed=accepted,
            stragglers=unfinished if deadline_passed else 0,
            cancelled=0 if deadline_passed else unfinished,
            duration_s=now - record.started_unix,
            num_examples=phase.accumulator.total_examples if phase.accumulator else 0,
            train_loss=phase.loss_weighted_sum / phase.loss_examples if phase.loss_examples else None,
        )
        if deadline_passed:
            self._telemetry.stragglers.inc(unfinished)
        self._telemetry.round_duration.observe(now - record.started_unix)
        self._telemetry.clients_selected.set(0)
        if accepted < self.config.min_fit_results:
            self._fail_attempt(record, f"{accepted} of {self.config.min_fit_results} required updates by the deadline")
            return
        assert phase.accumulator is not None
        strategy_before = self._strategy.state_dict()
        try:
            new_state = self._strategy.aggregate_fit(self._global_state, phase.accumulator)
        except AggregationError as error:
            self._strategy.load_state_dict(strategy_before)
            self._fail_attempt(record, f"{self._strategy.name} cannot aggregate {accepted} updates: {error}")
            return
        broken = first_non_finite(new_state)
        if broken is not None:  # every update was finite and bounded, so only extreme settings get here
            self._strategy.load_state_dict(strategy_before)
            self._telemetry.aggregates_refused.inc()
            self._fail_attempt(record, f"the aggregate of {accepted} updates holds NaN or Inf in tensor {broken}; not committed")
            return
        evaluate = self._strategy.configure_evaluate(record.round)
        snapshot, payload = self._store.commit_round(
            record, new_state, self._strategy.state_dict(), PHASE_EVALUATE if evaluate else PHASE_DONE
        )
        self._store.release_update_slots(record)
        self._install_model(snapshot, payload)
        version = snapshot.version
        self._telemetry.rounds_completed.inc()
        if stats["train_loss"] is not None:
            self._telemetry.train_loss.set(stats["train_loss"])
        log.info(
            "round %d closed: %d/%d updates, model v%d, train loss %s",
            record.round, accepted, len(phase.tasks), version, stats["train_loss"],
        )
        self._open = None
        if evaluate:
            record.phase = PHASE_EVALUATE
            self._start_evaluation(record)
        else:
            self._completed_rounds = record.round

    def _fail_attempt(self, record: RoundRecord, why: str) -> None:
        """Close the fit attempt without a new model; the round is retried as a new attempt."""
        self._store.close_round(record, PHASE_FAILED)
        self._store.release_update_slots(record)
        self._telemetry.rounds_failed.inc()
        self._open = None
        log.warning("round %d attempt %d failed: %s", record.round, record.attempt, why)

    def _install_model(self, snapshot: ModelSnapshot, payload: bytes) -> None:
        self._global_version = snapshot.version
        self._global_sha256 = snapshot.sha256
        self._global_state = snapshot.state
        self._global_payload = payload

    def _start_evaluation(self, record: RoundRecord) -> None:
        candidates = [cid for cid in self._connected_ids() if self._clients[cid].num_test_examples > 0]
        if not candidates:
            log.warning("round %d: no client with test data is connected; evaluation skipped", record.round)
            record.stats.update(ade=None, fde=None, evaluated=0)
            self._store.close_round(record, PHASE_DONE)
            self._completed_rounds = record.round
            return
        selection = sample_clients(
            candidates,
            fraction=self.config.fraction_evaluate,
            minimum=self.config.min_evaluate_clients,
            over_selection=1.0,
            seed=self.config.seed,
            round_number=record.round,
            attempt=record.attempt,
            phase=KIND_EVALUATE,
        )
        record.deadline_unix = self._clock() + self.config.eval_timeout_s
        record.results_wanted = selection.results_wanted
        tasks = [
            TaskRecord(uuid.uuid4().hex, record.round, record.attempt, KIND_EVALUATE, cid, self._global_version)
            for cid in selection.client_ids
        ]
        self._store.start_evaluation(record, tasks)
        self._open = _OpenPhase(record, {t.task_id: t for t in tasks})

    def _close_evaluation(self, phase: _OpenPhase) -> None:
        record = phase.record
        summary = self._strategy.aggregate_evaluate(
            [EvaluationResult(r.num_examples, r.ade_m, r.fde_m, r.loss) for r in self._store.evaluations(record.round)]
        )
        if summary.ade_m is not None and summary.fde_m is not None:
            self._telemetry.eval_ade.set(summary.ade_m)
            self._telemetry.eval_fde.set(summary.fde_m)
        record.stats.update(ade=summary.ade_m, fde=summary.fde_m, evaluated=summary.evaluated)
        self._store.close_round(record, PHASE_DONE)
        self._open = None
        self._completed_rounds = record.round
        log.info("round %d evaluated by %d clients: ADE %s FDE %s", record.round, summary.evaluated, summary.ade_m, summary.fde_m)

    def _resume(self) -> None:
        """Rebuild the open phase from the store after a restart, replaying the journal."""
        record = self._store.open_round_record()
        if record is None:
            return
        record.deadline_unix = max(record.deadline_unix, self._clock() + self.config.resume_grace_s)
        if record.phase == PHASE_FIT:
            tasks = self._store.tasks(record.round, record.attempt, KIND_FIT)
            accumulator = self._strategy.aggregator(self._global_state)
            phase = _OpenPhase(record, {t.task_id: t for t in tasks}, accumulator=accumulator)
            for accepted in self._store.accepted_updates(record.round, record.attempt):
                update = parse_update(self._store.update_payload(accepted.task_id))
                # acknowledged updates count whatever the limits are now: no norm bound on replay
                accumulator.add(decode_delta(update, self._global_state, math.inf), accepted.num_examples)
                self._record_accepted(phase, accepted)
            self._open = phase
            log.info("resumed round %d with %d journaled update(s)", record.round, len(phase.done))
            return
        tasks = self._store.tasks(record.round, record.attempt, KIND_EVALUATE)
        if not tasks:
            self._start_evaluation(record)
            return
        done = {r.task_id for r in self._store.evaluations(record.round)}
        self._open = _OpenPhase(record, {t.task_id: t for t in tasks}, done=done)
        log.info("resumed the evaluation of round %d with %d result(s)", record.round, len(done))

    def history(self) -> list[dict[str, object]]:
        return round_history(self._store.rounds())


HISTORY_FIELDS = (
    "selected", "completed", "late", "rejected", "stragglers", "cancelled",
    "num_examples", "train_loss", "ade", "fde", "evaluated", "duration_s", "bytes_up", "bytes_down",
)


def round_history(records: list[RoundRecord]) -> list[dict[str, object]]:
    """One entry per completed round, its failed attempts counted in ``failed_attempts``."""
    failed: dict[int, int] = {}
    history = []
    for record in records:
        if record.phase == PHASE_FAILED:
            failed[record.round] = failed.get(record.round, 0) + 1
            continue
        if record.phase != PHASE_DONE:
            continue
        entry: dict[str, object] = {"round": record.round, "model_version": record.model_version + 1}
        for name in HISTORY_FIELDS:
            default = None if name in ("train_loss", "ade", "fde") else 0
            entry[name] = record.stats.get(name, default)
        entry["failed_attempts"] = failed.get(record.round, 0)
        history.append(entry)
    return history
