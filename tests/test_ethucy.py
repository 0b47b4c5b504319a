"""ETH/UCY reading, writing and windowing, checked against the published constant-velocity figures."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from fedvru.common.data.ethucy import (
    TrajectoryFileError,
    infer_frame_step,
    load_ethucy_dir,
    read_ethucy_file,
    windows_from_rows,
    write_ethucy_file,
)
from fedvru.common.data.windows import OBS_LEN, PRED_LEN, SEQ_LEN, SceneWindow

from conftest import datasets_root

# Constant-velocity ADE/FDE (m) over all agents of all windows of each scene's test files.
CONSTANT_VELOCITY_ADE_FDE_M = {
    "eth": (1.08, 2.28),
    "hotel": (0.32, 0.61),
    "univ": (0.52, 1.17),
    "zara1": (0.43, 0.95),
    "zara2": (0.32, 0.72),
}


def _track(ped_id: int, first_frame: int, num_frames: int, frame_step: int = 10) -> np.ndarray:
    frames = first_frame + frame_step * np.arange(num_frames)
    return np.column_stack(
        (
            frames,
            np.full(num_frames, ped_id),
            0.5 * np.arange(num_frames) + ped_id,
            np.full(num_frames, -ped_id),
        )
    ).astype(np.float64)


def _reference_windows(rows: np.ndarray, frame_step: float) -> dict[float, dict[int, np.ndarray]]:
    """Start frame -> {agent id -> (SEQ_LEN, 2) track}, by the obvious dictionary lookups."""
    by_key = {(frame, int(ped_id)): (x, y) for frame, ped_id, x, y in rows.tolist()}
    ids = {int(ped_id) for ped_id in rows[:, 1]}
    windows: dict[float, dict[int, np.ndarray]] = {}
    for start in np.unique(rows[:, 0]).tolist():
        frames = [start + k * frame_step for k in range(SEQ_LEN)]
        tracks = {
            ped_id: np.array([by_key[(frame, ped_id)] for frame in frames])
            for ped_id in ids
            if all((frame, ped_id) in by_key for frame in frames)
        }
        if tracks:
            windows[start] = tracks
    return windows


def _as_mapping(windows: list[SceneWindow]) -> dict[float, dict[int, np.ndarray]]:
    return {
        window.start_frame: dict(
            zip(window.agent_ids.tolist(), window.positions_m.astype(np.float64), strict=True)
        )
        for window in windows
    }


def test_read_accepts_float_frames_and_any_whitespace(tmp_path: Path) -> None:
    path = tmp_path / "scene.txt"
    path.write_text("780.0\t1.0\t8.46\t3.59\n790 1   9.57 \t 3.79\n\n800.0 2.0 -1.5e1 0\n")
    expected = np.array([[780, 1, 8.46, 3.59], [790, 1, 9.57, 3.79], [800, 2, -15.0, 0.0]])
    rows = read_ethucy_file(path)
    assert rows.dtype == np.float64
    np.testing.assert_array_equal(rows, expected)


@pytest.mark.parametrize(
    ("content", "problem"),
    [
        ("0 1 2.0 3.0\n10 1 2.0\n", "expected 4 columns"),
        ("0 1 2.0 3.0\n10 1 2.0 3.0 4.0\n", "expected 4 columns"),
        ("0 1 2.0 3.0\n10 one 2.0 3.0\n", "non-numeric"),
        ("0 1 2.0 3.0\n10 1 nan 3.0\n", "NaN or infinite"),
        ("0 1 2.0 3.0\n10 1 2.0 inf\n", "NaN or infinite"),
    ],
)
def test_read_rejects_bad_lines_naming_file_and_line(tmp_path: Path, content: str, problem: str) -> None:
    path = tmp_path / "bad.txt"
    path.write_text(content)
    with pytest.raises(TrajectoryFileError, match=problem) as error:
        read_ethucy_file(path)
    assert f"{path}:2:" in str(error.value)


def test_read_missing_file_raises_file_not_found(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match=r"missing\.txt"):
        read_ethucy_file(tmp_path / "missing.txt")


def test_write_then_read_round_trips(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    rows = np.column_stack(
        (np.repeat(np.arange(50) * 10.0, 3), np.tile([1.0, 2.0, 7.0], 50), rng.normal(0, 20, (150, 2)))
    )
    path = tmp_path / "nested" / "scene.txt"
    write_ethucy_file(path, rows)
    first_line = path.read_text().splitlines()[0]
    assert first_line.split("\t")[:2] == ["0.0", "1.0"]
    read_back = read_ethucy_file(path)
    np.testing.assert_array_equal(read_back[:, :2], rows[:, :2])
    np.testing.assert_allclose(read_back[:, 2:], rows[:, 2:], rtol=0, atol=5e-7)


@pytest.mark.parametrize("rows", [np.zeros((3, 3)), np.array([[0.0, 1.0, np.nan, 0.0]])])
def test_write_rejects_malformed_rows(tmp_path: Path, rows: np.ndarray) -> None:
    with pytest.raises(TrajectoryFileError):
        write_ethucy_file(tmp_path / "out.txt", rows)


def test_frame_step_is_the_most_common_gap() -> None:
    frames = np.array([0, 6, 12, 18, 60, 66, 66, 72, 200], dtype=np.float64)
    assert infer_frame_step(frames) == 6.0
    with pytest.raises(TrajectoryFileError):
        infer_frame_step(np.array([5.0, 5.0]))


def test_windows_keep_exactly_the_fully_present_agents() -> None:
    gappy = _track(2, 0, SEQ_LEN + 5)
    rows = np.concatenate(
        (
            _track(1, 0, SEQ_LEN + 5),  # present for 6 windows
            np.delete(gappy, 2, axis=0),  # misses frame 20: only windows from frame 30 on keep it
            _track(3, 30, SEQ_LEN),  # exactly one window, starting at frame 30
        )
    )
    windows = windows_from_rows(rows[::-1], scene="toy")  # row order must not matter
    assert [window.start_frame for window in windows] == [0.0, 10.0, 20.0, 30.0, 40.0, 50.0]
    assert [window.agent_ids.tolist() for window in windows] == [[1], [1], [1], [1, 2, 3], [1, 2], [1, 2]]
    window = windows[3]
    assert window.scene == "toy"
    assert window.agent_ids.dtype == np.int64
    assert window.positions_m.dtype == np.float32
    assert window.positions_m.shape == (3, SEQ_LEN, 2)
    np.testing.assert_allclose(window.positions_m[0], _track(1, 0, SEQ_LEN + 5)[3 : 3 + SEQ_LEN, 2:])
    np.testing.assert_allclose(window.positions_m[1], gappy[3 : 3 + SEQ_LEN, 2:])
    np.testing.assert_allclose(window.positions_m[2], _track(3, 30, SEQ_LEN)[:, 2:])


def test_windows_never_bridge_a_recording_gap() -> None:
    before = _track(1, 0, 12, frame_step=6)
    after = _track(1, 12 * 6 + 60, 30, frame_step=6)  # 10 frames missing in the middle
    windows = windows_from_rows(np.concatenate((before, after)), scene="gap")
    assert len(windows) == 30 - SEQ_LEN + 1
    assert all(window.start_frame >= after[0, 0] for window in windows)
    assert windows[1].start_frame - windows[0].start_frame == 6.0


def test_windows_match_a_reference_cut_of_random_presence() -> None:
    rng = np.random.default_rng(7)
    present = rng.random((120, 15)) < 0.9  # (frame, agent)
    present[40:44] = False  # a gap in the whole recording
    frame_index, agent = np.nonzero(present)
    rows = np.column_stack((frame_index * 10.0 + 100.0, agent + 1.0, rng.normal(size=(frame_index.size, 2))))
    windows = windows_from_rows(rows, scene="random")
    expected = _reference_windows(rows, 10.0)
    assert len(windows) > 10
    got = _as_mapping(windows)
    assert got.keys() == expected.keys()
    for start, tracks in expected.items():
        assert got[start].keys() == tracks.keys()
        for ped_id, track in tracks.items():
            np.testing.assert_allclose(got[start][ped_id], track, atol=1e-6)


@pytest.mark.parametrize(
    ("rows", "problem"),
    [
        (np.concatenate((_track(1, 0, SEQ_LEN), _track(1, 50, 1))), "twice"),
        (np.concatenate((_track(1, 0, SEQ_LEN), _track(2, 5, 1), _track(3, 0, SEQ_LEN))), "grid"),
        (
            np.concatenate((_track(1, 0, SEQ_LEN), _track(2, 0, SEQ_LEN) + np.array([0, 0.5, 0, 0]))),
            "integers",
        ),
    ],
)
def test_windows_reject_inconsistent_rows(rows: np.ndarray, problem: str) -> None:
    with pytest.raises(TrajectoryFileError, match=problem):
        windows_from_rows(rows, scene="broken")


def test_too_short_scene_has_no_windows() -> None:
    assert windows_from_rows(_track(1, 0, SEQ_LEN - 1), scene="short") == []
    assert windows_from_rows(np.zeros((0, 4)), scene="empty") == []


def test_windowing_a_large_scene_counts_every_full_window() -> None:
    rng = np.random.default_rng(1)
    num_agents = 2000
    starts = rng.integers(0, 2000, num_agents)
    lengths = rng.integers(10, 90, num_agents)
    rows = np.concatenate(
        [
            _track(ped_id + 1, 10 * int(start), int(length))
            for ped_id, (start, length) in enumerate(zip(starts, lengths, strict=True))
        ]
    )
    assert rows.shape[0] > 90_000
    windows = windows_from_rows(rows, scene="large")
    assert sum(window.num_agents for window in windows) == int(np.maximum(lengths - SEQ_LEN + 1, 0).sum())


def test_load_dir_reads_txt_files_sorted_with_stem_as_scene(tmp_path: Path) -> None:
    write_ethucy_file(tmp_path / "b_scene.txt", _track(1, 0, SEQ_LEN))
    write_ethucy_file(tmp_path / "a_scene.txt", _track(4, 0, SEQ_LEN + 1))
    (tmp_path / "notes.md").write_text("not a trajectory file")
    windows = load_ethucy_dir(tmp_path)
    assert [window.scene for window in windows] == ["a_scene", "a_scene", "b_scene"]


def test_load_dir_missing_or_empty_folder_raises(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="not found"):
        load_ethucy_dir(tmp_path / "nowhere")
    with pytest.raises(FileNotFoundError, match=r"no \*\.txt"):
        load_ethucy_dir(tmp_path)


@pytest.mark.parametrize("scene", sorted(CONSTANT_VELOCITY_ADE_FDE_M))
def test_constant_velocity_matches_published_figures(scene: str) -> None:
    test_folder = datasets_root() / "eth_ucy" / scene / "test"
    if not test_folder.is_dir():
        pytest.skip(
            f"ETH/UCY test split not found at {test_folder} (set FEDVRU_DATASETS to the datasets root)"
        )
    tracks_m = np.concatenate([window.positions_m for window in load_ethucy_dir(test_folder)]).astype(
        np.float64
    )
    velocity_m = tracks_m[:, OBS_LEN - 1] - tracks_m[:, OBS_LEN - 2]
    predicted_m = (
        tracks_m[:, OBS_LEN - 1, None] + np.arange(1, PRED_LEN + 1)[None, :, None] * velocity_m[:, None]
    )
    errors_m = np.linalg.norm(predicted_m - tracks_m[:, OBS_LEN:], axis=-1)
    ade_m, fde_m = CONSTANT_VELOCITY_ADE_FDE_M[scene]
    assert round(float(errors_m.mean()), 2) == ade_m
    assert round(float(errors_m[:, -1].mean()), 2) == fde_m
