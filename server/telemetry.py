"""Prometheus metrics of the aggregation server; every name starts with ``fedvru_``."""

from __future__ import annotations

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram

ROUND_DURATION_BUCKETS_S = (0.1, 0.25, 0.5, 1, 2.5, 5, 10, 20, 30, 60, 120, 300, 600)
PHASE_BUCKETS_S = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05) + ROUND_DURATION_BUCKETS_S


class ServerTelemetry:
    """The server's metrics, on a registry of their own (several servers can share a process)."""

    def __init__(self, registry: CollectorRegistry | None = None) -> None:
        self.registry = registry if registry is not None else CollectorRegistry()
        r = self.registry
        self.current_round = Gauge("fedvru_round_current", "Round currently open (or last completed)", registry=r)
        self.rounds_completed = Counter("fedvru_rounds_completed_total", "Rounds that produced a new model", registry=r)
        self.rounds_failed = Counter(
            "fedvru_rounds_failed_total", "Round attempts that missed their quorum or whose aggregate was refused", registry=r
        )
        self.aggregates_refused = Counter(
            "fedvru_aggregates_refused_total", "Aggregates not committed because they held NaN or Inf", registry=r
        )
        self.round_duration = Histogram(
            "fedvru_round_duration_seconds", "Fit phase duration", buckets=ROUND_DURATION_BUCKETS_S, registry=r
        )
        self.update_seconds = Histogram(
            "fedvru_update_processing_seconds", "Decode, validate, journal and accumulate one accepted update",
            buckets=(0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1, 2.5), registry=r,
        )
        self.round_phase_seconds = Histogram(
            "fedvru_round_phase_seconds",
            "When each step of a fit phase happened, in seconds after it opened "
            "(dispatch, first_result, last_result, close, aggregate, commit, publish)",
            ["phase"], buckets=PHASE_BUCKETS_S,
            registry=r,
        )
        self.close_seconds = Histogram(
            "fedvru_round_close_seconds", "Aggregate and commit a fit phase, or close an evaluation",
            buckets=(0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1, 2.5), registry=r,
        )
        self.clients_connected = Gauge("fedvru_clients_connected", "Clients seen within the heartbeat window", registry=r)
        self.clients_selected = Gauge("fedvru_clients_selected", "Clients asked in the open round", registry=r)
        self.availability_timeouts = Counter(
            "fedvru_availability_timeouts_total", "Waits for min_available_clients that timed out", registry=r
        )
        self.updates_accepted = Counter("fedvru_updates_accepted_total", "Model updates accepted", registry=r)
        self.updates_rejected = Counter(
            "fedvru_updates_rejected_total", "Model updates rejected", ["reason"], registry=r
        )
        self.updates_late = Counter("fedvru_updates_late_total", "Updates that arrived after their round closed", registry=r)
        self.stragglers = Counter("fedvru_stragglers_total", "Selected clients with no update at the deadline", registry=r)
        self.requests_rejected = Counter(
            "fedvru_requests_rejected_total", "Requests refused with an error status", ["method", "reason"], registry=r
        )
        self.bytes_up = Counter("fedvru_bytes_up_total", "Update bytes received from clients", registry=r)
        self.bytes_down = Counter("fedvru_bytes_down_total", "Model bytes sent to clients", registry=r)
        self.train_loss = Gauge("fedvru_train_loss", "Example-weighted client train loss of the last round", registry=r)
        self.eval_ade = Gauge("fedvru_eval_ade_meters", "Federated evaluation ADE of the last evaluated round", registry=r)
        self.eval_fde = Gauge("fedvru_eval_fde_meters", "Federated evaluation FDE of the last evaluated round", registry=r)
        self.model_version = Gauge("fedvru_model_version", "Version of the current global model", registry=r)
        self.privacy_epsilon = Gauge(
            "fedvru_privacy_epsilon",
            "Client-level DP: epsilon(dp_delta) spent by the committed rounds (RDP accountant); 0 with DP off",
            registry=r,
        )
