"""Tracks → world trajectories → windows: homographies, gap handling, resampling, smoothing, windows."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from conftest import datasets_root

from fedvru.common.data.windows import FRAME_RATE_HZ, SEQ_LEN
from fedvru.perception.mot import TrackRow
from fedvru.perception.trajectories import (
    SEGMENT_ID_STRIDE,
    HomographyError,
    TrajectoryConfig,
    build_trajectory_rows,
    fit_homography,
    image_to_world,
    read_homography,
    resample,
    smooth,
    tracks_to_world,
    trajectory_windows,
)

BOX_WIDTH_PX = 30.0
BOX_HEIGHT_PX = 80.0
WORLD_PER_PIXEL_M = 0.01
SCALING_HOMOGRAPHY = np.diag([WORLD_PER_PIXEL_M, WORLD_PER_PIXEL_M, 1.0])  # image → world, no perspective
STEP_S = 1.0 / FRAME_RATE_HZ
Vector = tuple[float, float]


def camera_homography() -> np.ndarray:
    """Image → world plane of a pinhole camera 6 m up, 5 m behind the origin, pitched 30° down."""
    pitch_rad = np.deg2rad(30.0)
    intrinsics = np.array([[800.0, 0.0, 320.0], [0.0, 800.0, 240.0], [0.0, 0.0, 1.0]])
    forward = np.array([0.0, np.cos(pitch_rad), -np.sin(pitch_rad)])
    right = np.array([1.0, 0.0, 0.0])
    rotation = np.stack((right, np.cross(forward, right), forward))
    centre_m = np.array([0.0, -5.0, 6.0])
    world_to_image = intrinsics @ np.column_stack((rotation[:, 0], rotation[:, 1], -rotation @ centre_m))
    return np.linalg.inv(world_to_image)


def boxes_over(world_m: np.ndarray, homography: np.ndarray) -> np.ndarray:
    """(N, 4) left, top, width, height of boxes whose bottom-centre stands on the given world points."""
    ground_px = image_to_world(world_m, np.linalg.inv(homography))
    return np.column_stack(
        (
            ground_px[:, 0] - BOX_WIDTH_PX / 2,
            ground_px[:, 1] - BOX_HEIGHT_PX,
            np.full(len(ground_px), BOX_WIDTH_PX),
            np.full(len(ground_px), BOX_HEIGHT_PX),
        )
    )


def walker_rows(track_id: int, frames: np.ndarray, fps: float, start_m: Vector, velocity_mps: Vector) -> np.ndarray:
    """Track rows of a constant-velocity walker seen in the given frames, under ``SCALING_HOMOGRAPHY``."""
    world_m = linear_positions(frames / fps, start_m, velocity_mps)
    return np.column_stack((frames, np.full(len(frames), track_id), boxes_over(world_m, SCALING_HOMOGRAPHY)))


def linear_positions(times_s: np.ndarray, start_m: Vector, velocity_mps: Vector) -> np.ndarray:
    """(N, 2) positions of constant-velocity motion at the given times."""
    return np.asarray(start_m) + np.asarray(times_s)[:, None] * np.asarray(velocity_mps)


def plain_config(**overrides: object) -> TrajectoryConfig:
    settings: dict[str, object] = {"camera_fps": 25.0, "smoothing": "none", "min_track_s": 0.0, **overrides}
    return TrajectoryConfig(**settings)


# ---------------------------------------------------------------------------------------- homography


def test_fit_from_tud_stadtmitte_bottom_centres_reproduces_its_world_coordinates() -> None:
    gt_path = datasets_root() / "mot15" / "TUD-Stadtmitte" / "gt.txt"
    if not gt_path.is_file():
        pytest.skip(f"MOT15 TUD-Stadtmitte ground truth not found at {gt_path} (set FEDVRU_DATASETS)")
    gt = np.loadtxt(gt_path, delimiter=",")
    bottom_centre_px = np.column_stack((gt[:, 2] + gt[:, 4] / 2, gt[:, 3] + gt[:, 5]))
    world_m = gt[:, 7:9]
    fit = gt[:, 0] % 2 == 0
    homography = fit_homography(bottom_centre_px[fit], world_m[fit])
    error_m = np.linalg.norm(image_to_world(bottom_centre_px[~fit], homography) - world_m[~fit], axis=1)
    assert np.median(error_m) < 0.1
    assert np.percentile(error_m, 90) < 0.2


def test_fit_recovers_an_exact_plane_and_rejects_degenerate_points() -> None:
    homography = camera_homography()
    rng = np.random.default_rng(0)
    image_px = rng.uniform([0, 200], [640, 480], (30, 2))
    world_m = image_to_world(image_px, homography)
    fitted = fit_homography(image_px, world_m)
    np.testing.assert_allclose(image_to_world(image_px, fitted), world_m, atol=1e-6)
    with pytest.raises(HomographyError, match="at least 4"):
        fit_homography(image_px[:3], world_m[:3])
    collinear_px = np.column_stack((np.arange(6.0), np.arange(6.0)))
    with pytest.raises(HomographyError):
        fit_homography(collinear_px, collinear_px)


def test_image_to_world_rejects_points_on_the_horizon() -> None:
    homography = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.01, -1.0]])  # horizon at row 100
    np.testing.assert_allclose(image_to_world(np.array([[10.0, 300.0]]), homography), [[5.0, 150.0]])
    with pytest.raises(HomographyError, match="horizon"):
        image_to_world(np.array([[10.0, 300.0], [50.0, 100.0]]), homography)


def test_reads_the_eth_ucy_homography_files() -> None:
    folder = datasets_root() / "eth_ucy" / "homography"
    files = sorted(folder.glob("*_H.txt"))
    if not files:
        pytest.skip(f"ETH/UCY homography files not found in {folder} (set FEDVRU_DATASETS)")
    for path in files:
        homography = read_homography(path)
        np.testing.assert_array_equal(homography, np.loadtxt(path))
        assert np.isfinite(image_to_world(np.array([[320.0, 240.0]]), homography)).all()


def test_reads_a_written_homography_file(tmp_path: Path) -> None:
    homography = camera_homography()
    path = tmp_path / "camera_H.txt"
    np.savetxt(path, homography)
    path.write_text("\n" + path.read_text() + "\n")  # blank lines are ignored
    np.testing.assert_array_equal(read_homography(path), homography)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("1 0 0\n0 1 0\n", "3 rows"),
        ("1 0 0\n0 1 0\n0 0 1\n0 0 1\n", "3 rows"),
        ("1 0 0 0\n0 1 0\n0 0 1\n", ":1: expected 3 numbers"),
        ("1 0 0\n0 one 0\n0 0 1\n", ":2: non-numeric"),
        ("1 0 0\n0 nan 0\n0 0 1\n", "NaN or infinite"),
        ("1 2 3\n2 4 6\n0 0 1\n", "singular"),
    ],
)
def test_rejects_bad_homography_files(tmp_path: Path, text: str, message: str) -> None:
    path = tmp_path / "bad_H.txt"
    path.write_text(text)
    with pytest.raises(HomographyError, match=message):
        read_homography(path)


def test_missing_homography_file_is_reported(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="nowhere_H.txt"):
        read_homography(tmp_path / "nowhere_H.txt")


# ------------------------------------------------------------------------- gaps and resampling


@pytest.mark.parametrize("camera_fps", [25.0, 30.0, 7.0])
def test_resampling_is_exact_on_linear_motion(camera_fps: float) -> None:
    frames = np.arange(3, 3 + 12 * camera_fps)
    times_s = frames / camera_fps
    start_m, velocity_mps = (2.0, 5.0), (1.3, -0.4)
    (segment,) = resample(times_s, linear_positions(times_s, start_m, velocity_mps), FRAME_RATE_HZ, 1.0)
    grid_times_s = segment.steps * STEP_S
    assert grid_times_s[0] >= times_s[0] - 1e-9 and grid_times_s[0] - STEP_S < times_s[0]
    assert grid_times_s[-1] <= times_s[-1] + 1e-9 and grid_times_s[-1] + STEP_S > times_s[-1]
    np.testing.assert_array_equal(np.diff(segment.steps), 1)
    np.testing.assert_allclose(segment.xy_m, linear_positions(grid_times_s, start_m, velocity_mps), atol=1e-9)


def test_resampling_25_fps_keeps_every_tenth_frame() -> None:
    rng = np.random.default_rng(1)
    frames = np.arange(1, 301)
    xy_m = rng.normal(size=(frames.size, 2))
    (segment,) = resample(frames / 25.0, xy_m, FRAME_RATE_HZ, 1.0)
    np.testing.assert_array_equal(segment.steps * 10, np.arange(10, 301, 10))
    np.testing.assert_allclose(segment.xy_m, xy_m[segment.steps * 10 - 1], atol=1e-12)


def test_interpolation_never_bridges_two_tracks() -> None:
    # Track 1 walks until frame 100; track 2 starts at frame 111 where track 1 would have been.
    start_m, velocity_mps = (1.0, 2.0), (1.2, 0.3)
    first = walker_rows(1, np.arange(1, 101), 25.0, start_m, velocity_mps)
    second = walker_rows(2, np.arange(111, 251), 25.0, start_m, velocity_mps)
    rows = build_trajectory_rows(np.vstack((first, second)), SCALING_HOMOGRAPHY, plain_config(max_gap_s=5.0))
    by_id = {int(i): rows[rows[:, 1] == i, 0] for i in np.unique(rows[:, 1])}
    assert set(by_id) == {1 * SEGMENT_ID_STRIDE, 2 * SEGMENT_ID_STRIDE}
    assert by_id[SEGMENT_ID_STRIDE].max() == 100  # 4.0 s, track 1's last frame
    assert by_id[2 * SEGMENT_ID_STRIDE].min() == 120  # 4.8 s, track 2's first instant
    assert 110 not in rows[:, 0]  # the 4.4 s instant lies between the tracks: nobody is there


def test_long_gap_splits_a_track_and_short_gap_is_filled() -> None:
    start_m, velocity_mps = (0.0, 0.0), (1.0, 0.5)
    frames = np.concatenate((np.arange(1, 101), np.arange(151, 301)))  # 2.04 s without a box
    rows = build_trajectory_rows(
        walker_rows(7, frames, 25.0, start_m, velocity_mps), SCALING_HOMOGRAPHY, plain_config(max_gap_s=1.0)
    )
    assert set(np.unique(rows[:, 1]).tolist()) == {7 * SEGMENT_ID_STRIDE, 7 * SEGMENT_ID_STRIDE + 1}
    assert rows[rows[:, 1] == 7 * SEGMENT_ID_STRIDE, 0].max() == 100
    assert rows[rows[:, 1] == 7 * SEGMENT_ID_STRIDE + 1, 0].min() == 160
    assert not np.isin([110, 120, 130, 140, 150], rows[:, 0]).any()

    frames = np.concatenate((np.arange(1, 101), np.arange(116, 301)))  # 0.64 s without a box
    rows = build_trajectory_rows(
        walker_rows(7, frames, 25.0, start_m, velocity_mps), SCALING_HOMOGRAPHY, plain_config(max_gap_s=1.0)
    )
    np.testing.assert_array_equal(rows[:, 1], 7 * SEGMENT_ID_STRIDE)
    np.testing.assert_array_equal(rows[:, 0], np.arange(10, 301, 10))
    np.testing.assert_allclose(rows[:, 2:], linear_positions(rows[:, 0] / 25.0, start_m, velocity_mps), atol=1e-9)


def test_short_segments_are_dropped_but_keep_their_segment_number() -> None:
    frames = np.concatenate((np.arange(1, 11), np.arange(101, 301)))  # a 0.36 s flicker, then 8 s
    rows = build_trajectory_rows(
        walker_rows(3, frames, 25.0, (0.0, 0.0), (1.0, 0.0)), SCALING_HOMOGRAPHY, plain_config(min_track_s=1.0)
    )
    np.testing.assert_array_equal(np.unique(rows[:, 1]), [3 * SEGMENT_ID_STRIDE + 1])


def test_centroid_ground_point_is_the_box_centre() -> None:
    rows = walker_rows(1, np.arange(1, 6), 25.0, (1.0, 1.0), (1.0, 0.0))
    bottom = tracks_to_world(rows, SCALING_HOMOGRAPHY, plain_config())[1][1]
    centroid = tracks_to_world(rows, SCALING_HOMOGRAPHY, plain_config(ground_point="centroid"))[1][1]
    np.testing.assert_allclose(bottom - centroid, [[0.0, BOX_HEIGHT_PX / 2 * WORLD_PER_PIXEL_M]] * 5, atol=1e-12)


def test_rejects_a_track_with_two_boxes_in_one_frame() -> None:
    rows = walker_rows(4, np.array([1, 2, 2, 3]), 25.0, (0.0, 0.0), (1.0, 0.0))
    with pytest.raises(ValueError, match="track 4 has two boxes in frame 2"):
        tracks_to_world(rows, SCALING_HOMOGRAPHY, plain_config())


def test_no_tracks_give_no_rows_and_no_windows() -> None:
    assert build_trajectory_rows([], SCALING_HOMOGRAPHY, plain_config()).shape == (0, 4)
    assert trajectory_windows(np.empty((0, 6)), SCALING_HOMOGRAPHY, plain_config(), scene="empty") == []


# --------------------------------------------------------------------------------------- smoothing


@pytest.mark.parametrize("method", ["savgol", "rts"])
def test_smoothing_reduces_noise_on_linear_motion_without_bias(method: str) -> None:
    config = TrajectoryConfig(camera_fps=25.0, smoothing=method)
    times_s = np.arange(500) / config.camera_fps
    truth_m = linear_positions(times_s, (3.0, -2.0), (1.4, 0.6))
    np.testing.assert_allclose(smooth(truth_m, config.camera_fps, config), truth_m, atol=1e-3)

    rng = np.random.default_rng(2)
    raw_errors, smoothed_errors = [], []
    for _ in range(10):
        noisy_m = truth_m + rng.normal(0.0, 0.1, truth_m.shape)
        raw_errors.append(noisy_m - truth_m)
        smoothed_errors.append(smooth(noisy_m, config.camera_fps, config) - truth_m)
    raw, smoothed = np.concatenate(raw_errors), np.concatenate(smoothed_errors)
    assert np.sqrt(np.mean(smoothed**2)) < 0.5 * np.sqrt(np.mean(raw**2))
    assert np.all(np.abs(smoothed.mean(axis=0)) < 0.005)


def test_segments_too_short_for_the_window_are_smoothed_within_themselves() -> None:
    config = TrajectoryConfig(camera_fps=25.0)
    xy_m = np.array([[0.0, 0.0], [1.0, 2.0]])
    np.testing.assert_array_equal(smooth(xy_m, config.camera_fps, config), xy_m)  # order 2 passes through 2 points
    line_m = linear_positions(np.arange(8) / 25.0, (0.0, 0.0), (1.0, 1.0))
    np.testing.assert_allclose(smooth(line_m, config.camera_fps, config), line_m, atol=1e-12)


# ------------------------------------------------------------------------------------------ windows


@pytest.mark.parametrize("camera_fps", [25.0, 7.0])
def test_end_to_end_windows_match_the_world_truth(camera_fps: float) -> None:
    homography = camera_homography()
    walkers = {  # track id → first frame, last frame, start (m), velocity (m/s)
        1: (1, 14 * camera_fps, (-4.0, 3.0), (1.2, 0.2)),
        2: (1, 14 * camera_fps, (5.0, 8.0), (-0.9, -0.5)),
        3: (3 * camera_fps, 16 * camera_fps, (0.0, 15.0), (0.3, -1.3)),
    }
    track_rows = [
        TrackRow(int(frame), track_id, *box)
        for track_id, (first, last, start_m, velocity_mps) in walkers.items()
        for frame, box in zip(
            np.arange(first, last + 1),
            boxes_over(linear_positions(np.arange(first, last + 1) / camera_fps, start_m, velocity_mps), homography),
            strict=True,
        )
    ]
    windows = trajectory_windows(track_rows, homography, TrajectoryConfig(camera_fps=camera_fps), scene="street")
    assert windows and {window.scene for window in windows} == {"street"}
    assert any(window.num_agents == 3 for window in windows)
    for window in windows:
        assert window.positions_m.shape == (window.num_agents, SEQ_LEN, 2)
        assert window.positions_m.dtype == np.float32
        assert window.start_frame % 10 == 0
        times_s = window.start_frame / 25.0 + STEP_S * np.arange(SEQ_LEN)  # ETH/UCY frames: 25 a second
        for agent_id, positions_m in zip(window.agent_ids.tolist(), window.positions_m, strict=True):
            track_id, segment_index = divmod(agent_id, SEGMENT_ID_STRIDE)
            assert segment_index == 0
            _, _, start_m, velocity_mps = walkers[track_id]
            np.testing.assert_allclose(positions_m, linear_positions(times_s, start_m, velocity_mps), atol=0.01)


def test_neighbour_radius_splits_windows_into_groups_of_nearby_agents() -> None:
    starts_m = {1: (0.0, 0.0), 2: (1.5, 0.0), 3: (50.0, 0.0), 4: (51.0, 1.0)}
    track_rows = np.vstack(
        [walker_rows(track_id, np.arange(1, 301), 25.0, start_m, (1.0, 0.2)) for track_id, start_m in starts_m.items()]
    )
    everyone = trajectory_windows(track_rows, SCALING_HOMOGRAPHY, plain_config(), scene="s")
    grouped = trajectory_windows(track_rows, SCALING_HOMOGRAPHY, plain_config(neighbour_radius_m=5.0), scene="s")
    assert len(everyone) == 30 - SEQ_LEN + 1  # instants 0.4 … 12 s
    assert all(window.num_agents == 4 for window in everyone)
    assert len(grouped) == 2 * len(everyone)
    for window in grouped:
        assert sorted((window.agent_ids // SEGMENT_ID_STRIDE).tolist()) in ([1, 2], [3, 4])
    # with a radius below the pairs' closest approach, each agent is its own window
    alone = trajectory_windows(track_rows, SCALING_HOMOGRAPHY, plain_config(neighbour_radius_m=1.0), scene="s")
    assert len(alone) == 4 * len(everyone) and all(window.num_agents == 1 for window in alone)


@pytest.mark.parametrize(
    "overrides",
    [
        {"camera_fps": 0.0},
        {"ground_point": "top"},
        {"smoothing": "kalman"},
        {"max_gap_s": 0.01},
        {"savgol_order": 0},
        {"savgol_window_s": 0.05},
        {"rts_measurement_std_m": 0.0},
        {"min_track_s": -1.0},
        {"neighbour_radius_m": 0.0},
    ],
)
def test_config_rejects_bad_values(overrides: dict[str, object]) -> None:
    with pytest.raises(ValueError):
        TrajectoryConfig(**{"camera_fps": 25.0, **overrides})
