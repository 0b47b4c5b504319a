"""A vehicle client's data from its perception chain: a real camera seen continuously, or a simulated
vehicle's shard seen through a virtual camera. Trajectories stay on the vehicle."""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from types import TracebackType

import numpy as np

from fedvru.common.data.datasets import (
    AnnotationShard,
    SceneRows,
    Split,
    SplitsOnceProvider,
    WindowSplits,
    split_by_time,
    windows_of_splits,
)
from fedvru.common.data.sdd import label_windows
from fedvru.common.data.windows import SEQ_LEN, SceneWindow
from fedvru.perception.chain import PerceptionConfig, PerceptionResult, TrajectoryBatch, run_chain, run_perception
from fedvru.perception.emulation import EmulatorConfig
from fedvru.perception.inputs import PerceptionInput
from fedvru.perception.outputs import write_perception_files
from fedvru.perception.sources import ETHUCY_VIDEO_FPS, checked_fps, emulated_world_source
from fedvru.perception.store import TrajectoryStore

log = logging.getLogger(__name__)


class ContinuousPerceptionProvider:
    """A vehicle's client data from what its camera has seen so far, while it keeps looking.

    ``start`` runs the chain in a background thread for the life of the client (``close`` ends it,
    building the tracks still open); trajectories go into ``store`` as their tracks end, and each
    call of ``train_windows`` / ``test_windows`` cuts the store as it is then, so each round
    trains on everything seen so far. A finite recording simply ends; the store keeps what it
    saw, across restarts too (each run is its own scene, ``<source>-<UTC start>``). Per scene,
    the first 80 % of its time trains and the rest tests (``split_by_time``), so a window never
    straddles the split and the test part is the latest driving, as in deployment; as a scene
    grows, what tested earlier trains later. A failure of the chain (a camera unplugged, a
    detector error) is logged and ends perception, not the vehicle: it trains on what is stored.
    """

    def __init__(self, perceived: PerceptionInput, config: PerceptionConfig, store: TrajectoryStore) -> None:
        self.perceived = perceived
        self.config = config
        self.store = store
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()
        self._cut: tuple[int, WindowSplits] | None = None  # the store generation the splits were cut at
        self.error: Exception | None = None

    @property
    def domain(self) -> str:
        return self.perceived.source.name

    def start(self) -> None:
        if self._thread is not None:
            raise RuntimeError("perception has already started")
        scene = f"{self.domain}-{datetime.now(timezone.utc):%Y%m%dT%H%M%S%f}Z"
        self._thread = threading.Thread(target=self._perceive, args=(scene,), name="fedvru-perception", daemon=True)
        self._thread.start()

    def wait(self, timeout_s: float | None = None) -> bool:
        """Wait for a finite source to end (or perception to fail); True when it has."""
        if self._thread is None:
            raise RuntimeError("perception has not started")
        self._thread.join(timeout_s)
        return not self._thread.is_alive()

    def close(self) -> None:
        """Stop looking; the tracks still open are built and stored before this returns."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join()

    def __enter__(self) -> ContinuousPerceptionProvider:
        self.start()
        return self

    def __exit__(self, kind: type[BaseException] | None, error: BaseException | None, trace: TracebackType | None) -> None:
        self.close()

    @property
    def perceiving(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def _perceive(self, scene: str) -> None:
        def keep(batch: TrajectoryBatch) -> None:
            self.store.add(scene, batch.rows, batch.labels)

        perceived = self.perceived
        try:
            run = run_chain(perceived.source, perceived.calibration, keep, self.config, perceived.detector, until=self._stop)
        except Exception as error:  # noqa: BLE001 - the vehicle goes on with what it has stored
            self.error = error
            log.error("perception of %s stopped: %s", scene, error, exc_info=True)
            return
        log.info(
            "perception of %s ended after %d frames at %.1f frames/s (busy ms per frame: %s)",
            scene, run.num_frames, run.frames_per_s, run.describe_stages(),
        )

    def _splits(self) -> WindowSplits:
        with self._lock:
            generation, recordings = self.store.recordings()
            if self._cut is None or self._cut[0] != generation:
                train: list[SceneWindow] = []
                test: list[SceneWindow] = []
                for recording in recordings:
                    labels = recording.labels_by_id or {}
                    scene_train, scene_test = split_by_time(recording.rows, recording.scene)
                    train += label_windows(scene_train, labels)
                    test += label_windows(scene_test, labels)
                self._cut = generation, (train, test)
            return self._cut[1]

    def train_windows(self) -> list[SceneWindow]:
        return self._splits()[0]

    def test_windows(self) -> list[SceneWindow]:
        return self._splits()[1]


def perceive_on_vehicle(perceived: PerceptionInput, config: PerceptionConfig, keep_dir: Path | None) -> PerceptionResult:
    """One quiet run of the chain for a client, logged, and written to ``keep_dir`` when given."""
    result = run_perception(perceived.source, perceived.calibration, config, perceived.detector, progress=False)
    log.info(
        "perceived %d frames of %s at %.1f frames/s: %d tracks, %d trajectories",
        result.num_frames,
        result.scene,
        result.frames_per_s,
        len(result.labels_by_track),
        len(result.trajectory_labels),
    )
    if keep_dir is not None:
        write_perception_files(keep_dir, result)
    return result


@dataclass(eq=False)
class PerceivedShardProvider(SplitsOnceProvider):
    """A simulated vehicle's shard as its camera would have seen it: emulated detections of the
    annotations through a virtual camera → tracker → trajectories, so it trains on the same chain's
    output as a real vehicle does; the chain runs once, on first use.

    Each scene's train rows and test rows are perceived apart (the tracker never runs across the
    split), so no test window holds anything of training time. With ``keep_dir`` each run's files
    are also written to ``keep_dir/<scene>-<split>``.
    """

    shard: AnnotationShard
    world_from_image: np.ndarray  # 3×3 image→world homography of the virtual camera, metres
    camera_fps: float = ETHUCY_VIDEO_FPS
    emulator: EmulatorConfig = EmulatorConfig()
    config: PerceptionConfig = PerceptionConfig()
    keep_dir: Path | None = None

    def __post_init__(self) -> None:
        checked_fps(self.camera_fps)  # at construction, not at first use

    @property
    def domain(self) -> str:
        return self.shard.domain

    def _perceived_windows(self, part: SceneRows, split: Split) -> list[SceneWindow]:
        if np.unique(part.rows[:, 0]).size < SEQ_LEN:
            return []  # fewer instants than one window spans: nothing to perceive
        source, calibration = emulated_world_source(
            part.rows, self.world_from_image, part.scene, self.camera_fps, self.emulator
        )
        keep_dir = None if self.keep_dir is None else self.keep_dir / f"{part.scene}-{split}"
        return perceive_on_vehicle(PerceptionInput(source, None, calibration), self.config, keep_dir).windows()

    def _compute_splits(self) -> WindowSplits:
        source = f"perception of {self.shard.description}"
        return windows_of_splits(self.shard.row_splits(), source, self._perceived_windows)
