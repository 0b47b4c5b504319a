"""Detection emulator: geometry, noise statistics, determinism, and the shard through SORT."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from conftest import datasets_root

from fedvru.perception.detection import COCO_BICYCLE, COCO_PERSON
from fedvru.perception.emulation import (
    EmulatedFrame,
    EmulatorConfig,
    emulate_from_boxes,
    emulate_from_world,
    image_points,
)
from fedvru.perception.mot import clear_mot, track_sequence, tracks_by_frame
from fedvru.perception.sort import SortConfig

EXACT = EmulatorConfig(position_noise_px=0.0, size_noise_frac=0.0, miss_probability=0.0, false_positives_per_frame=0.0)
# An oblique camera: image → world homography with perspective terms (metres).
OBLIQUE_WORLD_FROM_IMAGE = np.array([[0.011, 0.0007, -3.3], [-0.0016, 0.0116, -5.4], [0.00011, 0.000014, 0.54]])
FRAME_WIDTH_PX, FRAME_HEIGHT_PX = 640, 480


def grid_boxes(num_frames: int, num_agents: int) -> np.ndarray:
    """(frame, agent, x1, y1, x2, y2) rows of 30×80 px boxes well inside a 640×480 frame."""
    frames, agents = np.meshgrid(np.arange(num_frames), np.arange(num_agents), indexing="ij")
    x1 = 40.0 + 110.0 * (agents % 5)
    y1 = 60.0 + 200.0 * (agents // 5)
    return np.column_stack((frames.ravel(), agents.ravel(), x1.ravel(), y1.ravel(), x1.ravel() + 30, y1.ravel() + 80))


def all_detections(emulated: dict[int, EmulatedFrame]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Frames, source ids and boxes of every emulated detection, in frame order."""
    frames = np.concatenate([np.full(len(f.source_ids), k) for k, f in sorted(emulated.items())])
    sources = np.concatenate([f.source_ids for _, f in sorted(emulated.items())])
    boxes = np.concatenate([f.detections.boxes_xyxy for _, f in sorted(emulated.items())])
    return frames, sources, boxes


def test_world_points_go_through_the_inverse_homography_with_the_local_scale() -> None:
    points_m = np.array([[1.0, 2.0], [3.0, -1.0], [0.5, 0.5]])
    pixels, px_per_m = image_points(OBLIQUE_WORLD_FROM_IMAGE, points_m)
    back = np.column_stack((pixels, np.ones(3))) @ OBLIQUE_WORLD_FROM_IMAGE.T
    np.testing.assert_allclose(back[:, :2] / back[:, 2:], points_m, atol=1e-9)
    step_m = 1e-4  # the scale is √(pixel area per m²): compare with a finite-difference Jacobian
    for point, scale in zip(points_m, px_per_m):
        around, _ = image_points(OBLIQUE_WORLD_FROM_IMAGE, point + np.array([[0, 0], [step_m, 0], [0, step_m]]))
        jacobian = np.column_stack((around[1] - around[0], around[2] - around[0])) / step_m
        assert np.sqrt(abs(np.linalg.det(jacobian))) == pytest.approx(scale, rel=1e-3)


def test_a_top_down_camera_gives_boxes_standing_on_the_ground_point() -> None:
    world_from_image = np.array([[0.05, 0.0, -2.0], [0.0, 0.05, -1.0], [0.0, 0.0, 1.0]])  # 20 px/m
    rows = np.array([[3.0, 7.0, 8.0, 9.0]])  # frame, agent, x_m, y_m → pixel (200, 200)
    frame = emulate_from_world(rows, world_from_image, FRAME_WIDTH_PX, FRAME_HEIGHT_PX, EXACT)[3]
    height_px = 1.75 * 20
    width_px = height_px * EXACT.aspect_ratio
    np.testing.assert_allclose(
        frame.detections.boxes_xyxy, [[200 - width_px / 2, 200 - height_px, 200 + width_px / 2, 200]], rtol=1e-6
    )
    assert frame.source_ids.tolist() == [7] and frame.detections.class_ids.tolist() == [COCO_PERSON]
    fixed = EmulatorConfig(**{**EXACT.__dict__, "person_height_px": 50.0})
    box = emulate_from_world(rows, world_from_image, FRAME_WIDTH_PX, FRAME_HEIGHT_PX, fixed)[3].detections.boxes_xyxy[0]
    assert box[3] - box[1] == pytest.approx(50.0)


def test_noise_misses_and_false_positives_follow_the_config() -> None:
    config = EmulatorConfig(
        position_noise_px=3.0, size_noise_frac=0.1, miss_probability=0.2, false_positives_per_frame=0.5, seed=7
    )
    rows = grid_boxes(num_frames=400, num_agents=10)
    emulated = emulate_from_boxes(rows, FRAME_WIDTH_PX, FRAME_HEIGHT_PX, config)
    frames, sources, boxes = all_detections(emulated)
    true = sources >= 0
    assert 1 - true.sum() / len(rows) == pytest.approx(0.2, abs=0.02)
    assert (~true).sum() / 400 == pytest.approx(0.5, abs=0.1)
    truth = {(int(r[0]), int(r[1])): r[2:] for r in rows}
    reference = np.array([truth[(f, s)] for f, s in zip(frames[true], sources[true])])
    offsets = (boxes[true, 0] + boxes[true, 2]) / 2 - (reference[:, 0] + reference[:, 2]) / 2
    assert np.mean(offsets) == pytest.approx(0.0, abs=0.15)
    assert np.std(boxes[true, 3] - reference[:, 3]) == pytest.approx(3.0, rel=0.05)
    assert np.std(offsets) == pytest.approx(3.0, rel=0.05)
    assert np.std((boxes[true, 3] - boxes[true, 1]) / 80 - 1) == pytest.approx(0.1, rel=0.05)
    false = boxes[~true]
    assert (false[:, :2] >= 0).all()
    assert (false[:, 2] <= FRAME_WIDTH_PX).all() and (false[:, 3] <= FRAME_HEIGHT_PX).all()
    np.testing.assert_allclose(false[:, 2:] - false[:, :2], np.tile([30.0, 80.0], (len(false), 1)), atol=1e-4)
    scores = np.concatenate([f.detections.scores for f in emulated.values()])
    assert scores.min() >= 0.4


def test_same_seed_same_detections_other_seed_others() -> None:
    rows = grid_boxes(num_frames=20, num_agents=4)
    config = EmulatorConfig(false_positives_per_frame=1.0, seed=3)
    first = emulate_from_boxes(rows, FRAME_WIDTH_PX, FRAME_HEIGHT_PX, config)
    shuffled = emulate_from_boxes(rows[::-1], FRAME_WIDTH_PX, FRAME_HEIGHT_PX, config)  # input order is irrelevant
    other_config = EmulatorConfig(false_positives_per_frame=1.0, seed=4)
    other = emulate_from_boxes(rows, FRAME_WIDTH_PX, FRAME_HEIGHT_PX, other_config)
    for frame in first:
        np.testing.assert_array_equal(first[frame].detections.boxes_xyxy, shuffled[frame].detections.boxes_xyxy)
        np.testing.assert_array_equal(first[frame].source_ids, shuffled[frame].source_ids)
    assert not all(
        np.array_equal(first[frame].detections.boxes_xyxy, other[frame].detections.boxes_xyxy) for frame in first
    )


def test_boxes_are_clipped_and_mostly_hidden_ones_missed() -> None:
    rows = np.array([[0, 1, -10, 100, 30, 200], [0, 2, 620, 100, 700, 200], [0, 3, 100, 100, 140, 200]], float)
    classes = np.array([COCO_PERSON, COCO_PERSON, COCO_BICYCLE])
    frame = emulate_from_boxes(rows, FRAME_WIDTH_PX, FRAME_HEIGHT_PX, EXACT, class_ids=classes)[0]
    assert frame.source_ids.tolist() == [1, 3]  # agent 2 is 75 % outside
    np.testing.assert_allclose(frame.detections.boxes_xyxy, [[0, 100, 30, 200], [100, 100, 140, 200]])
    assert frame.detections.class_ids.tolist() == [COCO_PERSON, COCO_BICYCLE]


def test_listed_frames_without_annotations_get_false_positives() -> None:
    rows = grid_boxes(num_frames=2, num_agents=1)
    config = EmulatorConfig(miss_probability=0.0, false_positives_per_frame=3.0)
    emulated = emulate_from_boxes(rows, FRAME_WIDTH_PX, FRAME_HEIGHT_PX, config, frame_ids=range(50))
    assert sorted(emulated) == list(range(50))
    assert sum(len(emulated[k].source_ids) for k in range(2, 50)) > 48 * 3 * 0.7
    assert all((emulated[k].source_ids == -1).all() for k in range(2, 50))
    nothing = emulate_from_boxes(np.zeros((0, 6)), FRAME_WIDTH_PX, FRAME_HEIGHT_PX, config, frame_ids=[0, 1])
    assert [len(f.detections) for f in nothing.values()] == [0, 0]


def test_bad_inputs_are_refused() -> None:
    with pytest.raises(ValueError, match="miss_probability"):
        EmulatorConfig(miss_probability=1.5)
    with pytest.raises(ValueError, match="position_noise_px"):
        EmulatorConfig(position_noise_px=-1.0)
    with pytest.raises(ValueError, match="false_positive_score_range"):
        EmulatorConfig(false_positive_score_range=(0.7, 0.5))
    with pytest.raises(ValueError, match=r"\(N, 6\)"):
        emulate_from_boxes(np.zeros((3, 4)), FRAME_WIDTH_PX, FRAME_HEIGHT_PX)
    with pytest.raises(ValueError, match="3×3"):
        emulate_from_world(np.zeros((1, 4)), np.eye(2), FRAME_WIDTH_PX, FRAME_HEIGHT_PX)


def walker_rows(num_frames: int) -> np.ndarray:
    """Six walkers in lanes 1.8 m apart at 0.5–0.8 m/s (10 frames/s), staying in a 16×12 m view."""
    rng = np.random.default_rng(0)
    start_m = np.column_stack((rng.uniform(6, 10, 6), np.linspace(2, 11, 6)))
    velocity_m_per_frame = np.column_stack((rng.choice([-1, 1], 6) * rng.uniform(0.05, 0.08, 6), np.zeros(6)))
    rows = [
        (frame, agent, *(start_m[agent] + velocity_m_per_frame[agent] * frame))
        for frame in range(1, num_frames + 1)
        for agent in range(6)
    ]
    return np.array(rows, dtype=np.float64)


def as_ground_truth(exact: dict[int, EmulatedFrame]) -> dict[int, np.ndarray]:
    """frame → (N, 5) [x1, y1, x2, y2, agent], what ``clear_mot`` scores against."""
    return {k: np.column_stack((f.detections.boxes_xyxy, f.source_ids)) for k, f in exact.items()}


def test_an_emulated_shard_tracks_through_sort() -> None:
    world_from_image = np.array([[0.025, 0.0, 0.0], [0.0, 0.025, 0.0], [0.0, 0.0, 1.0]])  # 40 px/m: 16×12 m
    rows = walker_rows(num_frames=60)
    config = EmulatorConfig(position_noise_px=1.0, miss_probability=0.1, false_positives_per_frame=0.2, seed=1)
    emulated = emulate_from_world(rows, world_from_image, FRAME_WIDTH_PX, FRAME_HEIGHT_PX, config)
    truth = as_ground_truth(emulate_from_world(rows, world_from_image, FRAME_WIDTH_PX, FRAME_HEIGHT_PX, EXACT))
    sort_config = SortConfig(max_age=3, min_hits=1)  # min_hits=3 would hide 3 frames after every miss
    tracks = track_sequence({k: f.detections.sort_input() for k, f in emulated.items()}, sort_config)
    metrics = clear_mot(truth, tracks_by_frame(tracks))
    assert metrics.num_gt == len(rows)  # everyone stays in view
    assert metrics.mota > 0.8 and metrics.idsw <= 2


def test_sdd_boxes_emulate_and_track() -> None:
    video = datasets_root() / "sdd" / "hyang" / "video8"
    if not (video / "annotations.txt").is_file():
        pytest.skip(f"SDD hyang/video8 not found under {video.parent.parent} (set FEDVRU_DATASETS)")
    annotations = np.loadtxt(video / "annotations.txt", usecols=range(7), dtype=np.int64)
    visible = annotations[(annotations[:, 6] == 0) & (annotations[:, 5] < 900)]
    rows = np.column_stack((visible[:, 5] + 1, visible[:, 0], visible[:, 1:5])).astype(np.float64)
    height_px, width_px = cv2.imread(str(video / "reference.jpg")).shape[:2]
    emulated = emulate_from_boxes(rows, width_px, height_px, EmulatorConfig(seed=2))
    _, sources, boxes = all_detections(emulated)
    assert (boxes[:, 2] <= width_px).all() and (boxes[:, 3] <= height_px).all()
    assert (sources >= 0).sum() / len(rows) == pytest.approx(0.9, abs=0.03)
    tracks = track_sequence({k: f.detections.sort_input() for k, f in emulated.items()}, SortConfig(max_age=5))
    truth = as_ground_truth(emulate_from_boxes(rows, width_px, height_px, EXACT))
    assert clear_mot(truth, tracks_by_frame(tracks)).mota > 0.6
