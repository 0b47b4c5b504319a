"""Server settings: one frozen dataclass, documented field by field (``fedvru server --help``)."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from fedvru.common.config import require, setting
from fedvru.common.retry_policy import reconnect_window_s
from fedvru.common.training.local import ClientOptimizerName, OptimizerStatePolicy, ProximalMode

EncodingName = Literal["raw", "fp16", "int8", "topk"]
LrScheduleName = Literal["constant", "cosine", "step"]
DpMode = Literal["central", "distributed"]
DpAccountantName = Literal["rdp", "pld"]
MAX_TOPK_DENSE_VALUES = 2**32 - 1  # RoundConfig.topk_dense_max_values is a uint32


PRIVACY_SETTINGS = (
    "dp_noise_multiplier", "dp_clip_norm", "dp_delta", "dp_target_epsilon", "dp_mode", "dp_adaptive_clipping",
    "dp_clip_target_quantile", "dp_clip_learning_rate", "dp_accountant",
    "min_fit_results",  # distributed DP: the quorum Q each vehicle's noise share zC/sqrt(Q) is sized for
)
"""The client-level DP settings (``fedvru.server.privacy``) that ``simulate`` and the benchmarks pass through as flags."""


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
    strategy: Literal["fedavg", "fedprox", "median", "trimmed-mean", "krum", "fednova"] = setting(
        "fedprox", "aggregation strategy (fednova: per-step normalised mean of Wang et al. 2020, needs local_steps)"
    )
    proximal_mu: float = setting(0.01, "FedProx proximal coefficient mu sent to clients (fedprox only)")
    proximal_mode: ProximalMode = setting(
        "coupled",
        "fedprox: coupled adds mu (w - w_global) to the loss gradient (the paper's objective; Adam rescales the pull "
        "per coordinate, so even a small mu holds weights with small gradients); decoupled moves each weight by "
        "-learning_rate * mu * (w - w_global) at each step, outside the optimiser, what SGD does to the term (as AdamW decouples "
        "weight decay)",
    )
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
    server_optimizer: Literal["sgd", "adam", "yogi", "adagrad"] = setting(
        "sgd",
        "server step along the aggregate delta: sgd (FedAvgM with server_momentum) or FedAdam / FedYogi / FedAdagrad "
        "(Reddi et al. 2021; server_learning_rate is then about the step of each coordinate and needs tuning)",
    )
    server_beta1: float = setting(0.9, "adam, yogi, adagrad: decay of the first moment m of the aggregate delta")
    server_beta2: float = setting(0.99, "adam, yogi: decay of the second moment v of the aggregate delta")
    server_tau: float = setting(1e-3, "adam, yogi, adagrad: adaptivity tau in m / (sqrt(v) + tau); v starts at tau^2")
    local_epochs: int = setting(1, "local epochs per fit task")
    batch_size: int = setting(16, "windows per local training batch")
    learning_rate: float = setting(1e-3, "client learning rate (of round 1 under lr_schedule)")
    lr_schedule: LrScheduleName = setting(
        "constant",
        "client learning rate over rounds: constant, cosine (to learning_rate*lr_min_fraction in the last round) "
        "or step (times lr_step_gamma every lr_step_rounds rounds)",
    )
    lr_min_fraction: float = setting(0.1, "cosine: the last round's learning rate as a fraction of learning_rate")
    lr_step_rounds: int = setting(10, "step: rounds between two decays of the client learning rate")
    lr_step_gamma: float = setting(0.5, "step: factor in (0, 1] applied to the client learning rate at each decay")
    client_optimizer: ClientOptimizerName = setting("adam", "optimiser of local training: adam, sgd (plain) or rmsprop")
    client_optimizer_state: OptimizerStatePolicy = setting(
        "reset",
        "reset: a fresh client optimiser every round; keep: a vehicle keeps its optimiser's moment buffers between "
        "rounds, in its memory only (never sent, lost when it restarts)",
    )
    update_encoding: EncodingName = setting("raw", "encoding clients use for their update")
    topk_fraction: float = setting(0.01, "fraction of values a top-k sparse update keeps per tensor")
    topk_dense_max_values: int = setting(
        1024,
        "topk: floating tensors of at most this many values go whole (RAW), so an output layer or a bias is not cut "
        "to a few of its values; 0: every tensor sparse",
    )
    topk_error_feedback: bool = setting(
        True,
        "topk deltas: each vehicle adds what top-k left out of its last delta to its next one (error feedback, "
        "Stich et al. 2018); the residual stays on the vehicle",
    )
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
    chunk_bytes: int = setting(1 << 20, "bytes per model download chunk; a model no larger travels inline with its task")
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
    max_pending_calls: int = setting(
        20_000,
        "calls gRPC may hold before a handler takes them (gRPC's own default, 1,000, drops calls as CANCELLED when a "
        "round's sampled vehicles all call at once); twice this is the hard limit past which every new call is dropped",
    )
    tls_cert_file: Path | None = setting(None, "server certificate chain (PEM); with tls_key_file it turns on TLS")
    tls_key_file: Path | None = setting(None, "private key (PEM) of tls_cert_file")
    tls_client_ca_file: Path | None = setting(
        None, "CA (PEM) that vehicle certificates must chain to: mutual TLS, a certificate's common name is its vehicle id"
    )
    tokens_file: Path | None = setting(
        None, "file of 'vehicle_id sha256-hex-of-token [revoked]' lines; vehicles send 'authorization: Bearer <token>'"
    )
    insecure: bool = setting(False, "explicitly allow plaintext gRPC and unauthenticated vehicles (loopback tests only)")
    dp_noise_multiplier: float = setting(
        0.0,
        "client-level differential privacy (DP-FedAvg, McMahan et al. 2018): noise multiplier z, Gaussian noise of "
        "std z*dp_clip_norm on the sum of clipped updates; 0 turns DP off. Needs fedavg or fedprox, delta updates, "
        "over_selection 1; vehicles are then Poisson-sampled with rate fraction_fit",
    )
    dp_clip_norm: float = setting(1.0, "DP: L2 norm C every update is clipped to (on the vehicle and again on the server)")
    dp_delta: float = setting(1e-5, "DP: the delta of the reported (epsilon, delta) guarantee")
    dp_target_epsilon: float | None = setting(
        None, "DP: privacy budget; the server opens no round whose epsilon would exceed it and finishes the federation"
    )
    dp_mode: DpMode = setting(
        "central",
        "DP: central (the trusted server clips again and adds the noise) or distributed (each sampled vehicle adds "
        "noise of std z*C/sqrt(min_fit_results) to its clipped update; the server sees only noised updates)",
    )
    dp_adaptive_clipping: bool = setting(
        False, "DP, central mode: adapt C each round towards the dp_clip_target_quantile of update norms (Andrew et al. 2021)"
    )
    dp_clip_target_quantile: float = setting(0.5, "adaptive clipping: target fraction gamma of updates with norm <= C")
    dp_clip_learning_rate: float = setting(0.2, "adaptive clipping: eta_C in C <- C*exp(-eta_C*(b - gamma))")
    dp_accountant: DpAccountantName = setting(
        "rdp",
        "DP: dp-accounting's accountant composing the rounds: rdp (Renyi DP; milliseconds) or pld (privacy loss "
        "distributions: a tighter epsilon, seconds of CPU per round)",
    )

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
        require(
            self.server_optimizer == "sgd" or self.server_momentum == 0.0,
            f"server_momentum is sgd's (FedAvgM); server_optimizer {self.server_optimizer} uses server_beta1 instead",
        )
        require(0.0 <= self.server_beta1 < 1.0, "server_beta1 must be in [0, 1)")
        require(0.0 <= self.server_beta2 < 1.0, "server_beta2 must be in [0, 1)")
        require(math.isfinite(self.server_tau) and self.server_tau > 0, "server_tau must be finite and > 0")
        require(
            self.lr_schedule != "cosine" or self.num_rounds >= 1,
            "lr_schedule cosine decays over num_rounds, which must then be >= 1",
        )
        require(0.0 < self.lr_min_fraction <= 1.0, "lr_min_fraction must be in (0, 1]")
        require(self.lr_step_rounds >= 1, "lr_step_rounds must be >= 1")
        require(0.0 < self.lr_step_gamma <= 1.0, "lr_step_gamma must be in (0, 1]")
        require(self.local_epochs >= 1 and self.batch_size >= 1, "local_epochs and batch_size must be >= 1")
        require(self.learning_rate > 0, "learning_rate must be > 0")
        require(0.0 < self.topk_fraction <= 1.0, "topk_fraction must be in (0, 1]")
        require(0 <= self.topk_dense_max_values <= MAX_TOPK_DENSE_VALUES, f"topk_dense_max_values must be in [0, {MAX_TOPK_DENSE_VALUES}]")
        require(self.heartbeat_interval_s > 0 and self.offline_after_missed_heartbeats >= 1, "heartbeat settings must be positive")
        require(self.max_long_poll_s > 0 and self.no_task_retry_s >= 0, "long-poll settings must be positive")
        require(0 < self.chunk_bytes <= self.max_chunk_bytes, "chunk_bytes must be in (0, max_chunk_bytes]")
        require(self.max_update_bytes > 0, "max_update_bytes must be > 0")
        require(math.isfinite(self.max_update_l2_norm) and self.max_update_l2_norm > 0, "max_update_l2_norm must be finite and > 0")
        require(self.max_examples_per_client >= 1, "max_examples_per_client must be >= 1")
        require(
            math.isfinite(self.dp_noise_multiplier) and self.dp_noise_multiplier >= 0,
            "dp_noise_multiplier must be finite and >= 0 (0: DP off)",
        )
        require(math.isfinite(self.dp_clip_norm) and self.dp_clip_norm > 0, "dp_clip_norm must be finite and > 0")
        require(0.0 < self.dp_delta < 1.0, "dp_delta must be in (0, 1)")
        require(self.dp_target_epsilon is None or self.dp_target_epsilon > 0, "dp_target_epsilon must be > 0 (or unset)")
        require(0.0 < self.dp_clip_target_quantile < 1.0, "dp_clip_target_quantile must be in (0, 1)")
        require(self.dp_clip_learning_rate > 0, "dp_clip_learning_rate must be > 0")
        if self.dp_noise_multiplier > 0:
            require(
                self.strategy in ("fedavg", "fedprox"),
                f"DP (dp_noise_multiplier > 0) needs strategy fedavg or fedprox, the unweighted mean of clipped updates; "
                f"{self.strategy} has no bounded sensitivity to noise",
            )
            require(self.update_kind == "delta", "DP clips deltas: update_kind must be delta")
            require(
                self.update_encoding != "topk" or not self.topk_error_feedback,
                "DP with topk updates needs topk_error_feedback off: the carried residual would escape the clipping",
            )
            require(self.over_selection == 1.0, "DP samples vehicles by Poisson sampling with rate fraction_fit: over_selection must be 1")
            require(
                not self.dp_adaptive_clipping or self.dp_mode == "central",
                "dp_adaptive_clipping needs dp_mode central: the server must see whether each update was clipped",
            )
        else:
            require(
                self.dp_target_epsilon is None and not self.dp_adaptive_clipping,
                "dp_target_epsilon and dp_adaptive_clipping need DP on (dp_noise_multiplier > 0)",
            )
        require(math.isfinite(self.resume_grace_s) and self.resume_grace_s >= 0, "resume_grace_s must be finite and >= 0")
        require(self.grpc_workers >= 4, "grpc_workers must be >= 4")
        require(self.max_pending_calls >= 1, "max_pending_calls must be >= 1")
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
