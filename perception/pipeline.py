"""The on-vehicle perception chain: frames → detections → SORT tracks → labelled trajectories.

One chain serves every source, so what a simulated vehicle trains on is produced the same way
as what a real camera sees:

- pixels: a video file or a camera (``cv2.VideoCapture``), or a folder of images, each frame
  going through a detector (``fedvru.perception.detection``);
- detections without pixels: a MOTChallenge ``det.txt`` replayed, or detections emulated from
  annotations (``fedvru.perception.emulation``), ETH/UCY world rows or SDD pixel boxes. A
  simulated vehicle's shard takes this way too (``PerceivedShardProvider``).

Per frame, cyclist flags are taken on all boxes, then only person boxes are tracked (a bicycle
tracked on its own would duplicate its rider's trajectory) and each reported track votes on
its flag (``TrackLabelVoter``). After the last frame, tracks whose voted label is not wanted are
dropped and the rest become 2.5 Hz trajectories in the ETH/UCY layout
(``fedvru.perception.trajectories``). Nothing here sends anything off the vehicle.

SORT runs with ``max_age = 30`` rather than the paper's 1: with real detectors tracks otherwise
fragment into many short ids, and trajectory building wants long tracks (on PETS09 max_age ≈ 30
raised IDF1 from 0.40 to 0.52 at equal MOTA); min_hits and the IoU threshold keep the paper's
values.
"""

from __future__ import annotations

import csv
import io
import json
import logging
import sys
import time
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from functools import cached_property
from itertools import islice
from pathlib import Path
from typing import Literal, NamedTuple, Protocol

import cv2
import numpy as np
from tqdm import tqdm

from fedvru.common.datasets import AnnotationShard, SceneRows, Split, SplitsOnceProvider, WindowSplits, windows_of_splits
from fedvru.common.ethucy import (
    TrajectoryFileError,
    infer_frame_step,
    read_ethucy_file,
    windows_from_rows,
    write_ethucy_file,
)
from fedvru.common.files import atomic_write
from fedvru.common.sdd import label_windows, labelled_time_splits
from fedvru.common.windows import FRAME_RATE_HZ, SEQ_LEN, SceneWindow
from fedvru.perception.detection import (
    COCO_PERSON,
    CYCLIST,
    PEDESTRIAN,
    Detections,
    Detector,
    DetectorKind,
    DetectorSpec,
    TrackLabelVoter,
    cyclist_flags,
    load_detector,
)
from fedvru.perception.emulation import EmulatedFrame, EmulatorConfig, emulate_from_world, image_points
from fedvru.perception.kinds import SOURCE_KINDS, SourceKind
from fedvru.perception.mot import TrackRow, read_mot_detections
from fedvru.perception.sort import SortConfig, SortFrame, SortTracker
from fedvru.perception.trajectories import (
    SEGMENT_ID_STRIDE,
    TrajectoryConfig,
    build_trajectory_rows,
    read_homography,
    resample,
)

logger = logging.getLogger(__name__)

PERCEPTION_SORT_CONFIG = SortConfig(max_age=30, min_hits=3, iou_threshold=0.3)
VRU_LABELS: tuple[str, ...] = (PEDESTRIAN, CYCLIST)
IMAGE_SUFFIXES = (".bmp", ".jpeg", ".jpg", ".png", ".tif", ".tiff")
ETHUCY_VIDEO_FPS = 25.0  # ETH/UCY number their annotations by the frames of 25 frames/s videos

Units = Literal["m", "px"]
PreviewMode = Literal["video", "frames", "none"]
PREVIEW_MODES: tuple[PreviewMode, ...] = ("video", "frames", "none")

TRACKS_FILE = "tracks.csv"
TRAJECTORIES_FILE = "trajectories.txt"
SUMMARY_FILE = "summary.json"
TRACKS_CSV_HEADER = ("frame", "track_id", "x1", "y1", "x2", "y2", "score", "label")


@dataclass(frozen=True)
class SourceFrame:
    """One frame of a source: its detections and, when the source has pixels, the picture."""

    frame: int  # the source's frame number; time = frame / fps
    detections: Detections
    image_bgr: np.ndarray | None = None


class FrameSource(Protocol):
    """Where a run's detections come from. Building one checks its files; iterating reads them."""

    @property
    def name(self) -> str:
        """The scene name the windows carry."""
        ...

    @property
    def fps(self) -> float | None:
        """Frames per second, None when the source cannot know (then the caller must say)."""
        ...

    @property
    def frame_count(self) -> int | None:
        """Frames the source holds, None for a camera (for the progress bar only)."""
        ...

    @property
    def live(self) -> bool:
        """A camera: it never ends, so an interrupt ends the run and keeps what was seen."""
        ...

    def frames(self) -> Iterator[SourceFrame]:
        """Every frame in order, empty ones included: SORT must be stepped on each."""
        ...


def _checked_fps(fps: float | None) -> float | None:
    if fps is not None and not (np.isfinite(fps) and fps > 0):
        raise ValueError(f"fps must be positive and finite, got {fps}")
    return fps


class CaptureSource:
    """A video file or a camera, read through ``cv2.VideoCapture`` and run through a detector."""

    def __init__(self, target: Path | int, detector: Detector, fps: float | None = None) -> None:
        if isinstance(target, Path) and not target.is_file():
            raise FileNotFoundError(f"video file not found: {target}")
        self._target = target
        self._detector = detector
        capture = self._open()
        try:
            own_fps = capture.get(cv2.CAP_PROP_FPS)
            own_count = int(capture.get(cv2.CAP_PROP_FRAME_COUNT))
        finally:
            capture.release()
        # containers and cameras report 0 when they do not know
        self._fps = _checked_fps(fps) or (own_fps if own_fps > 0 else None)
        self._frame_count = own_count if own_count > 0 and not self.live else None

    def _open(self) -> cv2.VideoCapture:
        capture = cv2.VideoCapture(self._target if self.live else str(self._target))
        if not capture.isOpened():
            what = f"camera {self._target}" if self.live else f"video {self._target}"
            raise ValueError(f"cannot open {what} with OpenCV (unsupported codec or no such device)")
        return capture

    @property
    def name(self) -> str:
        return f"camera{self._target}" if self.live else Path(self._target).stem

    @property
    def fps(self) -> float | None:
        return self._fps

    @property
    def frame_count(self) -> int | None:
        return self._frame_count

    @property
    def live(self) -> bool:
        return isinstance(self._target, int)

    def frames(self) -> Iterator[SourceFrame]:
        capture = self._open()
        try:
            frame = 0
            while True:
                ok, image = capture.read()
                if not ok:
                    return
                frame += 1
                yield SourceFrame(frame, self._detector.detect(image), image)
        finally:
            capture.release()


class ImageFolderSource:
    """The images of a folder in file-name order (zero-pad the numbers), run through a detector."""

    def __init__(self, folder: Path, detector: Detector, fps: float | None = None) -> None:
        if not folder.is_dir():
            raise FileNotFoundError(f"image folder not found: {folder}")
        self._paths = sorted(path for path in folder.iterdir() if path.suffix.lower() in IMAGE_SUFFIXES)
        if not self._paths:
            raise FileNotFoundError(f"no images ({', '.join(IMAGE_SUFFIXES)}) in {folder}")
        self._folder = folder
        self._detector = detector
        self._fps = _checked_fps(fps)

    @property
    def name(self) -> str:
        return self._folder.name

    @property
    def fps(self) -> float | None:
        return self._fps

    @property
    def frame_count(self) -> int | None:
        return len(self._paths)

    @property
    def live(self) -> bool:
        return False

    def frames(self) -> Iterator[SourceFrame]:
        for frame, path in enumerate(self._paths, start=1):
            image = cv2.imread(str(path), cv2.IMREAD_COLOR)
            if image is None:
                raise ValueError(f"{path} is not an image OpenCV can read")
            yield SourceFrame(frame, self._detector.detect(image), image)


def _person_detections(rows: np.ndarray) -> Detections:
    """(N, 5) [x1, y1, x2, y2, score] of a detector that only reports people."""
    return Detections(rows[:, :4], rows[:, 4], np.full(len(rows), COCO_PERSON))


class MotReplaySource:
    """A MOTChallenge ``det.txt`` replayed as person detections, frames 1..last (empty ones too)."""

    def __init__(self, det_path: Path, fps: float | None = None) -> None:
        if not det_path.is_file():
            raise FileNotFoundError(f"detection file not found: {det_path}")
        self._path = det_path
        self._fps = _checked_fps(fps)

    @cached_property
    def _by_frame(self) -> dict[int, np.ndarray]:
        return read_mot_detections(self._path)

    @property
    def name(self) -> str:
        # MOTChallenge keeps det.txt in <sequence>/ or <sequence>/det/
        parent = self._path.parent
        return parent.parent.name if parent.name == "det" else parent.name

    @property
    def fps(self) -> float | None:
        return self._fps

    @property
    def frame_count(self) -> int | None:
        return max(self._by_frame, default=0)

    @property
    def live(self) -> bool:
        return False

    def frames(self) -> Iterator[SourceFrame]:
        empty = np.zeros((0, 5))
        for frame in range(1, max(self._by_frame, default=0) + 1):
            yield SourceFrame(frame, _person_detections(self._by_frame.get(frame, empty)))


class EmulatedSource:
    """Detections an emulator made from annotations (``fedvru.perception.emulation``); no pixels.

    The emulated frames must be consecutive (pass ``frame_ids`` to the emulator so that frames
    without annotations are there too): SORT counts misses per frame it is stepped.
    """

    def __init__(self, emulated: Mapping[int, EmulatedFrame], fps: float, name: str) -> None:
        frames = sorted(emulated)
        if frames and frames != list(range(frames[0], frames[-1] + 1)):
            raise ValueError("emulated frames must be consecutive; pass frame_ids to the emulator")
        if _checked_fps(fps) is None:
            raise ValueError("an emulated source needs its frame rate")
        self._emulated = dict(emulated)
        self._fps = fps
        self._name = name

    @property
    def name(self) -> str:
        return self._name

    @property
    def fps(self) -> float | None:
        return self._fps

    @property
    def frame_count(self) -> int | None:
        return len(self._emulated)

    @property
    def live(self) -> bool:
        return False

    def frames(self) -> Iterator[SourceFrame]:
        for frame in sorted(self._emulated):
            yield SourceFrame(frame, self._emulated[frame].detections)


def emulated_world_source(
    rows: np.ndarray,
    world_from_image: np.ndarray,
    name: str,
    camera_fps: float = ETHUCY_VIDEO_FPS,
    config: EmulatorConfig = EmulatorConfig(),
) -> tuple[EmulatedSource, Calibration]:
    """World rows ``frame agent x_m y_m`` (ETH/UCY) as a virtual camera's detections, and its calibration.

    The rows are annotations at 2.5 Hz, whatever their frame step (10 in ETH/UCY and the
    synthetic crowds: frames of a 25 frames/s video), so frame ``step × k`` is at ``0.4 k`` s and
    the trajectories come out in that numbering. Annotations that sparse defeat SORT (a walker
    moves most of a box width between them, so IoU association fails), so each agent is first
    interpolated at every frame of the virtual camera, ``camera_fps``, between consecutive
    annotations (longer gaps are not bridged). The data sets' homographies disagree on pixel
    conventions (ETH's take row, column; UCY's are centred on the image), so the camera is
    virtual: the frame is the smallest one holding every box, and the returned calibration, for
    building the trajectories, is the given homography shifted to that frame.
    """
    _checked_fps(camera_fps)
    rows = np.asarray(rows, dtype=np.float64)
    if rows.ndim != 2 or rows.shape[1] < 4 or len(rows) == 0:
        raise ValueError(f"rows must be a non-empty (N, >=4) frame, agent_id, x_m, y_m array; got shape {rows.shape}")
    annotation_step_s = 1.0 / FRAME_RATE_HZ
    numbering_fps = infer_frame_step(rows[:, 0]) * FRAME_RATE_HZ  # the rate the frame numbers count
    dense = []
    for agent in np.unique(rows[:, 1]):
        own = rows[rows[:, 1] == agent]
        own = own[np.argsort(own[:, 0])]
        for segment in resample(own[:, 0] / numbering_fps, own[:, 2:4], camera_fps, annotation_step_s):
            dense.append(np.column_stack((segment.steps, np.full(segment.steps.size, agent), segment.xy_m)))
    dense_rows = np.concatenate(dense)
    pixels, px_per_m = image_points(world_from_image, dense_rows[:, 2:4])
    heights_px = config.person_height_m * px_per_m if config.person_height_px is None else config.person_height_px
    half_widths_px = 0.5 * config.aspect_ratio * np.broadcast_to(heights_px, px_per_m.shape)
    margin_px = 3.0 * config.position_noise_px  # noise does not push boxes out of the frame
    origin_px = np.array([(pixels[:, 0] - half_widths_px).min(), (pixels[:, 1] - heights_px).min()]) - margin_px
    corner_px = np.array([(pixels[:, 0] + half_widths_px).max(), pixels[:, 1].max()]) + margin_px
    width_px, height_px = (int(np.ceil(size)) for size in corner_px - origin_px)
    image_from_shifted = np.array([[1.0, 0.0, origin_px[0]], [0.0, 1.0, origin_px[1]], [0.0, 0.0, 1.0]])
    shifted = np.asarray(world_from_image, dtype=np.float64) @ image_from_shifted
    first, last = int(dense_rows[:, 0].min()), int(dense_rows[:, 0].max())
    emulated = emulate_from_world(dense_rows, shifted, width_px, height_px, config, frame_ids=range(first, last + 1))
    return EmulatedSource(emulated, camera_fps, name), Calibration(shifted, "m")


def emulated_file_source(
    path: Path,
    calibration: Calibration,
    camera_fps: float = ETHUCY_VIDEO_FPS,
    config: EmulatorConfig = EmulatorConfig(),
) -> tuple[EmulatedSource, Calibration]:
    """An ETH/UCY-format file seen by a virtual camera whose image→world mapping is ``calibration``.

    The rows are metres, so a camera without a metric calibration could not place them.
    """
    if calibration.units != "m":
        raise ValueError(
            f"emulating detections from {path} needs the virtual camera's calibration, "
            "a homography or a metres-per-pixel scale: its rows are world metres"
        )
    rows = read_ethucy_file(path)
    if len(rows) == 0:
        raise TrajectoryFileError(f"{path} holds no frame ped_id x y rows to emulate detections from")
    return emulated_world_source(rows, calibration.world_from_image, path.stem, camera_fps, config)


def detector_spec(
    model: Path | None,
    weights: Path | None = None,
    kind: DetectorKind | None = None,
    input_size_px: int | None = None,
    confidence_threshold: float = DetectorSpec.confidence_threshold,
    backend: Literal["opencv", "onnxruntime"] = "opencv",
) -> DetectorSpec | None:
    """The detector named by a model file (kind from its suffix: .onnx, or a Darknet .cfg beside
    its .weights) or by kind alone (hog); None when nothing names one (a det.txt replay)."""
    if kind is None:
        if model is None:
            if weights is not None:
                raise ValueError("Darknet .weights need their .cfg as the model")
            return None
        suffix = model.suffix.lower()
        if suffix not in (".onnx", ".cfg"):
            raise ValueError(f"cannot tell the detector from {model}: expected a YOLO11 .onnx or a Darknet .cfg")
        kind = "onnx" if suffix == ".onnx" else "darknet"
    if kind == "darknet" and weights is None:
        raise ValueError("a Darknet model needs its .weights file beside the .cfg")
    if kind != "darknet" and weights is not None:
        raise ValueError(f"only Darknet models take a .weights file, not {kind!r}")
    if kind == "hog" and model is not None:
        raise ValueError("the HOG detector takes no model file")
    model_path, config_path = (weights, model) if kind == "darknet" else (model, None)
    return DetectorSpec(
        kind,
        model_path=model_path,
        config_path=config_path,
        input_size_px=input_size_px,
        confidence_threshold=confidence_threshold,
        backend=backend,
    )


def open_source(
    kind: SourceKind,
    location: str | Path,
    detector: DetectorSpec | None,
    calibration: Calibration,
    fps: float | None = None,
    emulator: EmulatorConfig = EmulatorConfig(),
) -> tuple[FrameSource, Calibration]:
    """The source a kind and location name, and the calibration its trajectories are built with.

    A video file, a camera index, an image folder, a det.txt, or an ETH/UCY-format file whose
    detections are emulated (``emulator``; ``fps`` is then the virtual camera's, by default
    ETH/UCY's video rate). Only an emulated source changes the calibration: its virtual camera
    frames the rows. Sources with pixels need a detector and load it now, so a missing model
    fails before any frame.
    """
    if kind in ("det", "emulated"):
        if detector is not None:
            what = "a det.txt replay" if kind == "det" else "an emulated source"
            raise ValueError(f"{what} brings its own detections: a detector does not apply")
        if kind == "emulated":
            camera_fps = ETHUCY_VIDEO_FPS if fps is None else fps
            return emulated_file_source(Path(location), calibration, camera_fps, emulator)
        return MotReplaySource(Path(location), fps), calibration
    if kind not in SOURCE_KINDS:
        raise ValueError(f"unknown source kind {kind!r}; expected one of {SOURCE_KINDS}")
    if detector is None:
        raise ValueError(f"a {kind} source needs a detector: a model (.onnx, or Darknet .cfg + .weights) or hog")
    loaded = load_detector(detector)
    if kind == "images":
        return ImageFolderSource(Path(location), loaded, fps), calibration
    if kind == "camera":
        try:
            index = int(location)
        except ValueError:
            raise ValueError(f"a camera is named by its index (0, 1, ...), got {location!r}") from None
        return CaptureSource(index, loaded, fps), calibration
    return CaptureSource(Path(location), loaded, fps), calibration


@dataclass(frozen=True)
class Calibration:
    """How a camera's pixels become trajectory positions; the units travel with the matrix because
    the ETH/UCY layout has no place to state them."""

    world_from_image: np.ndarray  # 3×3 image→world homography
    units: Units


PIXELS = Calibration(np.eye(3), "px")  # no calibration: trajectories stay in image pixels


def load_calibration(homography_path: Path | None, metres_per_pixel: float | None) -> Calibration:
    """The calibration a homography file or a metres-per-pixel scale gives.

    A scale alone suits a top-down camera: it maps pixels to metres with y negated (image y points
    down), as ``fedvru.common.sdd`` does, so the world frame is right-handed. Without either,
    positions stay in pixels.
    """
    if homography_path is not None and metres_per_pixel is not None:
        raise ValueError("give a homography or a metres-per-pixel scale, not both")
    if homography_path is not None:
        return Calibration(read_homography(homography_path), "m")
    if metres_per_pixel is not None:
        if not (np.isfinite(metres_per_pixel) and metres_per_pixel > 0):
            raise ValueError(f"metres_per_pixel must be positive and finite, got {metres_per_pixel}")
        return Calibration(np.diag([metres_per_pixel, -metres_per_pixel, 1.0]), "m")
    return PIXELS


@dataclass(frozen=True)
class PerceptionConfig:
    """What the chain keeps between the detector and the trajectories."""

    sort: SortConfig = PERCEPTION_SORT_CONFIG
    classes: tuple[str, ...] = VRU_LABELS  # track labels kept, by majority vote per track
    max_frames: int | None = None  # stop after this many frames (None: the whole source)

    def __post_init__(self) -> None:
        unknown = sorted(set(self.classes) - set(VRU_LABELS))
        if unknown or not self.classes:
            raise ValueError(f"classes must be a non-empty subset of {VRU_LABELS}, got {self.classes}")
        if self.max_frames is not None and self.max_frames <= 0:
            raise ValueError(f"max_frames must be positive, got {self.max_frames}")


class TrackedBox(NamedTuple):
    """One reported box of a track: SORT's posterior box and the score of the detection it took."""

    frame: int
    track_id: int
    x1: float
    y1: float
    x2: float
    y2: float
    score: float


@dataclass(frozen=True)
class PerceptionResult:
    """What one run saw: kept tracks, their labels, their trajectories, and how fast it ran."""

    scene: str
    camera_fps: float
    num_frames: int
    elapsed_s: float
    boxes: list[TrackedBox]
    labels_by_track: dict[int, str]
    trajectory_rows: np.ndarray  # (N, 4) ETH/UCY frame trajectory_id x y
    units: Units
    interrupted: bool
    trajectory_labels: dict[int, str] = field(init=False)

    def __post_init__(self) -> None:
        labels = {
            int(trajectory_id): self.labels_by_track[int(trajectory_id) // SEGMENT_ID_STRIDE]
            for trajectory_id in np.unique(self.trajectory_rows[:, 1])
        }
        object.__setattr__(self, "trajectory_labels", labels)

    @property
    def frames_per_s(self) -> float:
        """Frames through the whole chain (reading, detection, tracking) per second of wall time."""
        return self.num_frames / self.elapsed_s if self.elapsed_s > 0 else float("nan")

    def windows(self) -> list[SceneWindow]:
        """The 8 + 12 step windows of every fully present trajectory, labelled per agent."""
        return label_windows(windows_from_rows(self.trajectory_rows, self.scene), self.trajectory_labels)

    def summary(self) -> dict[str, object]:
        return {
            "scene": self.scene,
            "frames": self.num_frames,
            "camera_fps": self.camera_fps,
            "elapsed_s": round(self.elapsed_s, 3),
            "chain_fps": round(self.frames_per_s, 2),
            "tracks": len(self.labels_by_track),
            "cyclist_tracks": sum(label == CYCLIST for label in self.labels_by_track.values()),
            "trajectories": len(self.trajectory_labels),
            "windows": len(self.windows()),
            "units": {"m": "metres", "px": "pixels"}[self.units],
            "interrupted": self.interrupted,
        }


def source_fps(source: FrameSource) -> float:
    """The source's frame rate, which time stamps every track box; image folders and det.txt have none."""
    if source.fps is None:
        raise ValueError(f"source {source.name!r} has no frame rate of its own: give it (fps)")
    return source.fps


FrameCallback = Callable[[SourceFrame, SortFrame, TrackLabelVoter], None]


def run_perception(
    source: FrameSource,
    calibration: Calibration,
    config: PerceptionConfig = PerceptionConfig(),
    on_frame: FrameCallback | None = None,
    progress: bool = True,
) -> PerceptionResult:
    """Detect, track and label every frame of a source, then build the kept tracks' trajectories.

    ``on_frame`` sees each frame with what SORT reported on it (the preview draws from it);
    ``progress`` shows a tqdm bar with the frame rate on stderr.
    """
    camera_fps = source_fps(source)
    tracker = SortTracker(config.sort)
    voter = TrackLabelVoter()
    boxes: list[TrackedBox] = []
    totals = [count for count in (source.frame_count, config.max_frames) if count is not None]
    frames = islice(source.frames(), config.max_frames)
    bar = tqdm(
        frames, total=min(totals, default=None), unit="frame", desc=source.name, disable=not progress, file=sys.stderr
    )
    num_frames, interrupted = 0, False
    start_s = time.perf_counter()
    try:
        for item in bar:
            persons = np.flatnonzero(item.detections.class_ids == COCO_PERSON)
            flags = cyclist_flags(item.detections)[persons]
            people = item.detections.select(persons)
            reported = tracker.step(people.sort_input())
            voter.add(reported.track_ids, flags[reported.detection_indices])
            scores = people.scores[reported.detection_indices]
            boxes.extend(
                TrackedBox(item.frame, int(track_id), *(float(v) for v in box), float(score))
                for box, track_id, score in zip(reported.boxes, reported.track_ids, scores)
            )
            if on_frame is not None:
                on_frame(item, reported, voter)
            num_frames += 1
    except KeyboardInterrupt:
        if not source.live:
            raise
        interrupted = True  # a camera ends when its user says so; what it saw is kept
    finally:
        bar.close()
    elapsed_s = time.perf_counter() - start_s
    labels = {track_id: label for track_id, label in voter.labels().items() if label in config.classes}
    kept = [box for box in boxes if box.track_id in labels]
    track_rows = [TrackRow(b.frame, b.track_id, b.x1, b.y1, b.x2 - b.x1, b.y2 - b.y1) for b in kept]
    trajectory_config = TrajectoryConfig(camera_fps=camera_fps)
    trajectory_rows = build_trajectory_rows(track_rows, calibration.world_from_image, trajectory_config)
    return PerceptionResult(
        source.name, camera_fps, num_frames, elapsed_s, kept, labels, trajectory_rows, calibration.units, interrupted
    )


def format_tracks_csv(result: PerceptionResult) -> str:
    """``frame,track_id,x1,y1,x2,y2,score,label`` with a header, boxes in pixels to 2 decimals."""
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(TRACKS_CSV_HEADER)
    for box in result.boxes:
        corners = (f"{value:.2f}" for value in (box.x1, box.y1, box.x2, box.y2))
        writer.writerow((box.frame, box.track_id, *corners, f"{box.score:.4f}", result.labels_by_track[box.track_id]))
    return buffer.getvalue()


def write_perception_files(directory: Path, result: PerceptionResult) -> dict[str, Path]:
    """tracks.csv, trajectories.txt (ETH/UCY layout, in ``result.units``) and summary.json."""
    directory.mkdir(parents=True, exist_ok=True)
    paths = {name: directory / name for name in (TRACKS_FILE, TRAJECTORIES_FILE, SUMMARY_FILE)}
    atomic_write(paths[TRACKS_FILE], format_tracks_csv(result).encode())
    write_ethucy_file(paths[TRAJECTORIES_FILE], result.trajectory_rows)
    atomic_write(paths[SUMMARY_FILE], (json.dumps(result.summary(), indent=2) + "\n").encode())
    return paths


# Pedestrians in colours told apart by id, cyclists all in red so they stand out.
_PEDESTRIAN_PALETTE_BGR = ((75, 180, 60), (25, 225, 255), (200, 130, 0), (48, 130, 245), (180, 30, 145), (240, 240, 70))
_CYCLIST_BGR = (0, 0, 255)


def draw_tracks(image_bgr: np.ndarray, reported: SortFrame, voter: TrackLabelVoter) -> np.ndarray:
    """A copy of the frame with each reported track's box and id; cyclists (by the vote so far) in red."""
    canvas = image_bgr.copy()
    for box, track_id in zip(reported.boxes, reported.track_ids):
        label = voter.label(int(track_id))
        palette = _PEDESTRIAN_PALETTE_BGR
        colour = _CYCLIST_BGR if label == CYCLIST else palette[int(track_id) % len(palette)]
        x1, y1, x2, y2 = (int(round(v)) for v in box)
        cv2.rectangle(canvas, (x1, y1), (x2, y2), colour, 2)
        text = f"{track_id} {CYCLIST}" if label == CYCLIST else str(track_id)  # neighbours' labels would overlap
        cv2.putText(canvas, text, (x1, max(y1 - 4, 10)), cv2.FONT_HERSHEY_SIMPLEX, 0.4, colour, 1, cv2.LINE_AA)
    return canvas


class PreviewWriter:
    """The annotated frames as one video (mp4v) or as numbered PNG files; frames without pixels are skipped."""

    def __init__(self, path: Path, mode: Literal["video", "frames"], fps: float) -> None:
        self.path = path
        self._mode = mode
        self._fps = fps
        self._video: cv2.VideoWriter | None = None
        self._size: tuple[int, int] | None = None
        self.frames_written = 0

    def __call__(self, item: SourceFrame, reported: SortFrame, voter: TrackLabelVoter) -> None:
        if item.image_bgr is None:
            return
        canvas = draw_tracks(item.image_bgr, reported, voter)
        if self._mode == "frames":
            self.path.mkdir(parents=True, exist_ok=True)
            if not cv2.imwrite(str(self.path / f"{item.frame:06d}.png"), canvas):
                raise ValueError(f"cannot write a preview frame into {self.path}")
        else:
            size = (canvas.shape[1], canvas.shape[0])
            if self._video is None:
                self._video = cv2.VideoWriter(str(self.path), cv2.VideoWriter_fourcc(*"mp4v"), self._fps, size)
                if not self._video.isOpened():
                    raise ValueError(f"OpenCV cannot write an mp4v video at {self.path}")
                self._size = size
            elif size != self._size:
                raise ValueError(f"frame {item.frame} is {size} but the preview video is {self._size}: use frames")
            self._video.write(canvas)
        self.frames_written += 1

    def close(self) -> None:
        if self._video is not None:
            self._video.release()


def perceive_on_vehicle(
    source: FrameSource, calibration: Calibration, config: PerceptionConfig, keep_dir: Path | None
) -> PerceptionResult:
    """One quiet run of the chain for a client, logged, and written to ``keep_dir`` when given."""
    result = run_perception(source, calibration, config, progress=False)
    logger.info(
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


class PerceptionProvider(SplitsOnceProvider):
    """A vehicle's client data from what its camera saw: the chain runs once, on first use.

    Trajectories stay on the vehicle; with ``keep_dir`` they are also written there (tracks.csv,
    trajectories.txt, summary.json) for inspection. Train and test are the first 80 % and the
    last 20 % of the recording's time (``split_by_time``), so a window never straddles the split
    and the test part is the later driving, as in deployment.
    """

    def __init__(
        self,
        source: FrameSource,
        calibration: Calibration,
        config: PerceptionConfig = PerceptionConfig(),
        keep_dir: Path | None = None,
    ) -> None:
        self.source = source
        self.calibration = calibration
        self.config = config
        self.keep_dir = keep_dir

    @property
    def domain(self) -> str:
        return self.source.name

    @cached_property
    def result(self) -> PerceptionResult:
        return perceive_on_vehicle(self.source, self.calibration, self.config, self.keep_dir)

    def _compute_splits(self) -> WindowSplits:
        result = self.result
        return labelled_time_splits(
            result.trajectory_rows, result.scene, result.trajectory_labels,
            f"perception of {result.scene} ({result.num_frames} frames)",
        )


@dataclass(eq=False)
class PerceivedShardProvider(SplitsOnceProvider):
    """A simulated vehicle's shard as its camera would have seen it: emulated detections of the
    annotations through a virtual camera → SORT → trajectories, so it trains on the same chain's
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
        _checked_fps(self.camera_fps)  # at construction, not at first use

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
        return perceive_on_vehicle(source, calibration, self.config, keep_dir).windows()

    def _compute_splits(self) -> WindowSplits:
        source = f"perception of {self.shard.description}"
        return windows_of_splits(self.shard.row_splits(), source, self._perceived_windows)


def perceive_to_directory(
    source: FrameSource,
    calibration: Calibration,
    out_dir: Path,
    config: PerceptionConfig = PerceptionConfig(),
    preview: PreviewMode = "video",
    progress: bool = True,
) -> tuple[PerceptionResult, dict[str, Path]]:
    """One run written to ``out_dir``: the perception files and the preview (preview.mp4 or preview/)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    writer = None
    if preview != "none":
        writer = PreviewWriter(out_dir / ("preview.mp4" if preview == "video" else "preview"), preview, source_fps(source))
    try:
        result = run_perception(source, calibration, config, writer, progress)
    finally:
        if writer is not None:
            writer.close()
    paths = write_perception_files(out_dir, result)
    if writer is not None and writer.frames_written:
        paths["preview"] = writer.path
    return result, paths
