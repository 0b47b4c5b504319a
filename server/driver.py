"""The round driver: the one loop that runs a federation, over gRPC and in memory alike.

It opens a round when enough vehicles are connected, samples who takes part (with
over-selection), publishes their tasks (waking exactly those vehicles), waits until the wanted
results arrived or the deadline passed, and closes the phase: aggregate and commit a new model
version if the quorum was met, otherwise count the failure and retry; then the evaluation phase.
It talks to vehicles only through :class:`~fedvru.server.service.FederationService`, whichever
transport carries their calls, so what a simulation measures is what the server runs.

Disk I/O (opening a round, the commit's fsync) happens with no lock held: requests keep being
served while a round closes, and results that arrive meanwhile are refused as late.
"""

from __future__ import annotations

import logging
import math
import threading
import time
import uuid
from collections.abc import Callable

from fedvru.server.privacy import DpAggregator, PrivacyMechanism, RoundPlan, privacy_settings
from fedvru.server.selection import poisson_sample, sample_clients
from fedvru.server.service import KIND_EVALUATE, KIND_FIT, FederationService, ModelVersion, OpenPhase, record_accepted
from fedvru.server.store import PHASE_DONE, PHASE_EVALUATE, PHASE_FAILED, PHASE_FIT, RoundRecord, TaskRecord
from fedvru.common.training.local import EvaluationResult
from fedvru.server.strategy import AggregationError, Aggregator, ClientFitSettings
from fedvru.server.validation import decode_delta, first_non_finite, parse_update

log = logging.getLogger(__name__)

_WAIT_SLICE_S = 1.0


class RoundDriver:
    """Runs rounds on a FederationService until the federation finishes or ``stop`` is set.

    Constructing it resumes the open round from the store, before anything is served: a
    restarted server must know its open tasks when the first vehicle reconnects.
    """

    def __init__(self, service: FederationService, on_commit: Callable[[int, ModelVersion], None] | None = None) -> None:
        """``on_commit(round, model)`` is called (from the driver's thread) with every committed model."""
        self._service = service
        self._on_commit = on_commit
        self._config = service.config
        self._store = service.store
        self._strategy = service.strategy
        self._telemetry = service.telemetry
        dp = privacy_settings(self._config)
        # DP off: None, and the rounds run exactly as without the privacy module
        self._privacy = PrivacyMechanism(dp, self._store.committed_round_stats(), self._store.privacy_state()) if dp else None
        if self._privacy is not None:
            self._telemetry.privacy_epsilon.set(self._privacy.epsilon)
        self._resume()
        self._refresh_gauges()

    def run(self, stop: threading.Event) -> None:
        service = self._service
        while not stop.is_set() and not service.finished:
            with service.lock:
                phase = service.open
                if phase is not None and not (phase.enough_results() or phase.record.deadline_unix <= service.clock()):
                    service.lock.wait(min(phase.record.deadline_unix - service.clock(), _WAIT_SLICE_S))
                    continue
                if phase is not None:
                    phase.closing = True  # from here on, results are late
            if phase is None:
                self._start_fit(stop)
            else:
                self._close(phase)
        service.wake_all()  # finished or stopping: every waiting vehicle hears it now

    # -- opening ------------------------------------------------------------------------

    def _fit_candidates(self) -> list[str]:
        registry = self._service.registry
        return [cid for cid in registry.connected() if (c := registry.get(cid)) is not None and c.num_train_examples > 0]

    def _start_fit(self, stop: threading.Event) -> None:
        service, config = self._service, self._config
        wait_until = time.monotonic() + config.min_available_timeout_s
        candidates: list[str] = []
        with service.lock:
            while True:
                # the O(1) count first: the O(connected) list only once it can be enough
                connected = service.registry.connected_count()
                if connected >= config.min_available_clients:
                    candidates = self._fit_candidates()
                    if len(candidates) >= config.min_available_clients:
                        break
                remaining_s = wait_until - time.monotonic()
                if stop.is_set():
                    return
                if remaining_s <= 0:
                    self._telemetry.availability_timeouts.inc()
                    log.warning(
                        "only %d of %d required clients available after %.0f s; still waiting",
                        len(candidates) if connected >= config.min_available_clients else connected,
                        config.min_available_clients, config.min_available_timeout_s,
                    )
                    return
                service.lock.wait(min(remaining_s, _WAIT_SLICE_S))
        round_number = service.completed_rounds + 1
        attempt = self._store.failed_attempts(round_number) + 1
        stats: dict[str, object] = {}
        if self._privacy is None:
            selection = sample_clients(
                candidates,
                fraction=config.fraction_fit,
                minimum=config.min_fit_clients,
                over_selection=config.over_selection,
                seed=config.seed,
                round_number=round_number,
                attempt=attempt,
                phase=KIND_FIT,
            )
        else:
            plan = self._privacy.plan(len(candidates))
            if not isinstance(plan, RoundPlan):
                self._finish_early(plan)
                return
            selection = poisson_sample(candidates, rate=plan.sampling_rate)
            stats.update(plan.stats())
        now = service.clock()
        model = service.model
        record = RoundRecord(
            round=round_number,
            attempt=attempt,
            phase=PHASE_FIT,
            model_version=model.version,
            results_wanted=selection.results_wanted,
            deadline_unix=now + config.round_timeout_s,
            started_unix=now,
            closed_unix=None,
            stats={"selected": len(selection.client_ids), **stats},
        )
        tasks = [TaskRecord(uuid.uuid4().hex, round_number, attempt, KIND_FIT, cid, model.version) for cid in selection.client_ids]
        phase = OpenPhase(record, {t.task_id: t for t in tasks}, self._fit_settings(record), self._fit_aggregator(record))
        self._store.open_round(record, tasks)
        self._publish(phase)
        self._telemetry.clients_selected.set(len(tasks))
        log.info("round %d (attempt %d): %d clients selected", round_number, attempt, len(tasks))

    def _fit_settings(self, record: RoundRecord) -> ClientFitSettings:
        settings = self._strategy.configure_fit(record.round)
        return settings if self._privacy is None else self._privacy.fit_settings(settings, record.stats)

    def _fit_aggregator(self, record: RoundRecord) -> Aggregator:
        """The strategy's aggregator, or under DP the clipped, noised sum over the expected count of the round's plan."""
        state = self._service.model.state
        return self._strategy.aggregator(state) if self._privacy is None else self._privacy.aggregator(state, record.stats)

    def _finish_early(self, why: str) -> None:
        """End the federation before num_rounds: no round may open (its privacy budget is spent)."""
        with self._service.lock:
            self._service.finish_reason = why
        log.warning("the federation finishes after %d round(s): %s", self._service.completed_rounds, why)

    def _publish(self, phase: OpenPhase) -> None:
        service = self._service
        with service.lock:
            service.open = phase
            phase.mark("dispatch")
            service.wake(phase.pending_by_client)
        self._refresh_gauges()

    # -- closing ------------------------------------------------------------------------

    def _close(self, phase: OpenPhase) -> None:
        service = self._service
        with service.lock:
            while phase.journaling:  # validated before the close: let them land (an fsync away)
                service.lock.wait(0.05)
            phase.mark("close")
        started = time.perf_counter()
        if phase.record.phase == PHASE_FIT:
            self._close_fit(phase)
        else:
            self._close_evaluation(phase)
        self._telemetry.close_seconds.observe(time.perf_counter() - started)
        self._refresh_gauges()

    def _close_fit(self, phase: OpenPhase) -> None:
        service, record = self._service, phase.record
        now = service.clock()
        record.closed_unix = now
        accepted = len(phase.done)
        unfinished = len(phase.tasks) - accepted
        deadline_passed = not phase.enough_results()
        record.stats.update(
            completed=accepted,
            stragglers=unfinished if deadline_passed else 0,
            cancelled=0 if deadline_passed else unfinished,
            duration_s=now - record.started_unix,
            num_examples=phase.aggregator.total_examples if phase.aggregator else 0,
            train_loss=phase.loss_weighted_sum / phase.loss_examples if phase.loss_examples else None,
        )
        if deadline_passed:
            self._telemetry.stragglers.inc(unfinished)
        self._telemetry.round_duration.observe(now - record.started_unix)
        self._telemetry.clients_selected.set(0)
        if accepted < self._config.min_fit_results:
            self._fail_attempt(record, f"{accepted} of {self._config.min_fit_results} required updates by the deadline")
            return
        assert phase.aggregator is not None
        strategy_before = self._strategy.state_dict()
        try:
            new_state = self._strategy.aggregate_fit(service.model.state, phase.aggregator)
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
        phase.mark("aggregate")
        privacy_state = None
        if self._privacy is not None:
            assert isinstance(phase.aggregator, DpAggregator)
            record.stats.update(self._privacy.spend(phase.aggregator))
            privacy_state = self._privacy.state_json()
        evaluate = self._strategy.configure_evaluate(record.round)
        snapshot, payload = self._store.commit_round(
            record, new_state, self._strategy.state_dict(), PHASE_EVALUATE if evaluate else PHASE_DONE, privacy_state
        )
        phase.mark("commit")
        self._store.release_update_slots(record)
        with service.lock:
            service.install_model(snapshot, payload)
            service.open = None
            if not evaluate:
                service.completed_rounds = record.round
            phase.mark("publish")
        self._observe_phases(record)
        self._store.update_round_stats(record)
        if self._on_commit is not None:
            self._on_commit(record.round, service.model)
        self._telemetry.rounds_completed.inc()
        if record.stats["train_loss"] is not None:
            self._telemetry.train_loss.set(record.stats["train_loss"])
        if self._privacy is not None:
            self._telemetry.privacy_epsilon.set(self._privacy.epsilon)
        log.info(
            "round %d closed: %d/%d updates, model v%d, train loss %s%s",
            record.round, accepted, len(phase.tasks), snapshot.version, record.stats["train_loss"],
            "" if self._privacy is None else f", epsilon {self._privacy.epsilon:.4f} (delta {self._privacy.settings.delta:g})",
        )
        if evaluate:
            record.phase = PHASE_EVALUATE
            self._start_evaluation(record)

    def _observe_phases(self, record: RoundRecord) -> None:
        """Each step's offset from the phase's opening, as a Prometheus histogram per step."""
        for step, offset_s in record.stats.get(f"{PHASE_FIT}_phases", {}).items():
            self._telemetry.round_phase_seconds.labels(phase=step).observe(offset_s)

    def _fail_attempt(self, record: RoundRecord, why: str) -> None:
        """Close the fit attempt without a new model; the round is retried as a new attempt."""
        self._store.close_round(record, PHASE_FAILED)
        self._store.release_update_slots(record)
        self._telemetry.rounds_failed.inc()
        with self._service.lock:
            self._service.open = None
        log.warning("round %d attempt %d failed: %s", record.round, record.attempt, why)

    def _start_evaluation(self, record: RoundRecord) -> None:
        service, config = self._service, self._config
        registry = service.registry
        candidates = [cid for cid in registry.connected() if (c := registry.get(cid)) is not None and c.num_test_examples > 0]
        if not candidates:
            log.warning("round %d: no client with test data is connected; evaluation skipped", record.round)
            record.stats.update(ade=None, fde=None, evaluated=0)
            self._store.close_round(record, PHASE_DONE)
            with service.lock:
                service.completed_rounds = record.round
            return
        selection = sample_clients(
            candidates,
            fraction=config.fraction_evaluate,
            minimum=config.min_evaluate_clients,
            over_selection=1.0,
            seed=config.seed,
            round_number=record.round,
            attempt=record.attempt,
            phase=KIND_EVALUATE,
        )
        record.deadline_unix = service.clock() + config.eval_timeout_s
        record.results_wanted = selection.results_wanted
        version = service.model.version
        tasks = [TaskRecord(uuid.uuid4().hex, record.round, record.attempt, KIND_EVALUATE, cid, version) for cid in selection.client_ids]
        self._store.start_evaluation(record, tasks)
        self._publish(OpenPhase(record, {t.task_id: t for t in tasks}, self._strategy.configure_fit(record.round)))

    def _close_evaluation(self, phase: OpenPhase) -> None:
        service, record = self._service, phase.record
        summary = self._strategy.aggregate_evaluate(
            [EvaluationResult(r.num_examples, r.ade_m, r.fde_m, r.loss) for r in self._store.evaluations(record.round)]
        )
        if summary.ade_m is not None and summary.fde_m is not None:
            self._telemetry.eval_ade.set(summary.ade_m)
            self._telemetry.eval_fde.set(summary.fde_m)
        record.stats.update(ade=summary.ade_m, fde=summary.fde_m, evaluated=summary.evaluated)
        self._store.close_round(record, PHASE_DONE)
        with service.lock:
            service.open = None
            service.completed_rounds = record.round
        log.info("round %d evaluated by %d clients: ADE %s FDE %s", record.round, summary.evaluated, summary.ade_m, summary.fde_m)

    # -- restart ------------------------------------------------------------------------

    def _resume(self) -> None:
        """Rebuild the open phase from the store after a restart, replaying the journal."""
        service = self._service
        record = self._store.open_round_record()
        if record is None:
            return
        record.deadline_unix = max(record.deadline_unix, service.clock() + self._config.resume_grace_s)
        settings = self._fit_settings(record)
        if record.phase == PHASE_FIT:
            tasks = self._store.tasks(record.round, record.attempt, KIND_FIT)
            aggregator = self._fit_aggregator(record)
            phase = OpenPhase(record, {t.task_id: t for t in tasks}, settings, aggregator)
            for accepted in self._store.accepted_updates(record.round, record.attempt):
                update = parse_update(self._store.update_payload(accepted.task_id))
                # acknowledged updates count whatever the limits are now: no norm bound on replay
                aggregator.add(decode_delta(update, service.model.state, math.inf), accepted.num_examples, update.local_steps)
                record_accepted(phase, accepted)
            service.open = phase
            log.info("resumed round %d with %d journaled update(s)", record.round, len(phase.done))
            return
        tasks = self._store.tasks(record.round, record.attempt, KIND_EVALUATE)
        if not tasks:
            self._start_evaluation(record)
            return
        phase = OpenPhase(record, {t.task_id: t for t in tasks}, settings)
        for result in self._store.evaluations(record.round):
            phase.complete(result.task_id)
        service.open = phase
        log.info("resumed the evaluation of round %d with %d result(s)", record.round, len(phase.done))

    def _refresh_gauges(self) -> None:
        service = self._service
        open_phase = service.open
        self._telemetry.current_round.set(open_phase.record.round if open_phase else service.completed_rounds)
        self._telemetry.model_version.set(service.model.version)

