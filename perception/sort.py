"""SORT: Simple Online and Realtime Tracking (Bewley et al., ICIP 2016).

Each track is a constant-velocity Kalman filter over [u, v, s, r, u̇, v̇, ṡ] (box centre,
area, aspect ratio; the aspect has no velocity), associated to detections frame by frame by
IoU. Model, noise and track-management rules are exactly those of the paper's reference
implementation, so its published outputs on MOT15 are reproduced to the last digit; only the
parameters (max_age, min_hits, iou_threshold) are configurable, because trajectory building
wants more coasting than the paper's max_age = 1.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from filterpy.kalman import KalmanFilter
from scipy.optimize import linear_sum_assignment

STATE_DIM = 7
MEASUREMENT_DIM = 4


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


def box_to_measurement(box: np.ndarray) -> np.ndarray:
    """[x1, y1, x2, y2] → z = [u, v, s, r] as a (4, 1) column."""
    width = box[2] - box[0]
    height = box[3] - box[1]
    return np.array([[box[0] + width / 2.0], [box[1] + height / 2.0], [width * height], [width / height]])


def state_to_box(state: np.ndarray) -> np.ndarray:
    """A state's first four entries [u, v, s, r] → [x1, y1, x2, y2]; non-finite where s·r <= 0."""
    u, v, s, r = state[:4, 0]
    with np.errstate(invalid="ignore", divide="ignore"):
        width = np.sqrt(s * r)
        height = s / width
    return np.array([u - width / 2.0, v - height / 2.0, u + width / 2.0, v + height / 2.0])


def box_kalman_filter(box: np.ndarray) -> KalmanFilter:
    """The paper's constant-velocity filter, started at a detection with zero velocity.

    Starting from identities: R[2:, 2:] ×10 (area and aspect are noisier than the centre);
    P[4:, 4:] ×1000 then P ×10 (unobserved velocities are very uncertain); Q[6, 6] ×0.01 then
    Q[4:, 4:] ×0.01.
    """
    kf = KalmanFilter(dim_x=STATE_DIM, dim_z=MEASUREMENT_DIM)
    kf.F = np.eye(STATE_DIM)
    kf.F[0, 4] = kf.F[1, 5] = kf.F[2, 6] = 1.0
    kf.H = np.eye(MEASUREMENT_DIM, STATE_DIM)
    kf.R[2:, 2:] *= 10.0
    kf.P[4:, 4:] *= 1000.0
    kf.P *= 10.0
    kf.Q[6, 6] *= 0.01
    kf.Q[4:, 4:] *= 0.01
    kf.x[:4] = box_to_measurement(box)
    return kf


def iou_matrix(boxes_a: np.ndarray, boxes_b: np.ndarray) -> np.ndarray:
    """(N, M) IoU of [x1, y1, x2, y2] boxes, continuous coordinates (no +1 pixel terms)."""
    a = boxes_a[:, None, :4]
    b = boxes_b[None, :, :4]
    inter_w = np.maximum(0.0, np.minimum(a[..., 2], b[..., 2]) - np.maximum(a[..., 0], b[..., 0]))
    inter_h = np.maximum(0.0, np.minimum(a[..., 3], b[..., 3]) - np.maximum(a[..., 1], b[..., 1]))
    inter = inter_w * inter_h
    area_a = (a[..., 2] - a[..., 0]) * (a[..., 3] - a[..., 1])
    area_b = (b[..., 2] - b[..., 0]) * (b[..., 3] - b[..., 1])
    return inter / (area_a + area_b - inter)


def associate(
    detections: np.ndarray, predictions: np.ndarray, iou_threshold: float
) -> tuple[list[tuple[int, int]], list[int]]:
    """Match detections to predicted track boxes by IoU: (detection, track) pairs, unmatched detections.

    When every row and column has at most one IoU above the threshold the assignment is
    unambiguous and taken directly; otherwise Hungarian on −IoU. Pairs below the threshold
    are split. The order of the lone detections (unpaired ones ascending, then split ones) is
    the reference's, and it decides which new track gets which id.
    """
    if len(predictions) == 0 or len(detections) == 0:
        return [], list(range(len(detections)))
    iou = iou_matrix(detections, predictions)
    above = iou > iou_threshold
    if above.sum(axis=1).max() <= 1 and above.sum(axis=0).max() <= 1:
        rows, cols = np.nonzero(above)
    else:
        rows, cols = linear_sum_assignment(-iou)
    paired = set(rows.tolist())
    lone_detections = [d for d in range(len(detections)) if d not in paired]
    pairs = []
    for d, t in zip(rows.tolist(), cols.tolist()):
        if iou[d, t] < iou_threshold:
            lone_detections.append(d)
        else:
            pairs.append((d, t))
    return pairs, lone_detections


class BoxTrack:
    """One track: its Kalman filter and the counters SORT's rules read."""

    def __init__(self, box: np.ndarray, track_id: int, detection_index: int) -> None:
        self.kf = box_kalman_filter(box)
        self.track_id = track_id
        self.detection_index = detection_index  # the detection that last updated it
        self.hit_streak = 0
        self.time_since_update = 0

    def predict(self) -> np.ndarray:
        """Advance one frame; a track that missed the previous frame loses its streak."""
        if self.kf.x[2, 0] + self.kf.x[6, 0] <= 0.0:  # keep the predicted area positive
            self.kf.x[6, 0] = 0.0
        self.kf.predict()
        if self.time_since_update > 0:
            self.hit_streak = 0
        self.time_since_update += 1
        return state_to_box(self.kf.x)

    def update(self, box: np.ndarray, detection_index: int) -> None:
        self.kf.update(box_to_measurement(box))
        self.detection_index = detection_index
        self.time_since_update = 0
        self.hit_streak += 1

    def box(self) -> np.ndarray:
        return state_to_box(self.kf.x)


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
    """Online multi-object tracker; call ``update`` once per frame, empty frames included."""

    def __init__(self, config: SortConfig = SortConfig()) -> None:
        self.config = config
        self.frame_count = 0
        self._tracks: list[BoxTrack] = []
        self._next_id = 1

    @property
    def tracks(self) -> tuple[BoxTrack, ...]:
        """The live tracks, coasting ones included, oldest first."""
        return tuple(self._tracks)

    def update(self, detections: np.ndarray) -> np.ndarray:
        """(N, 5) [x1, y1, x2, y2, score] or (N, 4) → (M, 5) [x1, y1, x2, y2, track_id]."""
        return self.step(detections).as_array()

    def step(self, detections: np.ndarray) -> SortFrame:
        """One frame of SORT, reporting which detection each reported track took."""
        boxes = validate_detections(detections)
        self.frame_count += 1
        predictions = [track.predict() for track in self._tracks]
        finite = [bool(np.isfinite(box).all()) for box in predictions]  # a diverged filter is dropped
        self._tracks = [track for track, ok in zip(self._tracks, finite) if ok]
        predicted = np.array([box for box, ok in zip(predictions, finite) if ok]).reshape(-1, 4)

        pairs, lone_detections = associate(boxes, predicted, self.config.iou_threshold)
        for d, t in pairs:
            self._tracks[t].update(boxes[d], d)
        for d in lone_detections:
            self._tracks.append(BoxTrack(boxes[d], self._next_id, d))
            self._next_id += 1

        early = self.frame_count <= self.config.min_hits
        reported = [  # newest first, the order the reference writes
            track
            for track in reversed(self._tracks)
            if track.time_since_update == 0 and (early or track.hit_streak >= self.config.min_hits)
        ]
        self._tracks = [track for track in self._tracks if track.time_since_update <= self.config.max_age]
        return SortFrame(
            boxes=np.array([track.box() for track in reported]).reshape(-1, 4),
            track_ids=np.array([track.track_id for track in reported], dtype=np.int64),
            detection_indices=np.array([track.detection_index for track in reported], dtype=np.int64),
        )
