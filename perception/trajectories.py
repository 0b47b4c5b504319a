"""SORT tracks in image pixels → metric world trajectories → the windows the forecasters consume.

Per track, in this order:

1. Ground point of each box: its bottom-centre (default; that point lies on the ground plane) or
   its centroid.
2. Image → world plane through an image-to-world homography (``cv2.perspectiveTransform``), read
   from an ETH/UCY ``H.txt`` or fitted from known correspondences.
3. Gaps split the track: observations more than ``max_gap_s`` apart start a new trajectory (a
   gap is never bridged); shorter gaps are filled by linear interpolation on the camera's frame
   grid. A track is interpolated only with itself, never across tracks.
4. Smoothing on that uniform camera-rate grid (Savitzky–Golay or a Rauch–Tung–Striebel
   smoother), where every detection still counts: smoothing after resampling would average
   ten times fewer samples at 25 frames/s.
5. Linear interpolation at the model's 2.5 Hz instants ``k × 0.4 s`` (time 0 = camera frame 0),
   a grid common to all tracks, so agents are co-present at the same instants.

Rows follow the ETH/UCY layout ``frame trajectory_id x y``, with ``frame = 10 k`` (ETH/UCY's
25 frames/s numbering, frame step 10), so :func:`fedvru.common.data.ethucy.windows_from_rows` cuts
them and they can be stored with :func:`fedvru.common.data.ethucy.write_ethucy_file`. Trajectories
stay on the vehicle: nothing here sends them anywhere.

Trajectory ids: ``track_id × SEGMENT_ID_STRIDE + segment_index``, where ``segment_index``
counts a track's gap-separated segments in time order (0 for an unbroken track). The mapping
is stable, needs no table and inverts with ``divmod(trajectory_id, SEGMENT_ID_STRIDE)``.

Neighbours: with ``neighbour_radius_m = None`` a window holds every agent fully present in its
20 steps (the ETH/UCY protocol). With a radius, that set is split into groups, each its own
window: agents closer than the radius at some observed step are linked, and a group is a
connected set of links. Only observed steps count, so the same groups can be formed at
prediction time. Every agent still appears in exactly one window per start frame.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Literal, NamedTuple

import cv2
import numpy as np
from scipy.signal import savgol_filter
from scipy.sparse.csgraph import connected_components

from fedvru.common.data.ethucy import windows_from_rows
from fedvru.common.data.windows import FRAME_RATE_HZ, OBS_LEN, SEQ_LEN, SceneWindow
from fedvru.perception.mot import TrackRow

GroundPoint = Literal["bottom_center", "centroid"]
Smoothing = Literal["savgol", "rts", "none"]
GROUND_POINTS: tuple[GroundPoint, ...] = ("bottom_center", "centroid")
SMOOTHINGS: tuple[Smoothing, ...] = ("savgol", "rts", "none")

ETHUCY_FRAME_STEP = 10  # ETH/UCY number 2.5 Hz instants as 25 frames/s video frames
SEGMENT_ID_STRIDE = 1000  # trajectory_id = track_id * stride + segment index
TRACK_ROW_COLUMNS = 6  # frame, track_id, left, top, width, height
MIN_HOMOGRAPHY_CONDITION = 1e-10  # smallest / largest singular value; below this H is singular
_GRID_TOLERANCE = 1e-6  # fraction of a grid step: instants this close to a sample's time are inside
_GAP_TOLERANCE_S = 1e-9  # absorbs float error in frame / fps differences
_RTS_INITIAL_SPEED_STD_MPS = 10.0  # far above walking or cycling speed: the prior does not drag the start


class HomographyError(ValueError):
    """A homography file, matrix or fit that cannot map image points to the world plane."""


class Segment(NamedTuple):
    """Uniform samples of one trajectory: ``time_s = steps / rate_hz`` of the grid it lies on."""

    steps: np.ndarray  # (M,) int64, consecutive grid indices
    xy_m: np.ndarray  # (M, 2) float64, world metres


@dataclass(frozen=True)
class TrajectoryConfig:
    """How tracks become trajectories; defaults suit pedestrians and cyclists seen at ≥ 5 frames/s."""

    camera_fps: float  # frame rate of the track rows' frame numbers
    ground_point: GroundPoint = "bottom_center"
    max_gap_s: float = 1.0  # longest interval between observations that is filled, not split
    smoothing: Smoothing = "savgol"
    savgol_window_s: float = 1.0  # Savitzky–Golay window, rounded to an odd number of frames
    savgol_order: int = 2  # keeps turns; order 1 would flatten them
    rts_measurement_std_m: float = 0.1  # ground-point noise of one detection
    rts_acceleration_psd_m2ps3: float = 0.5  # white-acceleration spectral density, m²/s³
    min_track_s: float = 1.0  # shorter segments are dropped as tracker flicker
    neighbour_radius_m: float | None = None  # None: all fully present agents are neighbours

    def __post_init__(self) -> None:
        if not np.isfinite(self.camera_fps) or self.camera_fps <= 0:
            raise ValueError(f"camera_fps must be positive and finite, got {self.camera_fps}")
        if self.ground_point not in GROUND_POINTS:
            raise ValueError(f"ground_point must be one of {GROUND_POINTS}, got {self.ground_point!r}")
        if self.smoothing not in SMOOTHINGS:
            raise ValueError(f"smoothing must be one of {SMOOTHINGS}, got {self.smoothing!r}")
        if not self.max_gap_s >= 1.0 / self.camera_fps:
            raise ValueError(
                f"max_gap_s must be at least one camera frame ({1.0 / self.camera_fps:g} s), got {self.max_gap_s}"
            )
        if self.savgol_order < 1:
            raise ValueError(f"savgol_order must be >= 1 (order 0 lags at a track's ends), got {self.savgol_order}")
        window_samples = savgol_window_samples(self.savgol_window_s, self.camera_fps)
        if self.smoothing == "savgol" and window_samples <= self.savgol_order:
            raise ValueError(
                f"savgol_window_s = {self.savgol_window_s} s spans too few frames at {self.camera_fps} frames/s "
                f"for order {self.savgol_order}"
            )
        for name in ("rts_measurement_std_m", "rts_acceleration_psd_m2ps3"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        if not self.min_track_s >= 0:
            raise ValueError(f"min_track_s must be >= 0, got {self.min_track_s}")
        if self.neighbour_radius_m is not None and not self.neighbour_radius_m > 0:
            raise ValueError(f"neighbour_radius_m must be positive or None, got {self.neighbour_radius_m}")


def _check_homography(matrix: np.ndarray, source: str) -> np.ndarray:
    array = np.asarray(matrix, dtype=np.float64)
    if array.shape != (3, 3):
        raise HomographyError(f"{source}: a homography is 3×3, got shape {array.shape}")
    if not np.isfinite(array).all():
        raise HomographyError(f"{source}: homography has NaN or infinite entries")
    singular_values = np.linalg.svd(array, compute_uv=False)
    if singular_values[-1] <= MIN_HOMOGRAPHY_CONDITION * singular_values[0]:
        raise HomographyError(f"{source}: homography is singular (singular values {singular_values.tolist()})")
    return array


def read_homography(path: str | Path) -> np.ndarray:
    """An image-to-world 3×3 homography written as 3 lines of 3 whitespace-separated numbers.

    That is the ETH/UCY ``*_H.txt`` layout; parsed line by line so a bad line is named.
    """
    file_path = Path(path)
    if not file_path.is_file():
        raise FileNotFoundError(f"homography file not found: {file_path}")
    rows: list[list[float]] = []
    for line_number, line in enumerate(file_path.read_text(encoding="utf-8").splitlines(), start=1):
        fields = line.split()
        if not fields:
            continue
        if len(fields) != 3:
            raise HomographyError(f"{file_path}:{line_number}: expected 3 numbers, got {len(fields)}: {line.strip()!r}")
        try:
            rows.append([float(field) for field in fields])
        except ValueError:
            raise HomographyError(f"{file_path}:{line_number}: non-numeric value in {line.strip()!r}") from None
    if len(rows) != 3:
        raise HomographyError(f"{file_path}: expected 3 rows of 3 numbers, got {len(rows)} rows")
    return _check_homography(np.array(rows), str(file_path))


def _points(points: np.ndarray, name: str) -> np.ndarray:
    array = np.asarray(points, dtype=np.float64)
    if array.ndim != 2 or array.shape[1] != 2:
        raise ValueError(f"{name} must have shape (N, 2), got {array.shape}")
    if not np.isfinite(array).all():
        raise ValueError(f"{name} contain NaN or infinite values")
    return array


def fit_homography(image_points_px: np.ndarray, world_points_m: np.ndarray) -> np.ndarray:
    """The image-to-world homography that best maps known ground points (≥ 4, no 3 collinear).

    Calibrates a camera from correspondences (surveyed marks, or annotated world positions):
    ``cv2.findHomography`` least squares over all points, refined on the world-plane error.
    """
    image = _points(image_points_px, "image_points_px")
    world = _points(world_points_m, "world_points_m")
    if image.shape != world.shape:
        raise ValueError(f"image and world points differ in number: {image.shape[0]} vs {world.shape[0]}")
    if image.shape[0] < 4:
        raise HomographyError(f"a homography needs at least 4 correspondences, got {image.shape[0]}")
    matrix, _ = cv2.findHomography(image, world, method=0)
    if matrix is None:
        raise HomographyError("no homography fits these points (degenerate, e.g. collinear)")
    return _check_homography(matrix, "fitted homography")


def image_to_world(points_px: np.ndarray, homography: np.ndarray) -> np.ndarray:
    """(N, 2) image pixels → (N, 2) world metres; an error for points on the horizon line."""
    points = _points(points_px, "points_px")
    matrix = _check_homography(homography, "homography")
    scale = points @ matrix[2, :2] + matrix[2, 2]
    magnitude = np.abs(points) @ np.abs(matrix[2, :2]) + abs(matrix[2, 2])
    on_horizon = np.flatnonzero(np.abs(scale) <= np.finfo(np.float64).eps * magnitude)
    if on_horizon.size:
        raise HomographyError(f"point {points[on_horizon[0]].tolist()} lies on the horizon: no world position")
    if points.shape[0] == 0:  # cv2.perspectiveTransform answers None for no points
        return points.copy()
    return cv2.perspectiveTransform(points.reshape(-1, 1, 2), matrix).reshape(-1, 2)


def _track_array(track_rows: Iterable[TrackRow] | np.ndarray) -> np.ndarray:
    rows = track_rows if isinstance(track_rows, np.ndarray) else list(track_rows)
    array = np.asarray(rows, dtype=np.float64)
    if array.size == 0:
        return array.reshape(0, TRACK_ROW_COLUMNS)
    if array.ndim != 2 or array.shape[1] != TRACK_ROW_COLUMNS:
        raise ValueError(f"track rows must have shape (N, {TRACK_ROW_COLUMNS}), got {array.shape}")
    if not np.isfinite(array).all():
        raise ValueError("track rows contain NaN or infinite values")
    if np.any(array[:, 0] != np.rint(array[:, 0])):
        raise ValueError("frames must be integers (camera frame numbers)")
    ids = array[:, 1]
    if np.any(ids != np.rint(ids)) or np.any(ids < 0):
        raise ValueError("track ids must be non-negative integers")
    if np.any(array[:, 4] <= 0) or np.any(array[:, 5] <= 0):
        raise ValueError("box width and height must be positive")
    return array


def tracks_to_world(
    track_rows: Iterable[TrackRow] | np.ndarray, homography: np.ndarray, config: TrajectoryConfig
) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """Track id → (times_s, xy_m) of its ground points, in time order; time_s = frame / camera_fps."""
    rows = _track_array(track_rows)
    centre_x_px = rows[:, 2] + 0.5 * rows[:, 4]
    ground_fraction = 1.0 if config.ground_point == "bottom_center" else 0.5
    ground_y_px = rows[:, 3] + ground_fraction * rows[:, 5]
    xy_m = image_to_world(np.column_stack((centre_x_px, ground_y_px)), homography)
    order = np.lexsort((rows[:, 0], rows[:, 1]))
    rows, xy_m = rows[order], xy_m[order]
    repeated = np.flatnonzero((np.diff(rows[:, 1]) == 0) & (np.diff(rows[:, 0]) == 0))
    if repeated.size:
        raise ValueError(f"track {rows[repeated[0], 1]:g} has two boxes in frame {rows[repeated[0], 0]:g}")
    track_ids, firsts = np.unique(rows[:, 1], return_index=True)
    bounds = np.append(firsts, rows.shape[0])
    return {
        int(track_id): (rows[first:stop, 0] / config.camera_fps, xy_m[first:stop])
        for track_id, first, stop in zip(track_ids.tolist(), bounds[:-1].tolist(), bounds[1:].tolist(), strict=True)
    }


def resample(times_s: np.ndarray, xy_m: np.ndarray, rate_hz: float, max_gap_s: float) -> list[Segment]:
    """One trajectory linearly interpolated at the instants ``k / rate_hz`` it spans.

    Observations more than ``max_gap_s`` apart end one segment and start the next, so no
    instant inside a long gap gets a position; a segment spanning no instant is left out.
    Times must increase strictly.
    """
    times = np.asarray(times_s, dtype=np.float64)
    positions = np.asarray(xy_m, dtype=np.float64)
    if times.ndim != 1 or positions.shape != (times.size, 2):
        raise ValueError(f"times_s (N,) and xy_m (N, 2) disagree: {times.shape} vs {positions.shape}")
    intervals = np.diff(times)
    if np.any(intervals <= 0):
        raise ValueError("times_s must increase strictly")
    if times.size == 0:
        return []
    breaks = np.flatnonzero(intervals > max_gap_s + _GAP_TOLERANCE_S) + 1
    segments = []
    for part_times, part_xy in zip(np.split(times, breaks), np.split(positions, breaks), strict=True):
        first_step = int(np.ceil(part_times[0] * rate_hz - _GRID_TOLERANCE))
        last_step = int(np.floor(part_times[-1] * rate_hz + _GRID_TOLERANCE))
        if last_step < first_step:
            continue
        steps = np.arange(first_step, last_step + 1, dtype=np.int64)
        grid_times = steps / rate_hz
        xy = np.column_stack([np.interp(grid_times, part_times, part_xy[:, axis]) for axis in range(2)])
        segments.append(Segment(steps, xy))
    return segments


def savgol_window_samples(window_s: float, rate_hz: float) -> int:
    """A window of ``window_s`` seconds as the odd number of samples Savitzky–Golay needs."""
    return int(round(window_s * rate_hz)) | 1


def _savitzky_golay(xy_m: np.ndarray, window_samples: int, order: int) -> np.ndarray:
    """Savitzky–Golay: a local polynomial fit, exact on motion of degree ≤ ``order`` (no lag).

    A segment shorter than the window uses the longest odd window it holds; with ``order + 1``
    samples or fewer the polynomial passes through them, so they are returned as they are.
    """
    window = min(window_samples, xy_m.shape[0] - (1 - xy_m.shape[0] % 2))
    if window <= order:
        return xy_m
    return savgol_filter(xy_m, window, order, axis=0, mode="interp")


def _rauch_tung_striebel(xy_m: np.ndarray, dt_s: float, measurement_std_m: float, psd_m2ps3: float) -> np.ndarray:
    """Rauch–Tung–Striebel smoothing under constant velocity with white acceleration noise.

    Both axes share one 2×2 covariance (same model and noise), so the state is [position,
    velocity] × [x, y]. The filter starts at the first measurement with an uninformative velocity.
    """
    transition = np.array([[1.0, dt_s], [0.0, 1.0]])
    process = psd_m2ps3 * np.array([[dt_s**3 / 3.0, dt_s**2 / 2.0], [dt_s**2 / 2.0, dt_s]])
    variance_m2 = measurement_std_m**2
    count = xy_m.shape[0]
    filtered = np.empty((count, 2, 2))
    filtered_cov = np.empty((count, 2, 2))
    predicted = np.empty((count, 2, 2))
    predicted_cov = np.empty((count, 2, 2))
    filtered[0] = np.stack((xy_m[0], np.zeros(2)))
    filtered_cov[0] = np.diag([variance_m2, _RTS_INITIAL_SPEED_STD_MPS**2])
    for k in range(1, count):
        predicted[k] = transition @ filtered[k - 1]
        predicted_cov[k] = transition @ filtered_cov[k - 1] @ transition.T + process
        gain = predicted_cov[k, :, 0] / (predicted_cov[k, 0, 0] + variance_m2)
        filtered[k] = predicted[k] + np.outer(gain, xy_m[k] - predicted[k, 0])
        filtered_cov[k] = predicted_cov[k] - np.outer(gain, predicted_cov[k, 0])
    smoothed = filtered.copy()
    for k in range(count - 2, -1, -1):
        gain = filtered_cov[k] @ transition.T @ np.linalg.inv(predicted_cov[k + 1])
        smoothed[k] = filtered[k] + gain @ (smoothed[k + 1] - predicted[k + 1])
    return smoothed[:, 0]


def smooth(xy_m: np.ndarray, rate_hz: float, config: TrajectoryConfig) -> np.ndarray:
    """Uniform samples at ``rate_hz`` smoothed as ``config.smoothing`` says (a new array)."""
    positions = np.array(xy_m, dtype=np.float64)
    if config.smoothing == "savgol":
        return _savitzky_golay(positions, savgol_window_samples(config.savgol_window_s, rate_hz), config.savgol_order)
    if config.smoothing == "rts":
        return _rauch_tung_striebel(
            positions, 1.0 / rate_hz, config.rts_measurement_std_m, config.rts_acceleration_psd_m2ps3
        )
    return positions


def _model_segments(
    track_rows: Iterable[TrackRow] | np.ndarray, homography: np.ndarray, config: TrajectoryConfig
) -> Iterator[tuple[int, Segment]]:
    """(trajectory id, its 2.5 Hz segment): split and filled at the camera rate, smoothed, resampled."""
    for track_id, (times_s, xy_m) in tracks_to_world(track_rows, homography, config).items():
        for segment_index, segment in enumerate(resample(times_s, xy_m, config.camera_fps, config.max_gap_s)):
            if (segment.steps[-1] - segment.steps[0]) / config.camera_fps < config.min_track_s:
                continue
            if segment_index >= SEGMENT_ID_STRIDE:
                raise ValueError(f"track {track_id} breaks into more than {SEGMENT_ID_STRIDE} segments")
            smoothed = smooth(segment.xy_m, config.camera_fps, config)
            # one gap-free segment in, so at most one out (none if it spans no 2.5 Hz instant)
            for model_segment in resample(segment.steps / config.camera_fps, smoothed, FRAME_RATE_HZ, np.inf):
                yield track_id * SEGMENT_ID_STRIDE + segment_index, model_segment


def build_trajectory_rows(
    track_rows: Iterable[TrackRow] | np.ndarray, homography: np.ndarray, config: TrajectoryConfig
) -> np.ndarray:
    """ETH/UCY rows ``frame trajectory_id x y`` at 2.5 Hz (frame = 10 × grid index), sorted by frame then id."""
    blocks = [
        np.column_stack((segment.steps * ETHUCY_FRAME_STEP, np.full(segment.steps.size, trajectory_id), segment.xy_m))
        for trajectory_id, segment in _model_segments(track_rows, homography, config)
    ]
    rows = np.concatenate([np.empty((0, 4)), *blocks]).astype(np.float64)
    return rows[np.lexsort((rows[:, 1], rows[:, 0]))]


def _neighbour_groups(window: SceneWindow, radius_m: float) -> list[SceneWindow]:
    """The window split into groups linked by observed-step distances below ``radius_m``."""
    observed = window.positions_m[:, :OBS_LEN].astype(np.float64)
    closest_m = np.linalg.norm(observed[:, None] - observed[None, :], axis=-1).min(axis=-1)
    num_groups, group_of_agent = connected_components(closest_m < radius_m, directed=False)
    members = [np.flatnonzero(group_of_agent == group) for group in range(num_groups)]
    return [replace(window, agent_ids=window.agent_ids[m], positions_m=window.positions_m[m]) for m in members]


def trajectory_windows(
    track_rows: Iterable[TrackRow] | np.ndarray, homography: np.ndarray, config: TrajectoryConfig, scene: str
) -> list[SceneWindow]:
    """The 8 + 12 step windows of a tracked scene, grouped by ``config.neighbour_radius_m``."""
    rows = build_trajectory_rows(track_rows, homography, config)
    # Only trajectories long enough for a window are cut, so the inferred frame step is always 10.
    ids, counts = np.unique(rows[:, 1], return_counts=True)
    windows = windows_from_rows(rows[np.isin(rows[:, 1], ids[counts >= SEQ_LEN])], scene)
    if config.neighbour_radius_m is None:
        return windows
    return [group for window in windows for group in _neighbour_groups(window, config.neighbour_radius_m)]
