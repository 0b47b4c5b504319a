"""Server settings: one frozen dataclass, documented field by field (``fedvru server --help``)."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from fedvru.common.config import require, setting
from fedvru.common.retry_policy import reconnect_window_s

EncodingName = Literal["raw", "fp16", "int8", "topk"]


@dataclass(frozen=True)
class ServerConfig:
    listen_address: str = setting("127.0.0.1:50051", "gRPC address to listen on (use 0.0.0.0:PORT in a container)")
    metrics_address: str = setting("127.0.0.1", "address of the Prometheus metrics endpoint")
    metrics_port: int = setting(9100, "port of the Prometheus metrics endpoint (0 disables it)")
    state_dir: Path = setting(Path("fedvru-state"), "folder holding models, round journal and strategy state")
    num_rounds: int = setting(10, "rounds to complete before the federation finishes (0: run until stopped)")
    seed: int = setting(0, "seed of client sampling and of the initial model")
    model: str = setting("lstm-ed", "registry name of the trajectory model")
    model_hparams_json: str = setting("{}", "model hyper-parameters as a JSON object")
    strategy: Literal["fedavg", "fedprox", "median", "trimmed-mean", "krum"] = setting("fedprox", "aggregation strategy")
    proximal_mu: float = setting(0.01, "FedProx proximal coefficient mu sent to clients (fedprox only)")
    trim_fraction: float = setting(
        0.1,
        "trimmed-mean: fraction beta in [0, 0.5) of a round's K updates dropped at each end of every coordinate "
        "(ceil(beta*K) values, at most down to the median)",
    )
    krum_byzantine: int = setting(
        1, "krum: number f of hostile updates a round is assumed to hold; a round needs >= max(2f+3, f+m) updates"
    )
    krum_select: int = setting(1, "krum: number m of best-scored updates averaged (Multi-Krum); 1 is Krum")
    server_learning_rate: float = setting(1.0, "step size applied to the averaged delta")
    server_momentum: float = setting(0.0, "server momentum on the averaged delta (FedAvgM); 0 disables")
    local_epochs: int = setting(1, "local epochs per fit task")
    batch_size: int = setting(16, "windows per local training batch")
    learning_rate: float = setting(1e-3, "client learning rate")
    update_encoding: EncodingName = setting("raw", "encoding clients use for their update")
    topk_fraction: float = setting(0.01, "fraction of values a top-k sparse update keeps per tensor")
    update_kind: Literal["delta", "full"] = setting("delta", "clients send weight deltas or full weights")
    min_available_clients: int = setting(2, "connected clients needed before a round starts")
    min_available_timeout_s: float = setting(60.0, "how long one wait for available clients lasts before it is counted and retried")
    fraction_fit: float = setting(1.0, "fraction of available clients sampled per round")
    min_fit_clients: int = setting(2, "fewest clients sampled per round")
    over_selection: float = setting(1.0, "sample this many times the target and keep the fastest (FedScale uses 1.3)")
    min_fit_results: int = setting(1, "quorum: updates needed for a round to succeed at its deadline")
    round_timeout_s: float = setting(60.0, "fit deadline; the round closes with what arrived by then")
    eval_every: int = setting(1, "run federated evaluation every N rounds (0 disables)")
    fraction_evaluate: float = setting(1.0, "fraction of available clients asked to evaluate")
    min_evaluate_clients: int = setting(1, "fewest clients asked to evaluate")
    eval_timeout_s: float = setting(30.0, "deadline of an evaluation phase")
    heartbeat_interval_s: float = setting(10.0, "how often clients send a heartbeat")
    offline_after_missed_heartbeats: int = setting(2, "a client silent for this many intervals counts as disconnected")
    max_long_poll_s: float = setting(20.0, "longest a task pull is held open")
    no_task_retry_s: float = setting(0.5, "retry hint sent with an empty pull")
    chunk_bytes: int = setting(1 << 20, "bytes per model download chunk")
    max_chunk_bytes: int = setting(4 << 20, "largest upload chunk accepted")
    max_update_bytes: int = setting(
        256 << 20, "largest serialized update accepted (each update is also bounded by the model's own encoded size)"
    )
    max_update_l2_norm: float = setting(
        1000.0,
        "refuse an update whose delta has a larger L2 norm (reason 'update_norm'): one vehicle's pull on the "
        "model is bounded and the weighted sum cannot overflow",
    )
    max_examples_per_client: int = setting(
        10_000_000, "largest train or test example count a vehicle may register: the cap on its aggregation weight"
    )
    resume_grace_s: float = setting(
        reconnect_window_s(),
        "after a restart, the open round stays open at least this long so vehicles can deliver finished work "
        "(default: the reconnect window of vehicles with default retry settings)",
    )
    grpc_workers: int = setting(8, "threads for requests' blocking work (disk writes, decoding updates); a waiting vehicle holds none")
    tls_cert_file: Path | None = setting(None, "server certificate chain (PEM); with tls_key_file it turns on TLS")
    tls_key_file: Path | None = setting(None, "private key (PEM) of tls_cert_file")
    tls_client_ca_file: Path | None = setting(
        None, "CA (PEM) that vehicle certificates must chain to: mutual TLS, a certificate's common name is its vehicle id"
    )
    tokens_file: Path | None = setting(
        None, "file of 'vehicle_id sha256-hex-of-token [revoked]' lines; vehicles send 'authorization: Bearer <token>'"
    )
    insecure: bool = setting(False, "explicitly allow plaintext gRPC and unauthenticated vehicles (loopback tests only)")

    def __post_init__(self) -> None:
        require(self.num_rounds >= 0, "num_rounds must be >= 0")
        require(self.min_available_clients >= 1, "min_available_clients must be >= 1")
        require(self.min_fit_clients >= 1, "min_fit_clients must be >= 1")
        require(0.0 < self.fraction_fit <= 1.0, "fraction_fit must be in (0, 1]")
        require(0.0 < self.fraction_evaluate <= 1.0, "fraction_evaluate must be in (0, 1]")
        require(self.over_selection >= 1.0, "over_selection must be >= 1")
        require(self.min_fit_results >= 1, "min_fit_results must be >= 1")
        require(self.round_timeout_s > 0 and self.eval_timeout_s > 0, "round and eval timeouts must be > 0")
        require(self.min_available_timeout_s > 0, "min_available_timeout_s must be > 0")
        require(self.eval_every >= 0, "eval_every must be >= 0")
        require(self.proximal_mu >= 0, "proximal_mu must be >= 0")
        require(0.0 <= self.trim_fraction < 0.5, "trim_fraction must be in [0, 0.5)")
        require(self.krum_byzantine >= 0, "krum_byzantine must be >= 0")
        require(self.krum_select >= 1, "krum_select must be >= 1")
        require(self.server_learning_rate > 0, "server_learning_rate must be > 0")
        require(0.0 <= self.server_momentum < 1.0, "server_momentum must be in [0, 1)")
        require(self.local_epochs >= 1 and self.batch_size >= 1, "local_epochs and batch_size must be >= 1")
        require(self.learning_rate > 0, "learning_rate must be > 0")
        require(0.0 < self.topk_fraction <= 1.0, "topk_fraction must be in (0, 1]")
        require(self.heartbeat_interval_s > 0 and self.offline_after_missed_heartbeats >= 1, "heartbeat settings must be positive")
        require(self.max_long_poll_s > 0 and self.no_task_retry_s >= 0, "long-poll settings must be positive")
        require(0 < self.chunk_bytes <= self.max_chunk_bytes, "chunk_bytes must be in (0, max_chunk_bytes]")
        require(self.max_update_bytes > 0, "max_update_bytes must be > 0")
        require(math.isfinite(self.max_update_l2_norm) and self.max_update_l2_norm > 0, "max_update_l2_norm must be finite and > 0")
        require(self.max_examples_per_client >= 1, "max_examples_per_client must be >= 1")
        require(math.isfinite(self.resume_grace_s) and self.resume_grace_s >= 0, "resume_grace_s must be finite and >= 0")
        require(self.grpc_workers >= 4, "grpc_workers must be >= 4")
        require(0 <= self.metrics_port < 65536, "metrics_port must be a port number")
        listen_host, _, listen_port = self.listen_address.rpartition(":")
        require(bool(listen_host), f"listen_address {self.listen_address!r} is not HOST:PORT (like 0.0.0.0:50051)")
        require(
            listen_port.isascii() and listen_port.isdigit(),
            f"listen_address {self.listen_address!r}: port {listen_port!r} is not a number",
        )
        # gRPC would take 70000 as port 4464
        require(int(listen_port) < 65536, f"listen_address {self.listen_address!r}: port {listen_port} is above 65535")
        require(bool(self.metrics_address), "metrics_address is empty: name a host (0.0.0.0: every interface)")
        require(
            self.metrics_address.count(":") != 1,  # IPv6 addresses have two or more
            f"metrics_address {self.metrics_address!r} names a port: give the host alone, the port is metrics_port",
        )
        try:
            hparams = json.loads(self.model_hparams_json)
        except json.JSONDecodeError as error:
            raise ValueError(f"model_hparams_json is not valid JSON: {error}") from None
        require(isinstance(hparams, dict), "model_hparams_json must be a JSON object")
        require((self.tls_cert_file is None) == (self.tls_key_file is None), "tls_cert_file and tls_key_file go together")
        require(
            self.tls_client_ca_file is None or self.tls_cert_file is not None, "tls_client_ca_file (mutual TLS) needs TLS"
        )
        require(
            self.insecure or self.tls_cert_file is not None,
            "TLS is required: set tls_cert_file and tls_key_file (or insecure=true to allow plaintext explicitly)",
        )
        require(
            self.insecure or self.authenticates_vehicles,
            "vehicle authentication is required: set tokens_file and/or tls_client_ca_file "
            "(or insecure=true to admit anybody explicitly)",
        )

    @property
    def authenticates_vehicles(self) -> bool:
        return self.tokens_file is not None or self.tls_client_ca_file is not None

    @property
    def model_hparams(self) -> dict[str, object]:
        return json.loads(self.model_hparams_json)
