"""SORT: Simple Online and Realtime Tracking (Bewley et al., ICIP 2016).

Each track is a constant-velocity Kalman filter over [u, v, s, r, u̇, v̇, ṡ] (box centre,
area, aspect ratio; the aspect has no velocity), associated to detections frame by frame by
IoU. Model, noise and track-management rules are exactly those of the paper's reference
implementation, so its published outputs on MOT15 are reproduced to the last digit; only the
parameters (max_age, min_hits, iou_threshold) are configurable, because trajectory building
wants more coasting than the paper's max_age = 1.

The reference keeps one filterpy ``KalmanFilter`` per track; here the same equations (predict;
update with the Joseph-form covariance) run on all tracks at once as stacked NumPy arrays,
which is what makes the tracker several times faster than the reference. The tests check the
bank against filterpy step by step.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment

STATE_DIM = 7
MEASUREMENT_DIM = 4
_NO_INDICES = np.empty(0, dtype=np.int64)
_DIAGONAL = np.arange(STATE_DIM)
_OBSERVED = np.arange(MEASUREMENT_DIM)


@dataclass(frozen=True)
class SortConfig:
    """Track management parameters; the defaults are the paper's."""

    max_age: int = 1  # frames a track may go unmatched before it is deleted
    min_hits: int = 3  # consecutive matches before a track is reported
    iou_threshold: float = 0.3  # a matched pair below this IoU is split

    def __post_init__(self) -> None:
        if self.max_age < 0:
            raise ValueError(f"max_age must be >= 0, got {self.max_age}")
        if self.min_hits < 0:
            raise ValueError(f"min_hits must be >= 0, got {self.min_hits}")
        if not 0.0 <= self.iou_threshold <= 1.0:
            raise ValueError(f"iou_threshold must lie in [0, 1], got {self.iou_threshold}")


@dataclass(frozen=True)
class SortFrame:
    """What one frame reports: a row per track, with the detection that updated it.

    ``detection_indices`` index the detections passed to that frame's update, so callers
    can carry per-detection data (class labels, scores) along each track.
    """

    boxes: np.ndarray  # (M, 4) float: Kalman posterior x1, y1, x2, y2
    track_ids: np.ndarray  # (M,) int64, from 1
    detection_indices: np.ndarray  # (M,) int64

    def as_array(self) -> np.ndarray:
        """The reference implementation's (M, 5) [x1, y1, x2, y2, track_id] layout."""
        return np.column_stack((self.boxes, self.track_ids.astype(float))).reshape(-1, 5)


def boxes_to_measurements(boxes: np.ndarray) -> np.ndarray:
    """(N, 4) [x1, y1, x2, y2] → (N, 4) z = [u, v, s, r]."""
    width = boxes[:, 2] - boxes[:, 0]
    height = boxes[:, 3] - boxes[:, 1]
    measurements = np.empty((len(boxes), MEASUREMENT_DIM))
    measurements[:, 0] = boxes[:, 0] + width / 2.0
    measurements[:, 1] = boxes[:, 1] + height / 2.0
    measurements[:, 2] = width * height
    measurements[:, 3] = width / height
    return measurements


def states_to_boxes(states: np.ndarray) -> np.ndarray:
    """(N, >=4) states [u, v, s, r, ...] → (N, 4) [x1, y1, x2, y2]; NaN rows where s·r <= 0."""
    area_times_aspect = states[:, 2] * states[:, 3]
    if (area_times_aspect > 0.0).all():
        return _corners(states, area_times_aspect)
    with np.errstate(invalid="ignore", divide="ignore"):  # a diverged filter, which the tracker drops
        return _corners(states, area_times_aspect)


def _corners(states: np.ndarray, area_times_aspect: np.ndarray) -> np.ndarray:
    width = np.sqrt(area_times_aspect)
    height = states[:, 2] / width
    boxes = np.empty((len(states), 4))
    boxes[:, 0] = states[:, 0] - width / 2.0
    boxes[:, 1] = states[:, 1] - height / 2.0
    boxes[:, 2] = states[:, 0] + width / 2.0
    boxes[:, 3] = states[:, 1] + height / 2.0
    return boxes


def _paper_noise() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Initial covariance P₀, process noise Q and measurement noise R of the paper's filter.

    Built the way the reference builds them from identities (same float operations, so the
    same bits): R[2:, 2:] ×10 (area and aspect are noisier than the centre); P[4:, 4:] ×1000
    then P ×10 (unobserved velocities are very uncertain); Q[6, 6] ×0.01 then Q[4:, 4:] ×0.01.
    """
    measurement_noise = np.eye(MEASUREMENT_DIM)
    measurement_noise[2:, 2:] *= 10.0
    initial_covariance = np.eye(STATE_DIM)
    initial_covariance[4:, 4:] *= 1000.0
    initial_covariance *= 10.0
    process_noise = np.eye(STATE_DIM)
    process_noise[6, 6] *= 0.01
    process_noise[4:, 4:] *= 0.01
    return initial_covariance, process_noise, measurement_noise


class BoxKalmanBank:
    """The paper's constant-velocity box filters of all live tracks, stacked.

    Row i of ``x`` (N, 7) and ``P`` (N, 7, 7) is track i's state and covariance. The transition
    F = I + (u, v, s ← u̇, v̇, ṡ), the measurement H = [I₄ 0] and the diagonal R are applied by
    indexing and scaling, which gives exactly the sums a dense F @ P @ Fᵀ, H @ x or K @ R would.
    F, Q, R and P₀ never couple the four observed components with each other (P stays block
    diagonal over {u, u̇}, {v, v̇}, {s, ṡ}, {r}), so the innovation covariance S = H P Hᵀ + R is
    diagonal and S⁻¹ is the reciprocal of its diagonal: the value a general inverse returns.
    """

    INITIAL_COVARIANCE, PROCESS_NOISE, MEASUREMENT_NOISE = _paper_noise()
    _MEASUREMENT_VARIANCES = np.diag(MEASUREMENT_NOISE)

    def __init__(self) -> None:
        self.x = np.empty((0, STATE_DIM))
        self.P = np.empty((0, STATE_DIM, STATE_DIM))

    def __len__(self) -> int:
        return len(self.x)

    def add(self, boxes: np.ndarray) -> None:
        """Start a filter at each (N, 4) box, with zero velocity."""
        if len(boxes) == 0:
            return
        states = np.zeros((len(boxes), STATE_DIM))
        states[:, :MEASUREMENT_DIM] = boxes_to_measurements(boxes)
        self.x = np.concatenate((self.x, states))
        self.P = np.concatenate((self.P, np.tile(self.INITIAL_COVARIANCE, (len(boxes), 1, 1))))

    def keep(self, mask: np.ndarray) -> None:
        """Drop the filters whose ``mask`` entry is False."""
        self.x = self.x[mask]
        self.P = self.P[mask]

    def predict(self) -> None:
        """x ← F x, P ← F P Fᵀ + Q, after zeroing an area velocity that would make the area <= 0."""
        self.x[self.x[:, 2] + self.x[:, 6] <= 0.0, 6] = 0.0
        self.x[:, :3] += self.x[:, 4:]
        self.P[:, :3, :] += self.P[:, 4:, :]  # F P
        self.P[:, :, :3] += self.P[:, :, 4:]  # (F P) Fᵀ
        self.P += self.PROCESS_NOISE

    def predict_boxes(self) -> tuple[np.ndarray, np.ndarray]:
        """``predict``, then the (N, 4) predicted boxes and which are finite (a diverged filter's are NaN: drop it)."""
        self.predict()
        boxes = states_to_boxes(self.x)
        return boxes, np.isfinite(boxes).all(axis=1)

    def update(self, rows: np.ndarray, boxes: np.ndarray) -> None:
        """Kalman update of filters ``rows`` with measurements of the (len(rows), 4) ``boxes``."""
        if len(rows) == 0:
            return
        x, covariance = self.x[rows], self.P[rows]
        residual = boxes_to_measurements(boxes) - x[:, :MEASUREMENT_DIM]
        cross = covariance[:, :, :MEASUREMENT_DIM]  # P Hᵀ
        innovation_variances = covariance[:, _OBSERVED, _OBSERVED] + self._MEASUREMENT_VARIANCES  # diag(H P Hᵀ + R)
        gain = cross * (1.0 / innovation_variances)[:, None, :]  # P Hᵀ S⁻¹
        self.x[rows] = x + (gain @ residual[:, :, None])[:, :, 0]
        i_minus_kh = np.zeros((len(rows), STATE_DIM, STATE_DIM))  # I − K H, H = [I₄ 0]
        i_minus_kh[:, :, :MEASUREMENT_DIM] = -gain
        i_minus_kh[:, _DIAGONAL, _DIAGONAL] += 1.0
        self.P[rows] = (i_minus_kh @ covariance @ i_minus_kh.transpose(0, 2, 1)
                        + (gain * self._MEASUREMENT_VARIANCES) @ gain.transpose(0, 2, 1))


def iou_matrix(boxes_a: np.ndarray, boxes_b: np.ndarray) -> np.ndarray:
    """(N, M) IoU of [x1, y1, x2, y2] boxes, continuous coordinates (no +1 pixel terms)."""
    a = boxes_a[:, :4].T[:, :, None]  # (4, N, 1)
    b = boxes_b[:, :4].T[:, None, :]  # (4, 1, M)
    inter_w = np.minimum(a[2], b[2]) - np.maximum(a[0], b[0])
    inter_h = np.minimum(a[3], b[3]) - np.maximum(a[1], b[1])
    inter = np.maximum(inter_w, 0.0) * np.maximum(inter_h, 0.0)
    area_a = (a[2] - a[0]) * (a[3] - a[1])
    area_b = (b[2] - b[0]) * (b[3] - b[1])
    return inter / (area_a + area_b - inter)


def associate(
    detections: np.ndarray, predictions: np.ndarray, iou_threshold: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Match detections to predicted track boxes by IoU.

    Returns (matched detections, their tracks, lone detections) as int arrays. When every row
    and column has at most one IoU above the threshold the assignment is unambiguous and taken
    directly; otherwise Hungarian on −IoU. Pairs below the threshold are split. The order of
    the lone detections (unpaired ones ascending, then split ones) is the reference's, and it
    decides which new track gets which id.
    """
    if len(predictions) == 0 or len(detections) == 0:
        return _NO_INDICES, _NO_INDICES, np.arange(len(detections))
    iou = iou_matrix(detections, predictions)
    above = iou > iou_threshold
    if above.sum(axis=1).max() <= 1 and above.sum(axis=0).max() <= 1:
        rows, cols = np.nonzero(above)
    else:
        rows, cols = linear_sum_assignment(-iou)
    unpaired = np.ones(len(detections), dtype=bool)
    unpaired[rows] = False
    kept = iou[rows, cols] >= iou_threshold
    lone = np.concatenate((np.flatnonzero(unpaired), rows[~kept]))
    return rows[kept], cols[kept], lone


def validate_detections(detections: np.ndarray) -> np.ndarray:
    """The boxes of an (N, 4) or (N, 5) detection array as float (N, 4), or ValueError."""
    array = np.asarray(detections, dtype=float)
    if array.ndim != 2 or array.shape[1] not in (4, 5):
        raise ValueError(f"detections must have shape (N, 5) or (N, 4), got {array.shape}")
    if not np.isfinite(array).all():
        raise ValueError("detections contain NaN or infinite values")
    boxes = array[:, :4]
    degenerate = np.flatnonzero((boxes[:, 2] <= boxes[:, 0]) | (boxes[:, 3] <= boxes[:, 1]))
    if degenerate.size:
        raise ValueError(f"detection {int(degenerate[0])} has x2 <= x1 or y2 <= y1: {boxes[degenerate[0]].tolist()}")
    return boxes


class SortTracker:
    """Online multi-object tracker; call ``update`` once per frame, empty frames included.

    Tracks are rows of parallel arrays (filter bank, ids, counters), oldest first, as the
    reference orders its tracker list.
    """

    def __init__(self, config: SortConfig = SortConfig()) -> None:
        self.config = config
        self.frame_count = 0
        self.filters = BoxKalmanBank()
        self.track_ids = np.empty(0, dtype=np.int64)
        self.hit_streaks = np.empty(0, dtype=np.int64)
        self.frames_since_update = np.empty(0, dtype=np.int64)
        self.detection_indices = np.empty(0, dtype=np.int64)  # the detection that last updated each track
        self._next_id = 1

    def update(self, detections: np.ndarray) -> np.ndarray:
        """(N, 5) [x1, y1, x2, y2, score] or (N, 4) → (M, 5) [x1, y1, x2, y2, track_id]."""
        return self.step(detections).as_array()

    def step(self, detections: np.ndarray) -> SortFrame:
        """One frame of SORT, reporting which detection each reported track took."""
        boxes = validate_detections(detections)
        self.frame_count += 1
        predicted, finite = self.filters.predict_boxes()
        self.hit_streaks[self.frames_since_update > 0] = 0
        self.frames_since_update += 1
        if not finite.all():
            self._keep(finite)
            predicted = predicted[finite]

        matched_detections, matched_tracks, lone_detections = associate(boxes, predicted, self.config.iou_threshold)
        self.filters.update(matched_tracks, boxes[matched_detections])
        self.detection_indices[matched_tracks] = matched_detections
        self.frames_since_update[matched_tracks] = 0
        self.hit_streaks[matched_tracks] += 1
        self._start_tracks(boxes, lone_detections)

        early = self.frame_count <= self.config.min_hits
        reported = (self.frames_since_update == 0) & (early | (self.hit_streaks >= self.config.min_hits))
        rows = np.flatnonzero(reported)[::-1]  # newest first, the order the reference writes
        frame = SortFrame(
            boxes=states_to_boxes(self.filters.x[rows]),
            track_ids=self.track_ids[rows],
            detection_indices=self.detection_indices[rows],
        )
        alive = self.frames_since_update <= self.config.max_age
        if not alive.all():
            self._keep(alive)
        return frame

    def _start_tracks(self, boxes: np.ndarray, detections: np.ndarray) -> None:
        count = len(detections)
        if count == 0:
            return
        self.filters.add(boxes[detections])
        self.track_ids = np.concatenate((self.track_ids, np.arange(self._next_id, self._next_id + count)))
        self._next_id += count
        self.hit_streaks = np.concatenate((self.hit_streaks, np.zeros(count, dtype=np.int64)))
        self.frames_since_update = np.concatenate((self.frames_since_update, np.zeros(count, dtype=np.int64)))
        self.detection_indices = np.concatenate((self.detection_indices, detections))

    def _keep(self, mask: np.ndarray) -> None:
        self.filters.keep(mask)
        self.track_ids = self.track_ids[mask]
        self.hit_streaks = self.hit_streaks[mask]
        self.frames_since_update = self.frames_since_update[mask]
        self.detection_indices = self.detection_indices[mask]
