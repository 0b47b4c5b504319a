"""The fleet API of the aggregation server, with no transport in it.

Vehicles register, heartbeat, wait for a task, download the global model, upload an update and
report an evaluation; the gRPC servicer and the in-memory fleet both call exactly these methods.
The round driver (:mod:`fedvru.server.driver`) opens and closes the phases this service serves.

Waiting costs no thread: a vehicle with nothing to do subscribes a wake-up callback and is woken
only when a task for it appears (or the federation ends). Heartbeats and the connected count are
O(1) (:class:`~fedvru.server.registry.FleetRegistry`). Uploads are parsed and validated with no
lock held; the lock guards only in-memory bookkeeping and is never held across disk I/O.
"""

from __future__ import annotations

import logging
import threading
import time
import uuid
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field, replace

import torch

from fedvru.proto import tensor_pb2
from fedvru.server.config import ServerConfig
from fedvru.server.errors import ErrorKind, RequestRejected
from fedvru.server.registry import FleetRegistry
from fedvru.server.store import (
    PHASE_DONE,
    PHASE_FAILED,
    AcceptedUpdate,
    ClientRecord,
    EvaluationRecord,
    ModelSnapshot,
    RoundRecord,
    StateStore,
    TaskRecord,
)
from fedvru.server.strategy import Aggregator, ClientFitSettings, Strategy
from fedvru.server.telemetry import ServerTelemetry
from fedvru.server.validation import (
    check_evaluation_values,
    check_local_steps,
    check_registration,
    check_update_message,
    decode_delta,
    parse_update,
    update_size_bound,
)

log = logging.getLogger(__name__)

KIND_FIT = "fit"
KIND_EVALUATE = "evaluate"
PHASE_MARKS = ("dispatch", "first_result", "last_result", "close", "aggregate", "commit", "publish")


@dataclass(frozen=True)
class ModelVersion:
    """The global model as served: immutable, swapped as a whole when a round commits."""

    version: int
    sha256: str
    state: dict[str, torch.Tensor]
    payload: bytes  # serialized ModelState (raw tensors)


@dataclass(frozen=True)
class TaskOffer:
    task: TaskRecord
    settings: ClientFitSettings
    model_sha256: str
    deadline_in_s: float
    model_payload: bytes  # the model inline, when it fits in one download chunk; b"": download it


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
class OpenPhase:
    """The in-memory view of the open round phase; the store holds the durable truth."""

    record: RoundRecord
    tasks: dict[str, TaskRecord]
    settings: ClientFitSettings
    aggregator: Aggregator | None = None
    done: set[str] = field(default_factory=set)
    journaling: set[str] = field(default_factory=set)  # validated, being made durable
    closing: bool = False  # the driver is closing it: new results are late
    loss_weighted_sum: float = 0.0
    loss_examples: int = 0
    started_monotonic: float = field(default_factory=time.monotonic)
    pending_by_client: dict[str, TaskRecord] = field(init=False)  # O(1) answer to "what is my task?"

    def __post_init__(self) -> None:
        self.pending_by_client = {task.client_id: task for task in self.tasks.values() if task.task_id not in self.done}

    def enough_results(self) -> bool:
        return len(self.done) >= min(self.record.results_wanted, len(self.tasks))

    def bump(self, stat: str, amount: float = 1) -> None:
        self.record.stats[stat] = self.record.stats.get(stat, 0) + amount

    def mark(self, phase_mark: str, *, first_only: bool = False) -> None:
        """Record when a step of this phase happened, in seconds since the phase opened."""
        marks = self.record.stats.setdefault(f"{self.record.phase}_phases", {})
        if not (first_only and phase_mark in marks):
            marks[phase_mark] = time.monotonic() - self.started_monotonic

    def complete(self, task_id: str) -> None:
        self.done.add(task_id)
        task = self.tasks[task_id]
        if self.pending_by_client.get(task.client_id) is task:
            del self.pending_by_client[task.client_id]
        self.mark("first_result", first_only=True)
        self.mark("last_result")


def _reject(kind: ErrorKind, reason: str, message: str) -> RequestRejected:
    return RequestRejected(kind, reason, message)


def _check_example_count(claimed: int, registered: int) -> None:
    """A client may not weigh more than the examples it registered with."""
    if not 0 < claimed <= registered:
        raise _reject(
            ErrorKind.INVALID_ARGUMENT, "bad_num_examples", f"num_examples {claimed} is outside 1..{registered} (registered)"
        )


class FederationService:
    """What vehicles can do, and the state the round driver and the requests share."""

    def __init__(
        self,
        config: ServerConfig,
        store: StateStore,
        strategy: Strategy,
        telemetry: ServerTelemetry,
        clock: Callable[[], float] = time.time,
    ) -> None:
        self.config = config
        self.store = store
        self.strategy = strategy
        self.telemetry = telemetry
        self.clock = clock
        # Guards the open phase, the subscribers and the served model; never held across disk I/O.
        self.lock = threading.Condition(threading.Lock())
        # Decoding and accumulating an update are CPU-bound and hold the GIL between torch calls:
        # several at once only thrash (and multiply the decoded deltas held), so they take turns.
        self._compute_lock = threading.Lock()
        self.registry = FleetRegistry(
            store.clients(),
            window_s=config.heartbeat_interval_s * config.offline_after_missed_heartbeats,
            clock=clock,
            on_arrival=self._notify_driver,
        )
        telemetry.clients_connected.set_function(self.registry.connected_count)
        snapshot = store.latest_model()
        self.model = ModelVersion(snapshot.version, snapshot.sha256, snapshot.state, store.model_file_bytes(snapshot.version))
        # Versions share the architecture, so the bound of the first holds for all.
        self.max_update_bytes = min(config.max_update_bytes, update_size_bound(snapshot.state))
        strategy.load_state_dict(store.strategy_state(snapshot.version))
        self.completed_rounds = store.completed_rounds()
        self.open: OpenPhase | None = None
        self.stopping = False
        self.finish_reason: str | None = None  # set when the federation ends before num_rounds (its privacy budget is spent)
        self._subscribers: dict[str, Callable[[], None]] = {}
        self._told_finished: set[str] = set()
        self._late_tasks: set[str] = set()

    # -- shared state ---------------------------------------------------------------

    @property
    def finished(self) -> bool:
        rounds_done = self.config.num_rounds > 0 and self.completed_rounds >= self.config.num_rounds
        return (rounds_done or self.finish_reason is not None) and self.open is None

    @property
    def model_version(self) -> int:
        return self.model.version

    def _notify_driver(self) -> None:
        with self.lock:
            self.lock.notify_all()

    def wake(self, client_ids: Iterable[str] | None = None) -> None:
        """Wake the waiting vehicles among ``client_ids`` (all of them if None); call with the lock held."""
        if client_ids is None:
            wakers = list(self._subscribers.values())
        else:
            wakers = [self._subscribers[cid] for cid in client_ids if cid in self._subscribers]
        for wake in wakers:
            wake()
        self.lock.notify_all()

    def wake_all(self) -> None:
        with self.lock:
            self.wake()

    def install_model(self, snapshot: ModelSnapshot, payload: bytes) -> None:
        """Serve a newly committed version; call with the lock held."""
        self.model = ModelVersion(snapshot.version, snapshot.sha256, snapshot.state, payload)
        self.telemetry.model_version.set(snapshot.version)

    def all_connected_told_finished(self) -> bool:
        with self.lock:
            told = set(self._told_finished)
        return set(self.registry.connected()) <= told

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
        self.store.save_client(record)
        self.registry.admit(record)
        log.info("client %s registered (%d train / %d test examples, domain %s)", client_id, record.num_train_examples,
                 record.num_test_examples, record.domain or "-")
        return client_id

    def _require_client(self, client_id: str) -> ClientRecord:
        record = self.registry.get(client_id)
        if record is None:
            raise _reject(ErrorKind.NOT_FOUND, "unknown_client", f"unknown client id {client_id[:80]!r}; register first")
        return record

    def heartbeat(self, client_id: str) -> None:
        self._require_client(client_id)
        self.registry.touch(client_id)

    def leave(self, client_id: str) -> None:
        self._require_client(client_id)
        self.registry.remove(client_id)
        self.store.mark_left(client_id)

    # -- tasks ------------------------------------------------------------------------

    def poll_task(self, client_id: str) -> PullResult | None:
        """This client's answer now: its task, or that the federation finished; None when there is nothing yet."""
        self._require_client(client_id)
        self.registry.touch(client_id)
        with self.lock:
            if self.finished:
                self._told_finished.add(client_id)
                return PullResult(None, 0.0, True)
            offer = self._offer_for(client_id)
        if offer is None:
            return None
        self.telemetry.bytes_down.inc(len(offer.model_payload))
        return PullResult(offer, 0.0, False)

    def no_task(self) -> PullResult:
        return PullResult(None, self.config.no_task_retry_s, False)

    def subscribe(self, client_id: str, wake: Callable[[], None]) -> Callable[[], None]:
        """Have ``wake`` called (with the lock held: it must only schedule) when this client has news.

        One waiter per client: a newer pull replaces an older one, which then times out on its
        own. A subscribed client counts as connected (it is waiting on a held pull) until it
        unsubscribes. Returns the unsubscribe function; call it once.
        """
        with self.lock:
            self._subscribers[client_id] = wake
        self.registry.hold(client_id)

        def unsubscribe() -> None:
            with self.lock:
                if self._subscribers.get(client_id) is wake:
                    del self._subscribers[client_id]
            self.registry.release(client_id)

        return unsubscribe

    def _offer_for(self, client_id: str) -> TaskOffer | None:
        phase = self.open
        if phase is None or phase.closing:
            return None
        task = phase.pending_by_client.get(client_id)
        if task is None:
            return None
        payload = self.model.payload
        inline = payload if len(payload) <= self.config.chunk_bytes else b""
        phase.bump("bytes_down", len(inline))
        return TaskOffer(
            task=task,
            settings=phase.settings,
            model_sha256=self.model.sha256,
            deadline_in_s=max(0.0, phase.record.deadline_unix - self.clock()),
            model_payload=inline,
        )

    def model_payload(self, client_id: str, version: int) -> bytes:
        """The serialized ModelState of the current global model (raw tensors)."""
        self._require_client(client_id)
        self.registry.touch(client_id)
        with self.lock:
            model = self.model
            if version != model.version:
                raise _reject(
                    ErrorKind.NOT_FOUND,
                    "model_version_unavailable",
                    f"model version {version} is not served; the current version is {model.version}",
                )
            if self.open is not None:
                self.open.bump("bytes_down", len(model.payload))
        self.telemetry.bytes_down.inc(len(model.payload))
        return model.payload

    # -- results ------------------------------------------------------------------------

    def _count_rejection(self, error: RequestRejected, task: TaskRecord | None) -> RequestRejected:
        self.telemetry.updates_rejected.labels(reason=error.reason).inc()
        with self.lock:
            if task is not None and self._is_open_task(task):
                assert self.open is not None
                self.open.bump("rejected")
        return error

    def _is_open_task(self, task: TaskRecord) -> bool:
        return self.open is not None and not self.open.closing and task.task_id in self.open.tasks

    def _find_task(self, task_id: str) -> TaskRecord | None:
        """The open phase's tasks from memory; only tasks of closed phases are looked up in the store."""
        with self.lock:
            task = self.open.tasks.get(task_id) if self.open is not None else None
        return task if task is not None else self.store.task(task_id)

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

    def _check_still_open(self, task: TaskRecord, already_done: Callable[[str], bool]) -> OpenPhase:
        """Refuse duplicates and late arrivals; returns the open phase. Call with the lock held.

        A task of the open phase is answered from memory: whatever the store has accepted for it
        is in ``done`` or still in ``journaling``. Only tasks of closed phases (late or repeated
        results) go to the store.
        """
        phase = self.open
        if self._is_open_task(task):
            assert phase is not None
            if task.task_id in phase.done or task.task_id in phase.journaling:
                raise _reject(ErrorKind.ALREADY_EXISTS, "duplicate", f"task {task.task_id} already has an accepted result")
            return phase
        if already_done(task.task_id):
            raise _reject(ErrorKind.ALREADY_EXISTS, "duplicate", f"task {task.task_id} already has an accepted result")
        if task.task_id not in self._late_tasks:  # a vehicle repeating its late result counts once
            self._late_tasks.add(task.task_id)
            self.telemetry.updates_late.inc()
            if phase is not None and (phase.record.round, phase.record.attempt) == (task.round, task.attempt):
                phase.bump("late")  # the phase is closing or evaluating; its row is rewritten when it closes
            else:
                self.store.add_to_round_stat(task.round, task.attempt, "late", 1)
        raise _reject(ErrorKind.FAILED_PRECONDITION, "late", f"round {task.round} closed before task {task.task_id} reported")

    def submit_update(self, client_id: str, task_id: str, payload: bytes) -> None:
        """Validate, journal and accumulate one client update; raise RequestRejected otherwise.

        The payload is parsed and checked without any lock held: its size was bounded by the
        model's (``max_update_bytes``) before it was read, so one vehicle's hostile update costs
        at most what an honest one does, and never delays another vehicle's.
        """
        task: TaskRecord | None = None
        try:
            client = self._require_client(client_id)
            self.registry.touch(client_id)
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
            check_local_steps(update.local_steps, update.num_examples, self.config.local_epochs, self.config.batch_size)
            with self.lock:
                self._check_still_open(task, self.store.is_accepted)
                base_state = self.model.state
            check_update_message(update, base_state)
            with self._compute_lock:
                started = time.perf_counter()
                delta = decode_delta(update, base_state, self.config.max_update_l2_norm)
            accepted = AcceptedUpdate(task.task_id, client_id, int(update.num_examples), update.metrics.get("train_loss"), len(payload))
            with self.lock:
                phase = self._check_still_open(task, self.store.is_accepted)
                assert phase.aggregator is not None
                phase.journaling.add(task.task_id)  # the round now waits for this update before closing
            try:
                self.store.journal_update(task, accepted, payload)
                with self._compute_lock:
                    phase.aggregator.add(delta, accepted.num_examples, update.local_steps)
            except BaseException:
                with self.lock:
                    phase.journaling.discard(task.task_id)
                    self.lock.notify_all()
                raise
            with self.lock:  # one critical section: the round cannot close between these two
                phase.journaling.discard(task.task_id)
                record_accepted(phase, accepted)
                self.lock.notify_all()
            self.telemetry.updates_accepted.inc()
            self.telemetry.bytes_up.inc(len(payload))
            self.telemetry.update_seconds.observe(time.perf_counter() - started)
        except RequestRejected as error:
            raise self._count_rejection(error, task) from None

    def report_evaluation(self, report: EvaluationReport) -> None:
        task: TaskRecord | None = None
        try:
            client = self._require_client(report.client_id)
            task = self._check_task(report.client_id, report.task_id, KIND_EVALUATE, report.round)
            check_evaluation_values(report.ade_m, report.fde_m, report.loss)
            _check_example_count(report.num_examples, client.num_test_examples)
            with self.lock:
                phase = self._check_still_open(task, self.store.is_evaluated)
                phase.journaling.add(task.task_id)
            record = EvaluationRecord(task.task_id, report.client_id, report.num_examples, report.ade_m, report.fde_m, report.loss)
            try:
                self.store.record_evaluation(task, record)
            finally:
                with self.lock:
                    phase.journaling.discard(task.task_id)
                    self.lock.notify_all()
            with self.lock:
                phase.complete(task.task_id)
                self.lock.notify_all()
        except RequestRejected as error:
            raise self._count_rejection(error, task) from None

    def history(self) -> list[dict[str, object]]:
        return round_history(self.store.rounds())


def record_accepted(phase: OpenPhase, accepted: AcceptedUpdate) -> None:
    """Count an update whose delta is in the phase's aggregator."""
    phase.complete(accepted.task_id)
    phase.bump("bytes_up", accepted.bytes_up)
    if accepted.train_loss is not None:
        phase.loss_weighted_sum += accepted.train_loss * accepted.num_examples
        phase.loss_examples += accepted.num_examples


HISTORY_FIELDS = (
    "selected", "completed", "late", "rejected", "stragglers", "cancelled",
    "num_examples", "train_loss", "ade", "fde", "evaluated", "duration_s", "bytes_up", "bytes_down", "epsilon",
)


def round_history(records: list[RoundRecord]) -> list[dict[str, object]]:
    """One entry per completed round, its failed attempts counted in ``failed_attempts``.

    ``phases`` holds the server's own timings of the fit phase, in seconds since it opened:
    tasks dispatched, first and last result accepted, close decided, aggregate computed, model
    committed (durable) and published (served).
    """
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
            default = None if name in ("train_loss", "ade", "fde", "epsilon") else 0
            entry[name] = record.stats.get(name, default)
        entry["phases"] = record.stats.get("fit_phases", {})
        entry["failed_attempts"] = failed.get(record.round, 0)
        history.append(entry)
    return history

