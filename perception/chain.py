"""The on-vehicle perception chain: frames → detections → tracks → labelled trajectories.

One chain serves every source (``fedvru.perception.sources``), so what a simulated vehicle trains
on is produced the same way as what a real camera sees. Its stages run in threads
(``fedvru.perception.staging``) and overlap:

- ``read``: the source yields the next frame (decoding a video, reading an image);
- ``detect``: the detector finds people and bicycles in the picture; frames that bring their
  detections (a det.txt, an emulator) skip it, and the stage is absent when the chain has no
  detector. The other stages are Python that holds the GIL, so a chain without a detector runs
  them one after another in the caller's thread, where threads would only hand frames over
  (emulated zara01, 9,011 frames: 7.05 s against 9.18 s threaded, 3 alternating runs each);
- ``track``: cyclist flags are taken on all boxes, then only person boxes are tracked (a bicycle
  tracked on its own would duplicate its rider's trajectory) and each reported track votes on
  its flag (``TrackLabelVoter``);
- ``trajectories``: each track's boxes wait until the track has ended, that is gone unreported
  for ``PerceptionConfig.track_end_frames``; then, if its voted label is wanted, they become 2.5 Hz
  trajectories in the ETH/UCY layout (``fedvru.perception.trajectories``). Tracks still open
  when the source ends, or is stopped, are built then. A track is never cut while it is being
  seen: a window needs its whole 8 s, and a track cut in two would lose the windows across the cut;
- ``output`` (only with ``on_frame``): the caller's use of each tracked frame (preview, tracks file).

Waiting for a track to end costs memory only for the tracks in view, so a camera can run for the
life of a vehicle. Nothing here sends anything off the vehicle.

SORT runs with ``max_age = 30`` rather than the paper's 1: with real detectors tracks otherwise
fragment into many short ids, and trajectory building wants long tracks (on PETS09 max_age ≈ 30
raised IDF1 from 0.40 to 0.52 at equal MOTA); min_hits and the IoU threshold keep the paper's
values.

The detector is the chain's cost, so the detect stage runs as ``PerceptionConfig.detector_workers``
workers side by side on successive frames, each with a network of its own (``Detector.replica``);
the staging hands their results on in frame order, so the tracker, and every output, is the same
as with one detector. OpenCV's own thread pool, which parallelises one forward pass, is sized
here, in one place for the process, once per run (``PerceptionConfig.opencv_threads``); the
workers share it. Two workers at one thread each are the defaults because they measured best on
this shared 2-core machine (PETS09 480×360, 200 frames, ``benchmarks/perception_speed.py``, chain
frames/s for W workers × threads, mean ± std): YOLO-Fastest-1.1 XL @608, 5 runs at load 1.7–3.2
(about 2 of it the runs' own), 8.64 ± 0.46 at 1 × 1, 13.62 ± 2.62 at 1 × 2, 16.49 ± 0.94 at 2 × 1;
every configuration, 3 runs at load 1.4–8.9: XL @320 25.9, 34.1, 42.1; body @416 39.9, 49.3,
61.0; only HOG is even (6.0, 10.0, 9.2). Two passes at one thread each run at nearly the speed of
one alone (XL @608 120 ± 6 ms against 116 ± 6 ms a frame), while one pass split over two threads
joins its threads at every layer. The other stages cost little: reading ~1-2 ms a frame,
tracking ~2-3 ms, trajectories < 0.3 ms.
"""

from __future__ import annotations

import os
import sys
import threading
import time
from collections.abc import Callable, Generator
from dataclasses import dataclass, replace
from itertools import islice
from typing import NamedTuple

import cv2
import numpy as np
from tqdm import tqdm

from fedvru.common.data.ethucy import windows_from_rows
from fedvru.common.data.sdd import label_windows
from fedvru.common.data.windows import SceneWindow
from fedvru.perception.calibration import Calibration, Units
from fedvru.perception.detection import COCO_PERSON, CYCLIST, PEDESTRIAN, Detector, TrackLabelVoter, cyclist_flags
from fedvru.perception.mot import TrackRow
from fedvru.perception.sort import SortConfig, SortFrame
from fedvru.perception.sources import FrameSource, SourceFrame, source_fps
from fedvru.perception.staging import Stage, StagedRun
from fedvru.perception.tracking import TrackerConfig, make_tracker
from fedvru.perception.trajectories import SEGMENT_ID_STRIDE, TrajectoryConfig, build_trajectory_rows

PERCEPTION_SORT_CONFIG = SortConfig(max_age=30, min_hits=3, iou_threshold=0.3)
VRU_LABELS: tuple[str, ...] = (PEDESTRIAN, CYCLIST)
DEFAULT_OPENCV_THREADS = 1  # measured best on 2 shared cores; see the module docstring
# Two networks at one OpenCV thread each measured best on 2 cores (see the module docstring); never
# more workers than cores, where they would only contend. More cores: unmeasured, give the workers.
DEFAULT_DETECTOR_WORKERS = min(2, os.cpu_count() or 1)
# A track unreported this long is taken as ended: longer than either tracker coasts (max_age 30)
# and then needs to confirm a track again (min_hits 3). One reported again later anyway gets a new trajectory.
TRACK_END_FRAMES = 40
STAGE_QUEUE_FRAMES = 4  # frames waiting between two stages: enough to absorb jitter; 5 MB of 768×576 pictures a queue


@dataclass(frozen=True)
class PerceptionConfig:
    """What the chain keeps between the detector and the trajectories, and how it runs."""

    tracker: TrackerConfig = TrackerConfig(sort=PERCEPTION_SORT_CONFIG)
    classes: tuple[str, ...] = VRU_LABELS  # track labels kept, by majority vote per track
    max_frames: int | None = None  # stop after this many frames (None: the whole source)
    opencv_threads: int = DEFAULT_OPENCV_THREADS  # OpenCV's pool (DNN, resizing), for the whole process
    detector_workers: int = DEFAULT_DETECTOR_WORKERS  # detectors working on successive frames side by side
    track_end_frames: int = TRACK_END_FRAMES  # frames unreported before a track's trajectories are built

    def __post_init__(self) -> None:
        unknown = sorted(set(self.classes) - set(VRU_LABELS))
        if unknown or not self.classes:
            raise ValueError(f"classes must be a non-empty subset of {VRU_LABELS}, got {self.classes}")
        if self.max_frames is not None and self.max_frames <= 0:
            raise ValueError(f"max_frames must be positive, got {self.max_frames}")
        if self.opencv_threads < 1:
            raise ValueError(f"opencv_threads must be >= 1, got {self.opencv_threads}")
        if self.detector_workers < 1:
            raise ValueError(f"detector_workers must be >= 1, got {self.detector_workers}")
        if self.track_end_frames < 1:
            raise ValueError(f"track_end_frames must be >= 1, got {self.track_end_frames}")


class TrackedBox(NamedTuple):
    """One reported box of a track: the tracker's box and the score of the detection it took."""

    frame: int
    track_id: int
    x1: float
    y1: float
    x2: float
    y2: float
    score: float


@dataclass(frozen=True)
class TrackedFrame:
    """A frame after tracking: what the tracker reported, and each reported track's label so far."""

    source: SourceFrame
    reported: SortFrame
    boxes: tuple[TrackedBox, ...]
    labels: dict[int, str]  # reported track id → its voted label, this frame's vote included


@dataclass(frozen=True)
class TrajectoryBatch:
    """The trajectories of tracks that ended: ETH/UCY rows and each trajectory's label."""

    rows: np.ndarray  # (N, 4) frame trajectory_id x y
    labels: dict[int, str]  # trajectory id → label


class StageTiming(NamedTuple):
    """Time a stage spent working, summed over its workers, in total and per frame through the chain:
    the time a frame spends in the stage; with W workers the stage passes one frame per ms_per_frame / W."""

    busy_s: float
    ms_per_frame: float
    workers: int


@dataclass(frozen=True)
class ChainRun:
    """How one run of the chain went: frames, wall time, per-stage work, and whether it was interrupted."""

    scene: str
    camera_fps: float
    num_frames: int
    elapsed_s: float
    stage_busy_s: dict[str, float]  # summed over each stage's workers
    stage_workers: dict[str, int]
    interrupted: bool

    @property
    def frames_per_s(self) -> float:
        """Frames through the whole chain per second of wall time (the stages overlap)."""
        return self.num_frames / self.elapsed_s if self.elapsed_s > 0 else float("nan")

    @property
    def stages(self) -> dict[str, StageTiming]:
        per_frame = 1000.0 / self.num_frames if self.num_frames else float("nan")
        return {
            name: StageTiming(busy_s, busy_s * per_frame, self.stage_workers[name])
            for name, busy_s in self.stage_busy_s.items()
        }

    def describe_stages(self) -> str:
        """``read 3.1, detect 250.4 (2 workers), ...``: each stage's busy ms per frame, summed over its
        workers (the stages overlap, so they do not add up)."""
        return ", ".join(
            f"{name} {timing.ms_per_frame:.1f}" + (f" ({timing.workers} workers)" if timing.workers > 1 else "")
            for name, timing in self.stages.items()
        )

    def timing_summary(self) -> dict[str, object]:
        """``chain_fps`` and ``stages``: {name: {busy_s, ms_per_frame, workers}}, as summary.json has them."""
        return {
            "chain_fps": round(self.frames_per_s, 2),
            "stages": {
                name: {
                    "busy_s": round(timing.busy_s, 3),
                    "ms_per_frame": round(timing.ms_per_frame, 2),
                    "workers": timing.workers,
                }
                for name, timing in self.stages.items()
            },
        }


FrameCallback = Callable[[TrackedFrame], None]
BatchCallback = Callable[[TrajectoryBatch], None]


def _detect_stage(detector: Detector) -> Callable[[SourceFrame], SourceFrame]:
    def detect(item: SourceFrame) -> SourceFrame:
        if item.detections is not None or item.image_bgr is None:
            return item
        return replace(item, detections=detector.detect(item.image_bgr))

    return detect


class _TrackStage:
    """Person boxes through the tracker; every reported track votes on whether it rides a bicycle."""

    def __init__(self, config: TrackerConfig) -> None:
        self._tracker = make_tracker(config)
        self._voter = TrackLabelVoter()

    def __call__(self, item: SourceFrame) -> TrackedFrame:
        detections = item.detections
        if detections is None:
            raise ValueError(f"frame {item.frame} has a picture but the chain has no detector")
        persons = np.flatnonzero(detections.class_ids == COCO_PERSON)
        flags = cyclist_flags(detections)[persons]
        people = detections.select(persons)
        reported = self._tracker.step(people.sort_input())
        self._voter.add(reported.track_ids, flags[reported.detection_indices])
        scores = people.scores[reported.detection_indices]
        boxes = tuple(
            TrackedBox(item.frame, int(track_id), *(float(v) for v in box), float(score))
            for box, track_id, score in zip(reported.boxes, reported.track_ids, scores)
        )
        labels = {box.track_id: self._voter.label(box.track_id) for box in boxes}
        return TrackedFrame(item, reported, boxes, labels)


class _TrajectoryStage:
    """Each track's boxes until it ends, then its trajectories, handed to ``on_batch``.

    A tracker that reports a track again after it was taken as ended gets a new trajectory: its
    segment indices continue after the ones already built, so no id is used twice.
    """

    def __init__(
        self, calibration: Calibration, camera_fps: float, config: PerceptionConfig, on_batch: BatchCallback
    ) -> None:
        self._world_from_image = calibration.world_from_image
        self._trajectory_config = TrajectoryConfig(camera_fps=camera_fps)
        self._classes = config.classes
        self._end_frames = config.track_end_frames
        self._on_batch = on_batch
        self._rows: dict[int, list[TrackRow]] = {}
        self._labels: dict[int, str] = {}
        self._last_frame: dict[int, int] = {}
        self._next_segment: dict[int, int] = {}

    def __call__(self, tracked: TrackedFrame) -> TrackedFrame:
        for box in tracked.boxes:
            row = TrackRow(box.frame, box.track_id, box.x1, box.y1, box.x2 - box.x1, box.y2 - box.y1)
            self._rows.setdefault(box.track_id, []).append(row)
            self._last_frame[box.track_id] = box.frame
        self._labels.update(tracked.labels)
        now = tracked.source.frame
        ended = [track_id for track_id, last in self._last_frame.items() if now - last > self._end_frames]
        if ended:
            self._close(ended)
        return tracked

    def finish(self) -> None:
        """The source ended: every open track is built now."""
        self._close(list(self._last_frame))

    def _close(self, track_ids: list[int]) -> None:
        kept = [track_id for track_id in track_ids if self._labels[track_id] in self._classes]
        rows = build_trajectory_rows(
            [row for track_id in kept for row in self._rows[track_id]], self._world_from_image, self._trajectory_config
        )
        for track_id in track_ids:
            del self._rows[track_id], self._last_frame[track_id]
        if len(rows):
            tracks, segments = np.divmod(rows[:, 1].astype(np.int64), SEGMENT_ID_STRIDE)
            segments += np.array([self._next_segment.get(int(track_id), 0) for track_id in tracks], dtype=np.int64)
            if (segments >= SEGMENT_ID_STRIDE).any():
                raise ValueError(f"a track breaks into more than {SEGMENT_ID_STRIDE} trajectories")
            rows[:, 1] = tracks * SEGMENT_ID_STRIDE + segments
            for track_id, segment in zip(tracks.tolist(), segments.tolist()):
                self._next_segment[track_id] = max(self._next_segment.get(track_id, 0), segment + 1)
            labels = {int(tid): self._labels[int(tid) // SEGMENT_ID_STRIDE] for tid in np.unique(rows[:, 1])}
            self._on_batch(TrajectoryBatch(rows, labels))
        for track_id in track_ids:
            del self._labels[track_id]


def _frames(source: FrameSource, max_frames: int | None) -> Generator[SourceFrame, None, None]:
    """The source's frames, the first ``max_frames`` of them if given; closing this closes the source."""
    frames = source.frames()
    try:
        yield from frames if max_frames is None else islice(frames, max_frames)
    finally:
        if isinstance(frames, Generator):
            frames.close()


def run_chain(
    source: FrameSource,
    calibration: Calibration,
    on_trajectories: BatchCallback,
    config: PerceptionConfig = PerceptionConfig(),
    detector: Detector | None = None,
    on_frame: FrameCallback | None = None,
    until: threading.Event | None = None,
    progress: bool = False,
) -> ChainRun:
    """Every frame of a source through the stages; trajectories go to ``on_trajectories`` as tracks end.

    ``on_frame`` sees each tracked frame (the preview draws from it); ``until``, once set, ends the
    run as if the source had ended; ``progress`` shows a tqdm bar with the frame rate on stderr.
    A live source (a camera) interrupted by Ctrl-C ends the run too, keeping what it saw.
    """
    camera_fps = source_fps(source)
    cv2.setNumThreads(config.opencv_threads)
    trajectories = _TrajectoryStage(calibration, camera_fps, config, on_trajectories)
    stages: list[Stage] = []
    if detector is not None:
        replicas = tuple(_detect_stage(detector.replica()) for _ in range(config.detector_workers - 1))
        stages.append(Stage("detect", _detect_stage(detector), replicas))
    stages += [Stage("track", _TrackStage(config.tracker)), Stage("trajectories", trajectories)]
    if on_frame is not None:
        stages.append(Stage("output", on_frame))
    totals = [count for count in (source.frame_count, config.max_frames) if count is not None]
    bar = tqdm(total=min(totals, default=None), unit="frame", desc=source.name, disable=not progress, file=sys.stderr)
    staged = StagedRun("read", stages, STAGE_QUEUE_FRAMES, threaded=detector is not None)
    interrupted = False
    start_s = time.perf_counter()
    try:
        staged.run(_frames(source, config.max_frames), until, on_done=bar.update)
    except KeyboardInterrupt:
        if not source.live:
            raise
        interrupted = True  # a camera ends when its user says so; what it saw is kept
    finally:
        bar.close()
    elapsed_s = time.perf_counter() - start_s
    trajectories.finish()
    return ChainRun(source.name, camera_fps, staged.items_done, elapsed_s, staged.busy_s, staged.workers, interrupted)


@dataclass(frozen=True)
class PerceptionResult:
    """What one run saw: kept tracks, their labels, their trajectories, and how fast it ran."""

    run: ChainRun
    boxes: list[TrackedBox]
    labels_by_track: dict[int, str]
    trajectory_rows: np.ndarray  # (N, 4) ETH/UCY frame trajectory_id x y, sorted by frame then id
    trajectory_labels: dict[int, str]
    units: Units

    @property
    def scene(self) -> str:
        return self.run.scene

    @property
    def num_frames(self) -> int:
        return self.run.num_frames

    @property
    def frames_per_s(self) -> float:
        return self.run.frames_per_s

    @property
    def stages(self) -> dict[str, StageTiming]:
        return self.run.stages

    def windows(self) -> list[SceneWindow]:
        """The 8 + 12 step windows of every fully present trajectory, labelled per agent."""
        return label_windows(windows_from_rows(self.trajectory_rows, self.scene), self.trajectory_labels)

    def summary(self) -> dict[str, object]:
        return {
            "scene": self.scene,
            "frames": self.num_frames,
            "camera_fps": self.run.camera_fps,
            "elapsed_s": round(self.run.elapsed_s, 3),
            **self.run.timing_summary(),
            "tracks": len(self.labels_by_track),
            "cyclist_tracks": sum(label == CYCLIST for label in self.labels_by_track.values()),
            "trajectories": len(self.trajectory_labels),
            "windows": len(self.windows()),
            "units": {"m": "metres", "px": "pixels"}[self.units],
            "interrupted": self.run.interrupted,
        }


def run_perception(
    source: FrameSource,
    calibration: Calibration,
    config: PerceptionConfig = PerceptionConfig(),
    detector: Detector | None = None,
    on_frame: FrameCallback | None = None,
    progress: bool = True,
) -> PerceptionResult:
    """One whole run kept in memory: every kept track's boxes and all trajectories (see ``run_chain``)."""
    boxes: list[TrackedBox] = []
    labels: dict[int, str] = {}
    batches: list[TrajectoryBatch] = []

    def keep(tracked: TrackedFrame) -> None:
        boxes.extend(tracked.boxes)
        labels.update(tracked.labels)
        if on_frame is not None:
            on_frame(tracked)

    run = run_chain(source, calibration, batches.append, config, detector, keep, progress=progress)
    kept_labels = {track_id: label for track_id, label in labels.items() if label in config.classes}
    rows = np.concatenate([batch.rows for batch in batches]) if batches else np.zeros((0, 4))
    rows = rows[np.lexsort((rows[:, 1], rows[:, 0]))]
    trajectory_labels = {tid: label for batch in batches for tid, label in batch.labels.items()}
    kept = [box for box in boxes if box.track_id in kept_labels]
    return PerceptionResult(run, kept, kept_labels, rows, trajectory_labels, calibration.units)
