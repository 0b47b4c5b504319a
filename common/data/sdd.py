"""Stanford Drone Dataset (SDD) annotations as metric, labelled trajectory windows.

``<scene>/<video>/annotations.txt`` holds one box a line, space separated:
``track_id xmin ymin xmax ymax frame lost occluded generated "label"`` in pixels at 30 frames/s.
Conversion, chosen to match the usual SDD practice:

- ``lost == 1`` rows are dropped (the agent is outside the view; the box is stale). Occluded and
  ``generated`` (interpolated by the annotation tool) rows are kept: most rows are generated
  (14 690 of 15 085 in deathCircle/video2), and occluded boxes are still the annotator's position.
- Resampled to 2.5 Hz by keeping frames with ``frame % 12 == 0`` (30 / 2.5 = 12); frame numbers
  stay those of the video, so the windows' frame step is 12.
- Position = box centre ``((xmin + xmax) / 2, (ymin + ymax) / 2)`` times the video's metres per
  pixel from ``estimated_scales.yaml``. The drone looks straight down, so the box is the agent's
  footprint seen from above and its centre is where the agent stands (a bottom-centre, right for
  an oblique camera, would move with the box's shape: a biker's box lengthens as it turns).
  Image y points down; it is negated so the frame is right-handed (x right, y up in
  ``reference.jpg``) like ETH/UCY's world frames: a mirrored frame would turn keep-right into
  keep-left behaviour for a model trained across datasets.
- The class label (Pedestrian, Biker, Skater, Cart, Car, Bus) is kept per track and carried into
  each window's ``agent_labels``, so cyclists (Biker) stay distinguishable. Vehicles and
  benchmarks keep pedestrians only, as in ETH/UCY, unless asked for cyclists too
  (:func:`vru_classes`).
- A vehicle's share (:func:`sdd_shard`) is split by track, not by time: the videos here are
  14-19 s excerpts, shorter than the two 7.6 s windows a time split needs.
"""

from __future__ import annotations

from collections.abc import Collection
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np
import yaml

from fedvru.common.data.datasets import LabelledRows, TrackSplitProvider, label_windows
from fedvru.common.data.ethucy import windows_from_rows
from fedvru.common.data.windows import SceneWindow

SDD_LABELS = ("Pedestrian", "Biker", "Skater", "Cart", "Car", "Bus")
DEFAULT_CLASSES = ("Pedestrian",)
CYCLIST_CLASSES = ("Biker",)
SDD_FRAME_RATE_HZ = 30.0
RESAMPLE_EVERY_FRAMES = 12  # 30 Hz / 2.5 Hz
SCALES_FILE = "estimated_scales.yaml"
ANNOTATIONS_FILE = "annotations.txt"
_NUM_FIELDS = 10
_NUM_INTEGER_FIELDS = 9


class SddError(ValueError):
    """An SDD annotation file, scale file or request that cannot be honoured."""


@dataclass(frozen=True)
class SddTracks:
    """One video's resampled tracks: ETH/UCY-style rows and the class of every track in them."""

    rows: np.ndarray  # (N, 4) float64: frame (30 Hz numbering), track_id, x_m, y_m
    labels_by_id: dict[int, str]

    def select(self, classes: Collection[str] | None) -> SddTracks:
        """Only the tracks of the given classes (all when ``None``); unknown class names are an error."""
        if classes is None:
            return self
        unknown = sorted(set(classes) - set(SDD_LABELS))
        if unknown:
            raise SddError(f"unknown SDD classes {unknown}; known: {list(SDD_LABELS)}")
        kept = {track_id: label for track_id, label in self.labels_by_id.items() if label in classes}
        mask = np.isin(self.rows[:, 1], np.fromiter(kept, dtype=np.float64, count=len(kept)))
        return SddTracks(self.rows[mask], kept)


def _parse_line(fields: list[str], where: str) -> tuple[list[int], str]:
    if len(fields) != _NUM_FIELDS:
        raise SddError(
            f"{where}: expected {_NUM_FIELDS} fields "
            f'(track_id xmin ymin xmax ymax frame lost occluded generated "label"), got {len(fields)}'
        )
    try:
        values = [int(field) for field in fields[:_NUM_INTEGER_FIELDS]]
    except ValueError:
        raise SddError(f"{where}: the first {_NUM_INTEGER_FIELDS} fields must be integers") from None
    _, xmin, ymin, xmax, ymax, frame, *flags = values
    if xmax < xmin or ymax < ymin:
        raise SddError(f"{where}: box corners out of order ({xmin}, {ymin}, {xmax}, {ymax})")
    if frame < 0 or any(flag not in (0, 1) for flag in flags):
        raise SddError(f"{where}: frame must be >= 0 and lost/occluded/generated 0 or 1")
    label = fields[-1]
    if len(label) < 3 or label[0] != '"' or label[-1] != '"':
        raise SddError(f'{where}: the label must be a quoted name such as "Biker", got {label}')
    return values, label[1:-1]


def read_sdd_annotations(path: str | Path, metres_per_pixel: float) -> SddTracks:
    """Read one ``annotations.txt``: drop lost boxes, keep every 12th frame, box centres in metres.

    Parsed line by line so a bad line is reported as ``file:line``; a track whose label changes
    is an error too, since each agent must have one class.
    """
    file_path = Path(path)
    if not file_path.is_file():
        raise FileNotFoundError(f"SDD annotation file not found: {file_path}")
    if not np.isfinite(metres_per_pixel) or metres_per_pixel <= 0:
        raise SddError(f"metres_per_pixel must be positive and finite, got {metres_per_pixel}")
    kept: list[tuple[int, int, float, float]] = []
    labels_by_id: dict[int, str] = {}
    with file_path.open(encoding="utf-8") as handle:
        for line_number, line in enumerate(handle, start=1):
            fields = line.split()
            if not fields:
                continue
            where = f"{file_path}:{line_number}"
            (track_id, xmin, ymin, xmax, ymax, frame, lost, _, _), label = _parse_line(fields, where)
            if labels_by_id.setdefault(track_id, label) != label:
                raise SddError(f"{where}: track {track_id} is {label!r} here but {labels_by_id[track_id]!r} before")
            if lost == 0 and frame % RESAMPLE_EVERY_FRAMES == 0:
                kept.append((frame, track_id, 0.5 * (xmin + xmax), 0.5 * (ymin + ymax)))
    rows = np.asarray(kept, dtype=np.float64).reshape(-1, 4)
    rows[:, 2] *= metres_per_pixel
    rows[:, 3] *= -metres_per_pixel
    present = {int(track_id) for track_id in np.unique(rows[:, 1])}
    return SddTracks(rows, {track_id: label for track_id, label in labels_by_id.items() if track_id in present})


def sdd_scale(scales_yaml: str | Path, scene: str, video: str) -> float:
    """Metres per pixel of one video from ``estimated_scales.yaml`` (``scene: video: scale:``)."""
    file_path = Path(scales_yaml)
    if not file_path.is_file():
        raise FileNotFoundError(f"SDD scale file not found: {file_path}")
    scales = yaml.safe_load(file_path.read_text(encoding="utf-8"))
    if not isinstance(scales, dict):
        raise SddError(f"{file_path}: expected a mapping of scenes, got {type(scales).__name__}")
    if scene not in scales:
        raise SddError(f"{file_path}: unknown SDD scene {scene!r}; known: {sorted(scales)}")
    videos = scales[scene]
    if not isinstance(videos, dict) or video not in videos:
        known = sorted(videos) if isinstance(videos, dict) else []
        raise SddError(f"{file_path}: unknown video {video!r} of scene {scene!r}; known: {known}")
    entry = videos[video]
    scale = entry.get("scale") if isinstance(entry, dict) else None
    if isinstance(scale, bool) or not isinstance(scale, (int, float)) or not np.isfinite(scale) or scale <= 0:
        raise SddError(f"{file_path}: {scene}/{video} has no positive 'scale' entry: {entry!r}")
    return float(scale)


def sdd_scene_name(scene: str, video: str) -> str:
    """The windows' scene name: unique across SDD and usable as a file stem."""
    return f"sdd-{scene}-{video}"


def read_sdd_video(root: str | Path, scene: str, video: str, classes: Collection[str] | None = None) -> SddTracks:
    """The tracks of ``<root>/<scene>/<video>`` in metres, restricted to ``classes`` if given."""
    sdd_root = Path(root)
    scale = sdd_scale(sdd_root / SCALES_FILE, scene, video)
    return read_sdd_annotations(sdd_root / scene / video / ANNOTATIONS_FILE, scale).select(classes)


def load_sdd_video(
    root: str | Path, scene: str, video: str, classes: Collection[str] | None = None
) -> list[SceneWindow]:
    """Labelled windows of one video; ``root`` is the folder holding ``estimated_scales.yaml``."""
    tracks = read_sdd_video(root, scene, video, classes)
    return label_windows(windows_from_rows(tracks.rows, sdd_scene_name(scene, video)), tracks.labels_by_id)


def vru_classes(with_cyclists: bool) -> tuple[str, ...]:
    """The SDD classes of pedestrians, and of cyclists (Biker) if asked."""
    return DEFAULT_CLASSES + (CYCLIST_CLASSES if with_cyclists else ())


def sdd_videos(root: str | Path) -> list[tuple[str, str]]:
    """The ``(scene, video)`` pairs under ``root`` that have annotations, sorted; an error if none."""
    sdd_root = Path(root)
    if not (sdd_root / SCALES_FILE).is_file():
        raise FileNotFoundError(f"SDD root {sdd_root} has no {SCALES_FILE} (give the folder holding it)")
    videos = sorted((path.parent.parent.name, path.parent.name) for path in sdd_root.glob(f"*/*/{ANNOTATIONS_FILE}"))
    if not videos:
        raise FileNotFoundError(f"no <scene>/<video>/{ANNOTATIONS_FILE} under {sdd_root}")
    return videos


def sdd_recording(root: str | Path, scene: str, video: str, classes: Collection[str] | None = DEFAULT_CLASSES) -> LabelledRows:
    """One video's tracks of ``classes`` as a labelled recording named by :func:`sdd_scene_name`."""
    tracks = read_sdd_video(root, scene, video, classes)
    return LabelledRows(sdd_scene_name(scene, video), tracks.rows, tracks.labels_by_id)


@lru_cache(maxsize=8)
def _sdd_recordings(root: Path, classes: tuple[str, ...]) -> tuple[LabelledRows, ...]:
    """Every video's recording, read once per process: an in-memory fleet's vehicles share them."""
    return tuple(sdd_recording(root, scene, video, classes) for scene, video in sdd_videos(root))


def sdd_shard(
    root: str | Path, index: int, num_clients: int, classes: Collection[str] = DEFAULT_CLASSES
) -> TrackSplitProvider:
    """Client ``index`` of a fleet sharing an SDD root: whole videos round-robin, split by track."""
    sdd_root = Path(root)
    kept = tuple(sorted(classes))
    unknown = sorted(set(kept) - set(SDD_LABELS))
    if unknown or not kept:
        raise SddError(f"unknown SDD classes {unknown}; choose from {list(SDD_LABELS)}")
    for scene, video in sdd_videos(sdd_root):
        sdd_scale(sdd_root / SCALES_FILE, scene, video)  # fail at construction on a video without a scale
    return TrackSplitProvider(
        "sdd", f"SDD {sdd_root} ({', '.join(kept)})", lambda: list(_sdd_recordings(sdd_root, kept)), index, num_clients
    )
