"""Vehicle client settings (``fedvru client --help``)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from fedvru.common.config import require, setting
from fedvru.common.retry_policy import DEFAULT_INITIAL_BACKOFF_S, DEFAULT_MAX_BACKOFF_S, DEFAULT_RPC_TIMEOUT_S
from fedvru.perception.kinds import Backend, DetectorKind, SourceKind, TrackerKind

# The token is read from a file or from this variable, never from a setting, so that it shows
# neither in ``ps`` (a flag) nor in the repr of the config.
TOKEN_ENVIRONMENT_VARIABLE = "FEDVRU_TOKEN"


@dataclass(frozen=True)
class ClientConfig:
    server_address: str = setting("127.0.0.1:50051", "host:port of the aggregation server")
    state_dir: Path = setting(Path("fedvru-client"), "folder keeping this vehicle's persistent client id (and perceived trajectories)")
    dataset: Literal["synthetic", "ethucy", "sdd", "nuscenes", "perception"] = setting(
        "synthetic",
        "training data: built-in synthetic crowds, ETH/UCY-format files, Stanford Drone annotations, "
        "nuScenes tables, or what this vehicle's camera saw",
    )
    data_path: Path | None = setting(
        None,
        "dataset=ethucy: folder or file of ETH/UCY-format trajectories; sdd: the folder holding estimated_scales.yaml; "
        "nuscenes: the tables folder <dataroot>/<version> (e.g. .../v1.0-mini)",
    )
    with_cyclists: bool = setting(
        False, "dataset=sdd or nuscenes: cyclists too (SDD Biker, nuScenes ridden bicycles); otherwise pedestrians only"
    )
    shard_index: int = setting(0, "which shard of the data this vehicle holds")
    num_shards: int = setting(1, "how many shards the data is split into")
    data_seed: int = setting(0, "seed of the synthetic crowds")
    perceive_shard: bool = setting(
        False,
        "a simulated vehicle: train on its shard (synthetic, ethucy, sdd or nuscenes) as seen through a virtual top-down camera, "
        "emulated detections → tracker → trajectories, instead of on the annotations themselves",
    )
    perceive_shard_metres_per_pixel: float = setting(
        0.025, "scale of perceive_shard's virtual top-down camera (0.025: a 1.75 m person is 70 px tall)"
    )
    perception_source_kind: SourceKind = setting(
        "video",
        "what perception_source is: video, camera index, images folder, det.txt, "
        "or emulated (ETH/UCY-format world rows seen by a virtual camera)",
    )
    perception_source: str | None = setting(None, "the recording or camera the vehicle perceives (dataset=perception)")
    perception_fps: float | None = setting(
        None, "frames per second of the source; needed for images and det, overrides a video's own; emulated: 25 if None"
    )
    perception_max_frames: int | None = setting(
        None, "stop perceiving after this many frames; None: until the source ends or the client stops"
    )
    perception_detector: DetectorKind | None = setting(None, "detector kind; None: from perception_model's suffix (.onnx, .cfg)")
    perception_model: Path | None = setting(None, "YOLO11 .onnx export, or Darknet .cfg (with perception_weights)")
    perception_weights: Path | None = setting(None, "Darknet .weights beside perception_model's .cfg")
    perception_input_size_px: int | None = setting(None, "detector input side in pixels; None: the model's own")
    perception_backend: Backend = setting(
        "opencv", "runtime of an ONNX or Darknet model: opencv, or onnxruntime (the onnxruntime extra; each detector "
        "worker's session gets perception_opencv_threads threads)"
    )
    perception_tracker: TrackerKind | None = setting(
        None, "tracker kind (ocbyte, sort), as fedvru perceive --tracker takes it; None: the chain's default"
    )
    perception_opencv_threads: int | None = setting(
        None, "OpenCV's thread pool for the detector (the chain's stages have threads of their own); None: the chain's default"
    )
    perception_detector_workers: int | None = setting(
        None, "detectors, each with its own network, on successive frames side by side; None: the chain's default"
    )
    perception_store_max_age_s: float = setting(
        604800.0, "dataset=perception: perceived trajectories older than this are deleted from state_dir/perception-store"
    )
    perception_store_max_bytes: int = setting(
        64 << 20, "dataset=perception: the oldest perceived trajectories are deleted beyond this size of state_dir/perception-store"
    )
    perception_homography: Path | None = setting(None, "image→world homography (ETH/UCY H.txt layout): trajectories in metres")
    perception_metres_per_pixel: float | None = setting(None, "scale of a top-down camera, instead of perception_homography")
    perception_keep_files: bool = setting(
        False, "perceive_shard: also write each run's tracks and trajectories to state_dir/perception (never sent anywhere)"
    )
    train_seed: int = setting(0, "seed of local batch order")
    long_poll_s: float = setting(20.0, "longest wait of one task pull")
    time_budget_fraction: float = setting(0.8, "share of a round's remaining time spent training; the rest is for the upload")
    slowdown: float = setting(1.0, "simulate slower hardware: training takes this many times longer")
    dropout_probability: float = setting(0.0, "probability of silently dropping a fit task (a vehicle leaving coverage)")
    initial_backoff_s: float = setting(DEFAULT_INITIAL_BACKOFF_S, "first retry delay after a network failure")
    max_backoff_s: float = setting(DEFAULT_MAX_BACKOFF_S, "longest retry delay (exponential backoff with full jitter)")
    rpc_timeout_s: float = setting(DEFAULT_RPC_TIMEOUT_S, "deadline of one unary call or stream")
    chunk_bytes: int = setting(1 << 20, "bytes per upload chunk")
    tls_ca_file: Path | None = setting(None, "CA certificate (PEM) the server's certificate must chain to; turns on TLS")
    tls_server_name: str | None = setting(None, "name the server's certificate must carry, if not the host in server_address")
    tls_cert_file: Path | None = setting(None, "this vehicle's certificate (PEM) for a server with mutual TLS")
    tls_key_file: Path | None = setting(None, "private key (PEM) of tls_cert_file")
    token_file: Path | None = setting(
        None, f"file holding this vehicle's bearer token ({TOKEN_ENVIRONMENT_VARIABLE} works too; never pass the token itself)"
    )
    insecure: bool = setting(False, "explicitly allow plaintext gRPC when tls_ca_file is not set (loopback tests only)")

    def __post_init__(self) -> None:
        require(self.num_shards >= 1 and 0 <= self.shard_index < self.num_shards, "need 0 <= shard_index < num_shards")
        require(self.dataset not in ("ethucy", "sdd", "nuscenes") or self.data_path is not None,
                f"dataset={self.dataset} needs data_path")
        require(self.dataset != "perception" or self.perception_source is not None, "dataset=perception needs perception_source")
        require(
            self.dataset != "perception" or (self.perception_homography is None) != (self.perception_metres_per_pixel is None),
            "dataset=perception needs perception_homography or perception_metres_per_pixel (one of them): "
            "a model trained in metres must not learn from pixels",
        )
        require(
            self.perception_max_frames is None or self.perception_max_frames > 0, "perception_max_frames must be > 0"
        )
        require(
            self.perception_opencv_threads is None or self.perception_opencv_threads >= 1,
            "perception_opencv_threads must be >= 1",
        )
        require(
            self.perception_detector_workers is None or self.perception_detector_workers >= 1,
            "perception_detector_workers must be >= 1",
        )
        require(
            math.isfinite(self.perception_store_max_age_s) and self.perception_store_max_age_s > 0,
            "perception_store_max_age_s must be positive and finite",
        )
        require(self.perception_store_max_bytes > 0, "perception_store_max_bytes must be > 0")
        require(
            not self.perceive_shard or self.dataset != "perception",
            "perceive_shard perceives a simulated vehicle's shard (dataset=synthetic or ethucy); "
            "dataset=perception already trains on what the camera saw",
        )
        require(
            math.isfinite(self.perceive_shard_metres_per_pixel) and self.perceive_shard_metres_per_pixel > 0,
            "perceive_shard_metres_per_pixel must be positive and finite",
        )
        require(self.long_poll_s > 0, "long_poll_s must be > 0")
        require(0.0 < self.time_budget_fraction <= 1.0, "time_budget_fraction must be in (0, 1]")
        require(self.slowdown >= 1.0, "slowdown must be >= 1")
        require(0.0 <= self.dropout_probability <= 1.0, "dropout_probability must be in [0, 1]")
        require(0 < self.initial_backoff_s <= self.max_backoff_s, "need 0 < initial_backoff_s <= max_backoff_s")
        require(self.rpc_timeout_s > 0 and self.chunk_bytes > 0, "rpc_timeout_s and chunk_bytes must be > 0")
        require((self.tls_cert_file is None) == (self.tls_key_file is None), "tls_cert_file and tls_key_file go together")
        require(
            self.tls_ca_file is not None or (self.insecure and self.tls_cert_file is None and self.token_file is None),
            "TLS is required: set tls_ca_file (or insecure=true, without a token or certificate, to allow plaintext)",
        )
