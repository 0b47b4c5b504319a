"""Vehicle client settings (``fedvru client --help``)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from fedvru.common.config import require, setting


@dataclass(frozen=True)
class ClientConfig:
    server_address: str = setting("127.0.0.1:50051", "host:port of the aggregation server")
    state_dir: Path = setting(Path("fedvru-client"), "folder keeping this vehicle's persistent client id")
    dataset: Literal["synthetic", "ethucy"] = setting("synthetic", "training data: built-in synthetic crowds or ETH/UCY-format files")
    data_path: Path | None = setting(None, "folder or file of ETH/UCY-format trajectories (dataset=ethucy)")
    shard_index: int = setting(0, "which shard of the data this vehicle holds")
    num_shards: int = setting(1, "how many shards the data is split into")
    data_seed: int = setting(0, "seed of the synthetic crowds")
    train_seed: int = setting(0, "seed of local batch order")
    long_poll_s: float = setting(20.0, "longest wait of one task pull")
    time_budget_fraction: float = setting(0.8, "share of a round's remaining time spent training; the rest is for the upload")
    slowdown: float = setting(1.0, "simulate slower hardware: training takes this many times longer")
    dropout_probability: float = setting(0.0, "probability of silently dropping a fit task (a vehicle leaving coverage)")
    initial_backoff_s: float = setting(0.5, "first retry delay after a network failure")
    max_backoff_s: float = setting(20.0, "longest retry delay (exponential backoff with full jitter)")
    rpc_timeout_s: float = setting(30.0, "deadline of one unary call or stream")
    chunk_bytes: int = setting(1 << 20, "bytes per upload chunk")

    def __post_init__(self) -> None:
        require(self.num_shards >= 1 and 0 <= self.shard_index < self.num_shards, "need 0 <= shard_index < num_shards")
        require(self.dataset != "ethucy" or self.data_path is not None, "dataset=ethucy needs data_path")
        require(self.long_poll_s > 0, "long_poll_s must be > 0")
        require(0.0 < self.time_budget_fraction <= 1.0, "time_budget_fraction must be in (0, 1]")
        require(self.slowdown >= 1.0, "slowdown must be >= 1")
        require(0.0 <= self.dropout_probability <= 1.0, "dropout_probability must be in [0, 1]")
        require(0 < self.initial_backoff_s <= self.max_backoff_s, "need 0 < initial_backoff_s <= max_backoff_s")
        require(self.rpc_timeout_s > 0 and self.chunk_bytes > 0, "rpc_timeout_s and chunk_bytes must be > 0")
