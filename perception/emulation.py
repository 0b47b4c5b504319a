"""Detections emulated from annotations, so annotation-only data goes through the real tracking code.

Trajectory data sets (ETH/UCY world positions, SDD pixel boxes) have no video a detector could
run on, yet a simulated vehicle's shard should pass through the same SORT tracking and
trajectory building as a real camera's. The emulator turns each annotated position into the
box a detector would report, then spoils it the way detectors do:

- position noise: Gaussian on the box's bottom-centre (the ground point), ``position_noise_px``
  standard deviation on each axis;
- size noise: width and height each scaled by 1 + N(0, ``size_noise_frac``) (factor floored at
  0.1 so a box never collapses);
- misses: each annotated box is dropped independently with ``miss_probability``;
- false positives: a Poisson(``false_positives_per_frame``) number of person boxes per frame,
  anywhere in the frame, sized like a randomly chosen annotated box of the sequence;
- boxes are clipped to the frame, and a box less than half inside it is not detected, as
  detectors miss people mostly out of view.

From world positions, a person at ground point p stands at pixel H⁻¹·p, H being the data set's
image→world homography; that pixel is the box's bottom-centre. Its height is
``person_height_px`` when given, else ``person_height_m`` × the local ground scale at that pixel:
a homography's Jacobian determinant is det(H) / w³ (w the third homogeneous coordinate of H·[u, v, 1]),
so 1 px² covers |det H| / |w|³ m² of ground there and the scale is √(|w|³ / |det H|) px/m. That is
exact for a camera looking straight down and an approximation for oblique views, where vertical
extents are foreshortened differently from the ground. Width = height × ``aspect_ratio``.

Everything is drawn from one seeded ``numpy`` Generator in a fixed order: the same input and
config give the same detections.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from fedvru.perception.detection import COCO_PERSON, Detections

MIN_VISIBLE_FRACTION = 0.5  # of a box's area inside the frame, for it to be detected
MIN_SIZE_FACTOR = 0.1  # floor of the size-noise factor


@dataclass(frozen=True)
class EmulatorConfig:
    """How far the emulated detector departs from the annotation."""

    position_noise_px: float = 2.0  # std of the bottom-centre on each axis
    size_noise_frac: float = 0.05  # std of the relative error of width and of height
    miss_probability: float = 0.1
    false_positives_per_frame: float = 0.1  # Poisson mean
    person_height_m: float = 1.75  # with the homography's local scale, when person_height_px is None
    person_height_px: float | None = None
    aspect_ratio: float = 0.41  # width / height of a walking person's box (Caltech pedestrians' mean)
    true_score_range: tuple[float, float] = (0.5, 1.0)  # uniform scores of detected annotations
    false_positive_score_range: tuple[float, float] = (0.4, 0.6)  # just above the detector's τ = 0.4
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("position_noise_px", "size_noise_frac", "false_positives_per_frame"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if not 0.0 <= self.miss_probability <= 1.0:
            raise ValueError(f"miss_probability must lie in [0, 1], got {self.miss_probability}")
        for name in ("person_height_m", "aspect_ratio"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if self.person_height_px is not None and self.person_height_px <= 0:
            raise ValueError(f"person_height_px must be > 0, got {self.person_height_px}")
        for name in ("true_score_range", "false_positive_score_range"):
            low, high = getattr(self, name)
            if not 0.0 <= low <= high <= 1.0:
                raise ValueError(f"{name} must be (low, high) with 0 <= low <= high <= 1, got {(low, high)}")


@dataclass(frozen=True)
class EmulatedFrame:
    """One frame's emulated detections and, for evaluation, which annotated agent each came from."""

    detections: Detections
    source_ids: np.ndarray  # (N,) int64 agent id, −1 for a false positive


def image_points(world_from_image: np.ndarray, points_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World ground points (N, 2) → pixels (N, 2) through H⁻¹, and the local scale there in px/m."""
    homography = np.asarray(world_from_image, dtype=np.float64)
    if homography.shape != (3, 3):
        raise ValueError(f"the homography must be 3×3, got {homography.shape}")
    determinant = np.linalg.det(homography)
    if abs(determinant) < 1e-12:
        raise ValueError("the homography is singular")
    world = np.column_stack((points_m, np.ones(len(points_m))))
    pixels_h = world @ np.linalg.inv(homography).T
    pixels = pixels_h[:, :2] / pixels_h[:, 2:]
    w = np.column_stack((pixels, np.ones(len(pixels)))) @ homography[2]
    return pixels, np.sqrt(np.abs(w) ** 3 / abs(determinant))


def emulate_from_world(
    rows: np.ndarray,
    world_from_image: np.ndarray,
    frame_width_px: int,
    frame_height_px: int,
    config: EmulatorConfig = EmulatorConfig(),
    frame_ids: Sequence[int] | None = None,
) -> dict[int, EmulatedFrame]:
    """ETH/UCY-style rows (frame, agent_id, x_m, y_m, …) → emulated person detections per frame.

    ``world_from_image`` is the image→world homography the data sets ship, applied to pixels
    (u, v) = (column, row); frames are those of the rows unless ``frame_ids`` lists them (so
    empty frames get their false positives too). Frame numbers are kept: SORT wants consecutive
    frames, so renumber ETH/UCY's step-10 frames before tracking.
    """
    rows = np.asarray(rows, dtype=np.float64)
    if rows.ndim != 2 or rows.shape[1] < 4:
        raise ValueError(f"rows must be (N, >=4) frame, agent_id, x_m, y_m; got shape {rows.shape}")
    pixels, px_per_m = image_points(world_from_image, rows[:, 2:4])
    if config.person_height_px is None:
        heights_px = config.person_height_m * px_per_m
    else:
        heights_px = np.full(len(rows), config.person_height_px)
    boxes = _boxes_from_bottom_centres(pixels, np.column_stack((heights_px * config.aspect_ratio, heights_px)))
    return _emulate(
        rows[:, 0].astype(np.int64),
        rows[:, 1].astype(np.int64),
        boxes,
        np.full(len(rows), COCO_PERSON, dtype=np.int64),
        (frame_width_px, frame_height_px),
        config,
        frame_ids,
    )


def emulate_from_boxes(
    rows: np.ndarray,
    frame_width_px: int,
    frame_height_px: int,
    config: EmulatorConfig = EmulatorConfig(),
    class_ids: np.ndarray | None = None,
    frame_ids: Sequence[int] | None = None,
) -> dict[int, EmulatedFrame]:
    """SDD-style pixel boxes, rows (frame, agent_id, x1, y1, x2, y2) → emulated detections per frame.

    ``class_ids`` gives each row's COCO class (persons when None); the emulator invents no
    bicycle boxes, so a caller that wants SDD's bikers labelled by the cyclist rule passes
    the bicycle boxes itself.
    """
    rows = np.asarray(rows, dtype=np.float64)
    if rows.ndim != 2 or rows.shape[1] != 6:
        raise ValueError(f"rows must be (N, 6) frame, agent_id, x1, y1, x2, y2; got shape {rows.shape}")
    classes = np.full(len(rows), COCO_PERSON, dtype=np.int64) if class_ids is None else np.asarray(class_ids, np.int64)
    if classes.shape != (len(rows),):
        raise ValueError(f"class_ids must have one entry per row ({len(rows)}), got shape {classes.shape}")
    return _emulate(
        rows[:, 0].astype(np.int64),
        rows[:, 1].astype(np.int64),
        rows[:, 2:6],
        classes,
        (frame_width_px, frame_height_px),
        config,
        frame_ids,
    )


def _boxes_from_bottom_centres(bottom_centres: np.ndarray, sizes: np.ndarray) -> np.ndarray:
    """(N, 2) ground points and (N, 2) width, height → (N, 4) x1, y1, x2, y2."""
    return np.concatenate((bottom_centres - sizes * [0.5, 1.0], bottom_centres + sizes * [0.5, 0.0]), axis=1)


def _area(boxes: np.ndarray) -> np.ndarray:
    return np.clip(boxes[:, 2] - boxes[:, 0], 0, None) * np.clip(boxes[:, 3] - boxes[:, 1], 0, None)


def _emulate(
    frames: np.ndarray,
    agent_ids: np.ndarray,
    boxes: np.ndarray,
    class_ids: np.ndarray,
    frame_size_px: tuple[int, int],
    config: EmulatorConfig,
    frame_ids: Sequence[int] | None,
) -> dict[int, EmulatedFrame]:
    """Noise, misses and false positives on annotated boxes; one Generator, drawn in a fixed order."""
    width_px, height_px = frame_size_px
    if width_px <= 0 or height_px <= 0:
        raise ValueError(f"frame size must be positive, got {frame_size_px}")
    order = np.lexsort((agent_ids, frames))
    frames, agent_ids, boxes, class_ids = frames[order], agent_ids[order], boxes[order], class_ids[order]
    rng = np.random.default_rng(config.seed)
    n = len(frames)

    sizes = boxes[:, 2:] - boxes[:, :2]
    bottom_centres = np.column_stack(((boxes[:, 0] + boxes[:, 2]) / 2, boxes[:, 3]))
    bottom_centres = bottom_centres + rng.normal(0.0, config.position_noise_px, (n, 2))
    noisy_sizes = sizes * np.maximum(1.0 + rng.normal(0.0, config.size_noise_frac, (n, 2)), MIN_SIZE_FACTOR)
    detected = rng.random(n) >= config.miss_probability
    scores = rng.uniform(*config.true_score_range, n)
    noisy = _boxes_from_bottom_centres(bottom_centres, noisy_sizes)
    clipped = np.clip(noisy, 0.0, np.array([width_px, height_px, width_px, height_px], dtype=np.float64))
    detected &= (_area(clipped) > 0) & (_area(clipped) >= MIN_VISIBLE_FRACTION * _area(noisy))

    templates = sizes[(sizes > 0).all(axis=1)]  # false positives take the size of a real box
    emulated: dict[int, EmulatedFrame] = {}
    all_frames = np.unique(frames) if frame_ids is None else np.unique(np.asarray(frame_ids, dtype=np.int64))
    starts = np.searchsorted(frames, all_frames, side="left")
    ends = np.searchsorted(frames, all_frames, side="right")
    for frame, start, end in zip(all_frames.tolist(), starts, ends):
        true = np.arange(start, end)[detected[start:end]]
        num_false = int(rng.poisson(config.false_positives_per_frame)) if len(templates) else 0
        fp_sizes = np.minimum(templates[rng.integers(0, len(templates), num_false)], [width_px, height_px])
        fp_corners = rng.uniform(0.0, 1.0, (num_false, 2)) * ([width_px, height_px] - fp_sizes)
        fp_scores = rng.uniform(*config.false_positive_score_range, num_false)
        emulated[frame] = EmulatedFrame(
            Detections(
                np.concatenate((clipped[true], np.column_stack((fp_corners, fp_corners + fp_sizes)))),
                np.concatenate((scores[true], fp_scores)),
                np.concatenate((class_ids[true], np.full(num_false, COCO_PERSON))),
            ),
            np.concatenate((agent_ids[true], np.full(num_false, -1))).astype(np.int64),
        )
    return emulated
