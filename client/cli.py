"""Run a vehicle client that trains on its own data and sends only model updates."""

from __future__ import annotations

import argparse
import logging
import random
import threading
from contextlib import AbstractContextManager, nullcontext
from dataclasses import replace

import torch

from fedvru.client.agent import VehicleAgent
from fedvru.client.config import ClientConfig
from fedvru.client.connection import Backoff, FederationConnection, ServerRefused
from fedvru.client.security import channel_security
from fedvru.common.cli import add_config_file_argument
from fedvru.common.config import add_config_arguments, config_from_args
from fedvru.common.data.datasets import AnnotationShard, DatasetProvider, files_shard, synthetic_shard
from fedvru.common.data.nuscenes import nuscenes_shard, vru_categories
from fedvru.common.data.sdd import sdd_shard, vru_classes
from fedvru.perception.calibration import load_calibration
from fedvru.perception.chain import PerceptionConfig
from fedvru.perception.detection import DetectorSpec
from fedvru.perception.inputs import detector_spec, open_source
from fedvru.perception.providers import ContinuousPerceptionProvider, PerceivedShardProvider
from fedvru.perception.store import StoreLimits, TrajectoryStore

CONFIG_SECTION = "client"
PERCEPTION_STORE_DIR = "perception-store"

log = logging.getLogger(__name__)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_config_file_argument(parser)
    parser.add_argument("--torch-threads", type=int, default=1, help="CPU threads for local training (default: 1)")
    add_config_arguments(parser, ClientConfig)


def perception_config(config: ClientConfig) -> PerceptionConfig:
    """The chain the perception settings name; a setting left None takes the chain's default."""
    defaults = PerceptionConfig()
    kind = defaults.tracker.kind if config.perception_tracker is None else config.perception_tracker
    return PerceptionConfig(
        tracker=replace(defaults.tracker, kind=kind),
        max_frames=config.perception_max_frames,
        opencv_threads=config.perception_opencv_threads or defaults.opencv_threads,
        detector_workers=config.perception_detector_workers or defaults.detector_workers,
    )


def perception_detector(config: ClientConfig, chain: PerceptionConfig) -> DetectorSpec | None:
    """The detector the perception settings name, sized for ``chain``: None for a det.txt replay."""
    return detector_spec(
        config.perception_model, config.perception_weights, config.perception_detector, config.perception_input_size_px,
        backend=config.perception_backend, score_floor=chain.tracker.detection_score_floor, threads=chain.opencv_threads,
    )


def perception_provider(config: ClientConfig) -> ContinuousPerceptionProvider:
    """The vehicle's camera (or recording) perceived for the life of the client into its on-disk store."""
    assert config.perception_source is not None
    chain = perception_config(config)
    detector = perception_detector(config, chain)
    perceived = open_source(
        config.perception_source_kind,
        config.perception_source,
        detector,
        load_calibration(config.perception_homography, config.perception_metres_per_pixel),
        config.perception_fps,
    )
    limits = StoreLimits(config.perception_store_max_age_s, config.perception_store_max_bytes)
    return ContinuousPerceptionProvider(perceived, chain, TrajectoryStore(config.state_dir / PERCEPTION_STORE_DIR, limits))


def dataset_provider(config: ClientConfig) -> DatasetProvider:
    """The vehicle's local data; a provider that is also a context manager (the camera) is entered for the client's life."""
    if config.dataset == "perception":
        return perception_provider(config)
    shard: AnnotationShard
    if config.dataset == "ethucy":
        assert config.data_path is not None
        shard = files_shard(config.data_path, config.shard_index, config.num_shards)
    elif config.dataset == "sdd":
        assert config.data_path is not None
        shard = sdd_shard(config.data_path, config.shard_index, config.num_shards, vru_classes(config.with_cyclists))
    elif config.dataset == "nuscenes":
        assert config.data_path is not None
        shard = nuscenes_shard(config.data_path, config.shard_index, config.num_shards, vru_categories(config.with_cyclists))
    else:
        shard = synthetic_shard(config.shard_index, config.num_shards, config.data_seed)
    if not config.perceive_shard:
        return shard
    top_down = load_calibration(None, config.perceive_shard_metres_per_pixel)
    keep_dir = config.state_dir / "perception" if config.perception_keep_files else None
    return PerceivedShardProvider(shard, top_down.world_from_image, keep_dir=keep_dir)


def run(args: argparse.Namespace) -> int:
    config = config_from_args(ClientConfig, args, CONFIG_SECTION)
    security = channel_security(config)
    torch.set_num_threads(max(1, args.torch_threads))
    # The first optimiser built in a process pays a one-off ~1 s import inside torch; pay it
    # now rather than inside the first round's time budget.
    torch.optim.Adam([torch.nn.Parameter(torch.zeros(1))])
    provider = dataset_provider(config)
    stop = threading.Event()
    rng = random.Random()
    connection = FederationConnection(
        config.server_address,
        rpc_timeout_s=config.rpc_timeout_s,
        backoff=Backoff(config.initial_backoff_s, config.max_backoff_s, rng),
        stop=stop,
        chunk_bytes=config.chunk_bytes,
        security=security,
    )
    looking = provider if isinstance(provider, AbstractContextManager) else nullcontext()
    try:
        with looking:
            VehicleAgent(config, provider, connection, stop, rng).run()
    except ServerRefused as refusal:
        # a revoked vehicle, a wrong token, a registration the server will never take: retrying would not help
        log.error("the server at %s refused this vehicle: %s", config.server_address, refusal)
        return 2
    finally:
        # run() has joined its heartbeat thread, so no call is in flight when the channel closes,
        # and the channel closes before the interpreter finalises.
        stop.set()
        connection.close()
    return 0
