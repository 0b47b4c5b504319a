"""Frame sources of the perception chain: where its frames, with pixels or with detections, come from.

- pixels: a video file or a camera (``cv2.VideoCapture``), or a folder of images; the chain's
  detect stage finds the people in them;
- detections without pixels: a MOTChallenge ``det.txt`` replayed, or detections emulated from
  annotations (``fedvru.perception.emulation``), ETH/UCY world rows or SDD pixel boxes. These
  frames skip the detect stage.

A source only reads: decoding the next frame is the chain's read stage, which runs while the
detector works on the previous one.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Protocol

import cv2
import numpy as np

from fedvru.common.data.ethucy import TrajectoryFileError, infer_frame_step, read_ethucy_file
from fedvru.common.data.windows import FRAME_RATE_HZ
from fedvru.perception.calibration import Calibration
from fedvru.perception.detection import COCO_PERSON, Detections
from fedvru.perception.emulation import EmulatedFrame, EmulatorConfig, emulate_from_world, image_points
from fedvru.perception.mot import read_mot_detections
from fedvru.perception.trajectories import resample

IMAGE_SUFFIXES = (".bmp", ".jpeg", ".jpg", ".png", ".tif", ".tiff")
ETHUCY_VIDEO_FPS = 25.0  # ETH/UCY number their annotations by the frames of 25 frames/s videos


@dataclass(frozen=True)
class SourceFrame:
    """One frame of a source: its picture, its detections, or both once the detect stage ran."""

    frame: int  # the source's frame number; time = frame / fps
    detections: Detections | None = None  # None: the detect stage finds them in the picture
    image_bgr: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.detections is None and self.image_bgr is None:
            raise ValueError(f"frame {self.frame} carries neither a picture nor detections")


class FrameSource(Protocol):
    """Where a run's frames come from. Building one checks its files; iterating reads them."""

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
        """Every frame in order, empty ones included: the tracker must be stepped on each."""
        ...


def source_fps(source: FrameSource) -> float:
    """The source's frame rate, which time stamps every track box; image folders and det.txt have none."""
    if source.fps is None:
        raise ValueError(f"source {source.name!r} has no frame rate of its own: give it (fps)")
    return source.fps


def checked_fps(fps: float | None) -> float | None:
    if fps is not None and not (np.isfinite(fps) and fps > 0):
        raise ValueError(f"fps must be positive and finite, got {fps}")
    return fps


class CaptureSource:
    """A video file or a camera, read through ``cv2.VideoCapture``."""

    def __init__(self, target: Path | int, fps: float | None = None) -> None:
        if isinstance(target, Path) and not target.is_file():
            raise FileNotFoundError(f"video file not found: {target}")
        self._target = target
        capture = self._open()
        try:
            own_fps = capture.get(cv2.CAP_PROP_FPS)
            own_count = int(capture.get(cv2.CAP_PROP_FRAME_COUNT))
        finally:
            capture.release()
        # containers and cameras report 0 when they do not know
        self._fps = checked_fps(fps) or (own_fps if own_fps > 0 else None)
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
                yield SourceFrame(frame, image_bgr=image)
        finally:
            capture.release()


class ImageFolderSource:
    """The images of a folder in file-name order (zero-pad the numbers)."""

    def __init__(self, folder: Path, fps: float | None = None) -> None:
        if not folder.is_dir():
            raise FileNotFoundError(f"image folder not found: {folder}")
        self._paths = sorted(path for path in folder.iterdir() if path.suffix.lower() in IMAGE_SUFFIXES)
        if not self._paths:
            raise FileNotFoundError(f"no images ({', '.join(IMAGE_SUFFIXES)}) in {folder}")
        self._folder = folder
        self._fps = checked_fps(fps)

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
            yield SourceFrame(frame, image_bgr=image)


def _person_detections(rows: np.ndarray) -> Detections:
    """(N, 5) [x1, y1, x2, y2, score] of a detector that only reports people."""
    return Detections(rows[:, :4], rows[:, 4], np.full(len(rows), COCO_PERSON))


class MotReplaySource:
    """A MOTChallenge ``det.txt`` replayed as person detections, frames 1..last (empty ones too)."""

    def __init__(self, det_path: Path, fps: float | None = None) -> None:
        if not det_path.is_file():
            raise FileNotFoundError(f"detection file not found: {det_path}")
        self._path = det_path
        self._fps = checked_fps(fps)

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
    without annotations are there too): the tracker counts misses per frame it is stepped.
    """

    def __init__(self, emulated: Mapping[int, EmulatedFrame], fps: float, name: str) -> None:
        frames = sorted(emulated)
        if frames and frames != list(range(frames[0], frames[-1] + 1)):
            raise ValueError("emulated frames must be consecutive; pass frame_ids to the emulator")
        if checked_fps(fps) is None:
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
    checked_fps(camera_fps)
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
