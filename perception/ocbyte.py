"""OC-Byte: ByteTrack's score-split association with OC-SORT's observation-centric rules.

SORT (``fedvru.perception.sort``) loses an identity whenever a walker goes undetected for longer
than ``max_age``, and with a long ``max_age`` its constant-velocity prediction drifts during the
gap, so the walker comes back under a new id: trajectories are cut in pieces. This tracker keeps
identities through short occlusions by combining two published remedies, on SORT's own Kalman
filter (same state, model and noise, the batched ``BoxKalmanBank``):

* ByteTrack (Zhang et al., ECCV 2022): detections are split by score. High ones are associated
  first; confirmed tracks that were tracked in the previous frame and are still unmatched then
  take low-score detections (a walker going behind something is still detected, with a low score,
  before it disappears); only confident leftover detections start tracks. A new track is tentative
  until observed ``min_hits`` frames in a row (or born in the first ``min_hits`` frames, SORT's
  start-up rule); a tentative track that misses a frame is dropped, a confirmed one coasts up to
  ``max_age`` frames and is reported again as soon as it is matched.
* OC-SORT (Cao et al., CVPR 2023):
  - observation-centric momentum (OCM): the first association scores a pair by IoU plus a term
    that rewards a detection lying in the direction the track has been observed to move;
  - observation-centric recovery (OCR): tracks still unmatched after both stages are matched by
    their last observation (not their drifted prediction) to the high detections still unmatched;
  - observation-centric re-update (ORU): when a track that missed frames is matched again, its
    filter goes back to the first missed frame and is re-run along a virtual path interpolated
    linearly (centre, width, height) between its last observation and the new one, which undoes
    the velocity error the prediction accumulated while nothing corrected it. (OC-SORT's code
    applies the new observation a second time after the virtual path; here it is applied once,
    as the path's last point.)

Like ``SortTracker`` it reports the Kalman posterior box of every confirmed track matched in the
frame, with the index of the detection that matched it; ids count confirmed tracks from 1.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np
from scipy.optimize import linear_sum_assignment

from fedvru.perception.sort import (
    STATE_DIM,
    BoxKalmanBank,
    SortFrame,
    iou_matrix,
    states_to_boxes,
    validate_detections,
)

_NO_INDICES = np.empty(0, dtype=np.int64)
_DIRECTION_EPSILON = 1e-6  # pixels: OC-SORT's guard against dividing by a zero displacement


@dataclass(frozen=True)
class OcByteConfig:
    """Thresholds and track management; score thresholds are ByteTrack's, OCM's are OC-SORT's."""

    high_score: float = 0.5  # ByteTrack track_thresh: detections scoring at least this are "high"
    low_score: float = 0.1  # detections below are ignored; [low_score, high_score) feed ByteTrack's stage 2
    new_track_score: float = 0.6  # only a leftover high detection scoring at least this starts a track (track_thresh + 0.1)
    match_iou: float = 0.3  # minimum IoU of a stage-1 match (high detections, predicted boxes; OC-SORT 0.3)
    low_match_iou: float = 0.5  # minimum IoU of a stage-2 match (low detections; ByteTrack 0.5)
    recovery_iou: float = 0.3  # minimum IoU of an OCR match (last observation vs detection; OC-SORT 0.3)
    momentum_weight: float = 0.2  # OCM: IoU-equivalents a perfectly direction-consistent score-1 pair gains ×2 (inertia)
    momentum_frames: int = 3  # OCM: the observed direction is taken over this many frames (OC-SORT delta_t)
    max_age: int = 30  # frames a confirmed track may coast unmatched (ByteTrack track_buffer)
    min_hits: int = 3  # frames in a row, its first included, a new track is observed before it is confirmed

    def __post_init__(self) -> None:
        if not 0.0 <= self.low_score <= self.high_score <= self.new_track_score:
            raise ValueError(
                "scores must satisfy 0 <= low_score <= high_score <= new_track_score, got "
                f"{self.low_score}, {self.high_score}, {self.new_track_score}"
            )
        for name in ("match_iou", "low_match_iou", "recovery_iou"):
            if not 0.0 < getattr(self, name) <= 1.0:
                raise ValueError(f"{name} must lie in (0, 1], got {getattr(self, name)}")
        if self.momentum_weight < 0.0:
            raise ValueError(f"momentum_weight must be >= 0, got {self.momentum_weight}")
        if self.momentum_frames < 1:
            raise ValueError(f"momentum_frames must be >= 1, got {self.momentum_frames}")
        if self.max_age < 0:
            raise ValueError(f"max_age must be >= 0, got {self.max_age}")
        if self.min_hits < 1:
            raise ValueError(f"min_hits must be >= 1, got {self.min_hits}")


def _centres(boxes: np.ndarray) -> np.ndarray:
    """(..., 4) [x1, y1, x2, y2] → (..., 2) box centres."""
    return (boxes[..., :2] + boxes[..., 2:4]) / 2.0


def _interpolate(start: np.ndarray, end: np.ndarray, fraction: np.ndarray) -> np.ndarray:
    """Boxes a ``fraction`` of the way from ``start`` to ``end``, linear in centre, width and height."""
    centre = _centres(start) + (_centres(end) - _centres(start)) * fraction[:, None]
    size = (start[:, 2:] - start[:, :2]) + ((end[:, 2:] - end[:, :2]) - (start[:, 2:] - start[:, :2])) * fraction[:, None]
    return np.hstack((centre - size / 2.0, centre + size / 2.0))


def _unit_directions(origins: np.ndarray, targets: np.ndarray) -> np.ndarray:
    """Unit vectors from box centres ``origins`` to ``targets`` (broadcast); ~0 where they coincide."""
    displacement = _centres(targets) - _centres(origins)
    return displacement / (np.linalg.norm(displacement, axis=-1, keepdims=True) + _DIRECTION_EPSILON)


def _assign(gain: np.ndarray, allowed: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The (rows, cols) of a one-to-one pairing of allowed pairs: as many as possible, then the most total gain.

    A forbidden pair costs more than any set of allowed ones can gain, so the Hungarian solver
    takes one only where nothing allowed is left; those are dropped.
    """
    if not allowed.any():
        return _NO_INDICES, _NO_INDICES
    forbidden_cost = 2.0 * min(gain.shape) * (np.abs(gain[allowed]).max() + 1.0)
    rows, cols = linear_sum_assignment(np.where(allowed, -gain, forbidden_cost))
    kept = allowed[rows, cols]
    return rows[kept], cols[kept]


@dataclass
class _Tracks:
    """What the tracker keeps per track beside its filter: one row per live track, oldest first."""

    ids: np.ndarray  # (N,) int64 reported id, 0 while tentative
    hits: np.ndarray  # (N,) int64 frames the track has been observed (in a row while tentative: a miss ends it)
    frames_since_update: np.ndarray  # (N,) int64
    detection_indices: np.ndarray  # (N,) int64 the detection of the last observation, in its frame
    last_boxes: np.ndarray  # (N, 4) the last observation
    recent_boxes: np.ndarray  # (N, momentum_frames, 4) observation of frame f in slot f % momentum_frames
    recent_frames: np.ndarray  # (N, momentum_frames) int64 frame of each slot's observation, -1 for none
    directions: np.ndarray  # (N, 2) unit direction of observed motion (OCM); 0 until a second observation
    frozen_x: np.ndarray  # (N, 7) filter state predicted for the first missed frame: where ORU restarts
    frozen_P: np.ndarray  # (N, 7, 7) its covariance

    @classmethod
    def born(cls, boxes: np.ndarray, detection_indices: np.ndarray, frame: int, momentum_frames: int) -> _Tracks:
        """Tentative tracks, each observed once, at ``boxes`` in ``frame``."""
        count = len(boxes)
        recent_boxes = np.zeros((count, momentum_frames, 4))
        recent_frames = np.full((count, momentum_frames), -1, dtype=np.int64)
        recent_boxes[:, frame % momentum_frames] = boxes
        recent_frames[:, frame % momentum_frames] = frame
        return cls(
            ids=np.zeros(count, dtype=np.int64),
            hits=np.ones(count, dtype=np.int64),
            frames_since_update=np.zeros(count, dtype=np.int64),
            detection_indices=np.asarray(detection_indices, dtype=np.int64),
            last_boxes=boxes.copy(),
            recent_boxes=recent_boxes,
            recent_frames=recent_frames,
            directions=np.zeros((count, 2)),
            frozen_x=np.zeros((count, STATE_DIM)),
            frozen_P=np.zeros((count, STATE_DIM, STATE_DIM)),
        )

    def __len__(self) -> int:
        return len(self.ids)

    def keep(self, mask: np.ndarray) -> None:
        for column in fields(self):
            setattr(self, column.name, getattr(self, column.name)[mask])

    def extend(self, other: _Tracks) -> None:
        for column in fields(self):
            setattr(self, column.name, np.concatenate((getattr(self, column.name), getattr(other, column.name))))


class OcByteTracker:
    """Online tracker; call ``step`` once per frame, empty frames included."""

    def __init__(self, config: OcByteConfig = OcByteConfig()) -> None:
        self.config = config
        self.frame_count = 0
        self.filters = BoxKalmanBank()
        self.tracks = _Tracks.born(np.empty((0, 4)), _NO_INDICES, 0, config.momentum_frames)
        self._next_id = 1

    def step(self, detections: np.ndarray) -> SortFrame:
        """One frame: (N, 5) [x1, y1, x2, y2, score] (or (N, 4), all scored 1) → confirmed tracks matched in it."""
        array = np.asarray(detections, dtype=float)
        boxes = validate_detections(array)
        scores = array[:, 4] if array.shape[1] == 5 else np.ones(len(boxes))
        config, tracks = self.config, self.tracks
        self.frame_count += 1
        predicted, finite = self.filters.predict_boxes()
        tracks.frames_since_update += 1
        if not finite.all():
            self._keep(finite)
            predicted = predicted[finite]

        high = scores >= config.high_score
        low = np.flatnonzero((scores >= config.low_score) & ~high)
        open_tracks = np.ones(len(tracks), dtype=bool)
        open_detections = np.ones(len(boxes), dtype=bool)
        matched_tracks: list[np.ndarray] = []
        matched_detections: list[np.ndarray] = []

        def match(detection_rows: np.ndarray, track_rows: np.ndarray, gain: np.ndarray, allowed: np.ndarray) -> None:
            """Pair some of this frame's ``detection_rows`` with tracks ``track_rows`` (see ``_assign``)."""
            pairs_d, pairs_t = _assign(gain, allowed)
            matched_detections.append(detection_rows[pairs_d])
            matched_tracks.append(track_rows[pairs_t])
            open_detections[detection_rows[pairs_d]] = False
            open_tracks[track_rows[pairs_t]] = False

        # Stage 1 (ByteTrack's first association, scored with OC-SORT's momentum): high detections, every track.
        first = np.flatnonzero(high)
        iou = iou_matrix(boxes[first], predicted)
        match(first, np.arange(len(tracks)), iou + self._momentum(boxes[first], scores[first]), iou >= config.match_iou)
        # Stage 2 (ByteTrack): low detections, confirmed tracks tracked in the previous frame and still open.
        candidates = np.flatnonzero(open_tracks & (tracks.ids > 0) & (tracks.frames_since_update == 1))
        iou = iou_matrix(boxes[low], predicted[candidates])
        match(low, candidates, iou, iou >= config.low_match_iou)
        # OCR (OC-SORT): open tracks by their last observation, open high detections.
        left_tracks, left_high = np.flatnonzero(open_tracks), np.flatnonzero(open_detections & high)
        iou = iou_matrix(boxes[left_high], tracks.last_boxes[left_tracks])
        match(left_high, left_tracks, iou, iou >= config.recovery_iou)

        rows, detection_indices = np.concatenate(matched_tracks), np.concatenate(matched_detections)
        first_miss = open_tracks & (tracks.frames_since_update == 1)
        tracks.frozen_x[first_miss] = self.filters.x[first_miss]
        tracks.frozen_P[first_miss] = self.filters.P[first_miss]
        self._observe(rows, boxes[detection_indices], detection_indices)

        alive = (tracks.frames_since_update <= config.max_age) & ((tracks.ids > 0) | (tracks.frames_since_update == 0))
        if not alive.all():
            self._keep(alive)
        newborn = np.flatnonzero(open_detections & high & (scores >= config.new_track_score))
        if len(newborn):
            self.filters.add(boxes[newborn])
            self.tracks.extend(_Tracks.born(boxes[newborn], newborn, self.frame_count, config.momentum_frames))
        self._confirm()

        reported = np.flatnonzero((self.tracks.ids > 0) & (self.tracks.frames_since_update == 0))
        return SortFrame(
            boxes=states_to_boxes(self.filters.x[reported]),
            track_ids=self.tracks.ids[reported],
            detection_indices=self.tracks.detection_indices[reported],
        )

    def _previous_observations(self, rows: np.ndarray) -> np.ndarray:
        """Each track's observation ``momentum_frames`` frames before this one, else the nearest later one
        before this frame, else its last observation (OC-SORT's ``k_previous_obs``)."""
        tracks, span = self.tracks, self.config.momentum_frames
        previous = tracks.last_boxes[rows].copy()
        found = np.zeros(len(rows), dtype=bool)
        for frames_back in range(span, 0, -1):
            frame = self.frame_count - frames_back
            here = ~found & (tracks.recent_frames[rows, frame % span] == frame)
            previous[here] = tracks.recent_boxes[rows[here], frame % span]
            found |= here
        return previous

    def _momentum(self, boxes: np.ndarray, scores: np.ndarray) -> np.ndarray:
        """OCM (OC-SORT): (detections, tracks) gain in [−w/2, w/2]·score, + where a detection lies along the
        track's observed direction, − against it, 0 for a track with no direction yet."""
        origins = self._previous_observations(np.arange(len(self.tracks)))
        towards = _unit_directions(origins[None, :, :], boxes[:, None, :])
        cosine = np.clip((towards * self.tracks.directions[None, :, :]).sum(axis=2), -1.0, 1.0)
        consistency = (np.pi / 2.0 - np.arccos(cosine)) / np.pi
        return self.config.momentum_weight * consistency * scores[:, None]

    def _observe(self, rows: np.ndarray, boxes: np.ndarray, detection_indices: np.ndarray) -> None:
        """Update matched tracks ``rows`` with their detections: the filter (ORU after a gap), the OCM
        direction and the observation record."""
        tracks, span = self.tracks, self.config.momentum_frames
        after_gap = tracks.frames_since_update[rows] > 1
        self.filters.update(rows[~after_gap], boxes[~after_gap])
        self._reupdate(rows[after_gap], boxes[after_gap])
        tracks.directions[rows] = _unit_directions(self._previous_observations(rows), boxes)
        slot = self.frame_count % span
        tracks.recent_boxes[rows, slot] = boxes
        tracks.recent_frames[rows, slot] = self.frame_count
        tracks.last_boxes[rows] = boxes
        tracks.detection_indices[rows] = detection_indices
        tracks.frames_since_update[rows] = 0
        tracks.hits[rows] += 1

    def _reupdate(self, rows: np.ndarray, boxes: np.ndarray) -> None:
        """ORU (OC-SORT): re-run each filter from its first missed frame along the virtual path from its last
        observation to ``boxes``, one virtual observation per frame, the last being the real one."""
        if len(rows) == 0:
            return
        gaps = self.tracks.frames_since_update[rows]
        starts = self.tracks.last_boxes[rows]
        replay = BoxKalmanBank()
        replay.x, replay.P = self.tracks.frozen_x[rows].copy(), self.tracks.frozen_P[rows].copy()
        for frames_on in range(1, int(gaps.max()) + 1):
            active = np.flatnonzero(gaps >= frames_on)
            replay.update(active, _interpolate(starts[active], boxes[active], frames_on / gaps[active]))
            done = active[gaps[active] == frames_on]
            self.filters.x[rows[done]] = replay.x[done]
            self.filters.P[rows[done]] = replay.P[done]
            replay.predict()

    def _confirm(self) -> None:
        """Give ids to tentative tracks observed ``min_hits`` frames in a row, or at all during the first ``min_hits`` frames."""
        tracks = self.tracks
        ready = np.flatnonzero(
            (tracks.ids == 0) & ((tracks.hits >= self.config.min_hits) | (self.frame_count <= self.config.min_hits))
        )
        tracks.ids[ready] = np.arange(self._next_id, self._next_id + len(ready))
        self._next_id += len(ready)

    def _keep(self, mask: np.ndarray) -> None:
        self.filters.keep(mask)
        self.tracks.keep(mask)

