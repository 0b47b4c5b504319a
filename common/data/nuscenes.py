"""nuScenes pedestrians and cyclists as trajectory windows, read through the official devkit.

The devkit (``nuscenes-devkit``) is an optional extra, imported only when a data root is loaded.
Install it with ``pip install "fedvru[nuscenes]"`` and then ``pip install --no-deps
nuscenes-devkit==1.2.0``: its metadata pins ``numpy<2`` (and Shapely, pycocotools, …), which
would downgrade numpy under torch and opencv-python-headless, while the table API needs only what
the extra brings. (Devkit 1.1.x required the GUI ``opencv-python``; 1.2.0 asks for the headless one.)

Conversion:

- Every scene's sample chain (keyframes at about 2 Hz) gives the times; each kept annotation's
  ``translation`` x, y (box centre, global map frame, metres) the position.
- Kept: ``human.pedestrian.*`` as "pedestrian", and ``vehicle.bicycle`` annotations with the
  attribute ``cycle.with_rider`` as "cyclist" (nuScenes boxes the rider with the bicycle; parked
  bicycles carry ``cycle.without_rider``). The rider test is per annotation, so a dismount ends
  the cyclist's track.
- The model runs at ``FRAME_RATE_HZ`` = 2.5 Hz, so each track is interpolated linearly in time
  onto a 0.4 s grid counted from the scene's first sample, only between consecutive samples where
  the agent is annotated: a gap (a missed sample) splits the track, and each part gets its own
  agent id, so no window bridges it. Frame numbers (``start_frame``) count 0.4 s grid steps.
- Each scene is one recording (about 20 s); its ``log``'s ``location`` (boston-seaport,
  singapore-onenorth, ...) says which city it is from. A vehicle's share (:func:`nuscenes_shard`)
  is split by track: a scene's last fifth (4 s) is shorter than one window.
- Horizon: ``OBS_LEN`` + ``PRED_LEN`` = 8 + 12 steps at 2.5 Hz, i.e. 3.2 s observed and 4.8 s
  predicted (a window spans 7.6 s). This is not the nuScenes prediction challenge's 2 s / 6 s at
  2 Hz, so its leaderboard figures are not comparable.
"""

from __future__ import annotations

from collections.abc import Collection
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from fedvru.common.data.datasets import LabelledRows, TrackSplitProvider
from fedvru.common.data.windows import FRAME_RATE_HZ, OBS_LEN, PRED_LEN, SceneWindow

if TYPE_CHECKING:
    from nuscenes.nuscenes import NuScenes

GRID_STEP_S = 1.0 / FRAME_RATE_HZ
OBS_HORIZON_S = OBS_LEN * GRID_STEP_S
PRED_HORIZON_S = PRED_LEN * GRID_STEP_S
PEDESTRIAN_CATEGORY = "human.pedestrian"
BICYCLE_CATEGORY = "vehicle.bicycle"
RIDER_ATTRIBUTE = "cycle.with_rider"
CATEGORY_LABELS = {PEDESTRIAN_CATEGORY: "pedestrian", BICYCLE_CATEGORY: "cyclist"}
DEFAULT_CATEGORIES = tuple(CATEGORY_LABELS)
INSTALL_HINT = (
    "nuScenes loading needs the optional nuscenes-devkit: "
    'pip install "fedvru[nuscenes]" && pip install --no-deps nuscenes-devkit==1.2.0 '
    "(without its dependencies: they pin numpy<2; the extra installs the ones the tables need)"
)
_MICROSECONDS_PER_S = 1e6
_GRID_TOLERANCE_S = 1e-6


def vru_categories(with_cyclists: bool) -> tuple[str, ...]:
    """The categories of pedestrians, and of ridden bicycles if asked."""
    return (PEDESTRIAN_CATEGORY, BICYCLE_CATEGORY) if with_cyclists else (PEDESTRIAN_CATEGORY,)


def _open_devkit(dataroot: Path, version: str) -> NuScenes:
    """The devkit's database, imported here so that fedvru works without the extra."""
    try:
        from nuscenes.nuscenes import NuScenes
    except ImportError as error:
        raise ImportError(INSTALL_HINT) from error
    if not (dataroot / version).is_dir():
        raise FileNotFoundError(f"nuScenes tables not found: {dataroot / version} (dataroot/version)")
    return NuScenes(version=version, dataroot=str(dataroot), verbose=False)


def _check_categories(categories: Collection[str]) -> None:
    unknown = sorted(set(categories) - set(CATEGORY_LABELS))
    if unknown or not categories:
        raise ValueError(f"unsupported nuScenes categories {unknown}; choose from {list(CATEGORY_LABELS)}")


def _label(nusc: NuScenes, annotation: dict[str, Any], categories: Collection[str]) -> str | None:
    """The annotation's agent class, or ``None`` if it is not a kept VRU (e.g. a parked bicycle)."""
    name = annotation["category_name"]
    category = next((kept for kept in categories if name == kept or name.startswith(kept + ".")), None)
    if category is None:
        return None
    if category == BICYCLE_CATEGORY:
        attributes = {nusc.get("attribute", token)["name"] for token in annotation["attribute_tokens"]}
        if RIDER_ATTRIBUTE not in attributes:
            return None
    return CATEGORY_LABELS[category]


def _grid_rows(agent_id: int, times_s: np.ndarray, xy_m: np.ndarray) -> np.ndarray:
    """``frame id x y`` rows of one gap-free run, linearly interpolated at the grid times it spans."""
    first = int(np.ceil(times_s[0] / GRID_STEP_S - _GRID_TOLERANCE_S))
    last = int(np.floor(times_s[-1] / GRID_STEP_S + _GRID_TOLERANCE_S))
    grid = np.arange(first, last + 1, dtype=np.float64)
    grid_times_s = grid * GRID_STEP_S
    return np.column_stack(
        (
            grid,
            np.full_like(grid, agent_id),
            np.interp(grid_times_s, times_s, xy_m[:, 0]),
            np.interp(grid_times_s, times_s, xy_m[:, 1]),
        )
    )


def scene_rows(
    nusc: NuScenes, scene: dict[str, Any], categories: Collection[str] = DEFAULT_CATEGORIES
) -> tuple[np.ndarray, dict[int, str]]:
    """One scene's VRU tracks on the 2.5 Hz grid as ETH/UCY-style rows, and each agent id's class."""
    _check_categories(categories)
    times_s: list[float] = []
    observations: dict[str, list[tuple[int, float, float]]] = {}  # instance -> (sample index, x, y)
    labels: dict[str, str] = {}
    token = scene["first_sample_token"]
    while token:
        sample = nusc.get("sample", token)
        times_s.append(sample["timestamp"] / _MICROSECONDS_PER_S)
        for annotation_token in sample["anns"]:
            annotation = nusc.get("sample_annotation", annotation_token)
            label = _label(nusc, annotation, categories)
            if label is not None:
                x_m, y_m = annotation["translation"][:2]
                observations.setdefault(annotation["instance_token"], []).append((len(times_s) - 1, x_m, y_m))
                labels[annotation["instance_token"]] = label
        token = sample["next"]
    sample_times_s = np.asarray(times_s) - times_s[0]
    if np.any(np.diff(sample_times_s) <= 0):
        raise ValueError(f"nuScenes scene {scene['name']!r}: sample timestamps do not increase")
    parts: list[np.ndarray] = [np.empty((0, 4))]
    labels_by_id: dict[int, str] = {}
    for instance, track in observations.items():
        track_array = np.asarray(track, dtype=np.float64)  # in sample order
        indices = track_array[:, 0].astype(np.int64)
        for run in np.split(np.arange(indices.size), np.flatnonzero(np.diff(indices) != 1) + 1):
            agent_id = len(labels_by_id)
            labels_by_id[agent_id] = labels[instance]
            parts.append(_grid_rows(agent_id, sample_times_s[indices[run]], track_array[run, 1:]))
    return np.concatenate(parts), labels_by_id


@dataclass(frozen=True)
class NuScenesScene:
    """One scene's VRU tracks as a labelled recording (named by the scene) and the city it is from."""

    location: str
    recording: LabelledRows


def read_nuscenes(
    dataroot: str | Path, version: str = "v1.0-mini", categories: Collection[str] = DEFAULT_CATEGORIES
) -> list[NuScenesScene]:
    """Every scene of ``<dataroot>/<version>`` on the 2.5 Hz grid, in the table's order."""
    _check_categories(categories)
    nusc = _open_devkit(Path(dataroot), version)
    scenes = []
    for scene in nusc.scene:
        rows, labels_by_id = scene_rows(nusc, scene, categories)
        location = nusc.get("log", scene["log_token"])["location"]
        scenes.append(NuScenesScene(location, LabelledRows(scene["name"], rows, labels_by_id)))
    return scenes


def load_nuscenes(
    dataroot: str | Path, version: str = "v1.0-mini", categories: Collection[str] = DEFAULT_CATEGORIES
) -> list[SceneWindow]:
    """Labelled 2.5 Hz windows of every scene of ``<dataroot>/<version>``, scene = its name."""
    return [window for scene in read_nuscenes(dataroot, version, categories) for window in scene.recording.windows()]


def split_tables_path(tables: str | Path) -> tuple[Path, str]:
    """``(dataroot, version)`` of a tables folder ``<dataroot>/<version>`` such as ``/data/nuscenes/v1.0-mini``."""
    path = Path(tables)
    if not path.is_dir():
        raise FileNotFoundError(f"nuScenes tables folder not found: {path} (give <dataroot>/<version>)")
    return path.parent, path.name


@lru_cache(maxsize=4)
def _scene_recordings(tables: Path, categories: tuple[str, ...]) -> tuple[LabelledRows, ...]:
    """The recordings of a tables folder, read once per process: an in-memory fleet's vehicles share them."""
    dataroot, version = split_tables_path(tables)
    return tuple(scene.recording for scene in read_nuscenes(dataroot, version, categories))


def nuscenes_shard(
    tables: str | Path, index: int, num_clients: int, categories: Collection[str] = DEFAULT_CATEGORIES
) -> TrackSplitProvider:
    """Client ``index`` of a fleet sharing a nuScenes tables folder: whole scenes round-robin, split by track."""
    _check_categories(categories)
    path = Path(tables)
    split_tables_path(path)
    kept = tuple(sorted(categories))
    return TrackSplitProvider(
        "nuscenes", f"nuScenes {path}", lambda: list(_scene_recordings(path, kept)), index, num_clients
    )
