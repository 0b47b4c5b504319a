"""SDD loader: box centre to metres, resampling, lost filtering, labels, a vehicle's shard, errors, real data."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from fedvru.common.data.datasets import DatasetProvider, EmptyShardError
from fedvru.common.data.sdd import (
    SddError,
    load_sdd_video,
    read_sdd_annotations,
    read_sdd_video,
    sdd_scale,
    sdd_shard,
)
from fedvru.common.data.windows import FRAME_RATE_HZ, SEQ_LEN

from conftest import datasets_root

SCALE_M_PER_PX = 0.05
SCALES_YAML = f"""\
fixture:
   video0:
      scale: {SCALE_M_PER_PX}
      certainty: 1.0
other:
   video3:
      scale: 0.04
      certainty: 0.9
"""
BOX_SIZE_PX = 20


def _line(track_id: int, frame: int, x_px: int, y_px: int, label: str, lost: int = 0, occluded: int = 0) -> str:
    """A box of ``BOX_SIZE_PX`` whose top-left corner is at ``(x_px, y_px)``; interpolated like most SDD rows."""
    xmax, ymax = x_px + BOX_SIZE_PX, y_px + BOX_SIZE_PX
    return f'{track_id} {x_px} {y_px} {xmax} {ymax} {frame} {lost} {occluded} 1 "{label}"\n'


def _walker_lines(track_id: int, label: str, num_frames: int, px_per_frame: int) -> list[str]:
    """An agent moving right at a constant speed for ``num_frames`` video frames from frame 0."""
    return [_line(track_id, frame, 100 + px_per_frame * frame, 200, label) for frame in range(num_frames)]


def _write_video(root: Path, lines: list[str], scene: str = "fixture", video: str = "video0") -> Path:
    (root / "estimated_scales.yaml").write_text(SCALES_YAML, encoding="utf-8")
    path = root / scene / video / "annotations.txt"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("".join(lines), encoding="utf-8")
    return path


def test_box_centre_in_metres_with_image_y_negated(tmp_path: Path) -> None:
    path = _write_video(tmp_path, ['7 10 20 30 60 0 0 0 0 "Pedestrian"\n'])
    tracks = read_sdd_annotations(path, metres_per_pixel=0.5)
    np.testing.assert_allclose(tracks.rows, [[0.0, 7.0, 0.5 * 20.0, -0.5 * 40.0]])
    assert tracks.labels_by_id == {7: "Pedestrian"}


def test_keeps_every_twelfth_frame_and_drops_lost_boxes(tmp_path: Path) -> None:
    lines = _walker_lines(1, "Biker", num_frames=49, px_per_frame=1)
    lines[24] = _line(1, 24, 124, 200, "Biker", lost=1)
    lines[36] = _line(1, 36, 136, 200, "Biker", occluded=1)
    tracks = read_sdd_annotations(_write_video(tmp_path, lines), SCALE_M_PER_PX)
    np.testing.assert_array_equal(tracks.rows[:, 0], [0.0, 12.0, 36.0, 48.0])
    np.testing.assert_allclose(tracks.rows[:, 2], (np.array([0, 12, 36, 48]) + 100 + BOX_SIZE_PX / 2) * SCALE_M_PER_PX)


def test_labels_only_for_tracks_that_keep_rows_and_class_selection(tmp_path: Path) -> None:
    lines = [
        _line(1, 0, 0, 0, "Pedestrian"),
        _line(2, 0, 50, 0, "Biker"),
        _line(3, 12, 90, 0, "Cart", lost=1),
        _line(4, 5, 90, 0, "Skater"),
    ]
    tracks = read_sdd_annotations(_write_video(tmp_path, lines), SCALE_M_PER_PX)
    assert tracks.labels_by_id == {1: "Pedestrian", 2: "Biker"}
    bikers = tracks.select(["Biker"])
    assert bikers.labels_by_id == {2: "Biker"}
    np.testing.assert_array_equal(bikers.rows[:, 1], [2.0])
    assert tracks.select(None) is tracks
    with pytest.raises(SddError, match=r"unknown SDD classes \['Cyclist'\]"):
        tracks.select(["Biker", "Cyclist"])


@pytest.mark.parametrize(
    ("bad_line", "message"),
    [
        ('1 0 0 10 10 0 0 0 "Biker"\n', "expected 10 fields"),
        ('1 0 0 10.5 10 0 0 0 0 "Biker"\n', "must be integers"),
        ("1 0 0 10 10 0 0 0 0 Biker\n", "quoted name"),
        ('1 20 0 10 10 0 0 0 0 "Biker"\n', "corners out of order"),
        ('1 0 0 10 10 0 2 0 0 "Biker"\n', "lost/occluded/generated 0 or 1"),
        ('1 0 0 10 10 12 0 0 0 "Pedestrian"\n', "track 1 is 'Pedestrian' here but 'Biker' before"),
    ],
)
def test_bad_line_names_file_and_line(tmp_path: Path, bad_line: str, message: str) -> None:
    path = _write_video(tmp_path, [_line(1, 0, 0, 0, "Biker"), "\n", bad_line])
    with pytest.raises(ValueError, match=message) as error:
        read_sdd_annotations(path, SCALE_M_PER_PX)
    assert f"{path}:3:" in str(error.value)


def test_missing_file_and_bad_scale_are_rejected(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="SDD annotation file not found"):
        read_sdd_annotations(tmp_path / "none.txt", SCALE_M_PER_PX)
    path = _write_video(tmp_path, [_line(1, 0, 0, 0, "Biker")])
    with pytest.raises(SddError, match="metres_per_pixel must be positive"):
        read_sdd_annotations(path, 0.0)


def test_scale_lookup_and_its_errors(tmp_path: Path) -> None:
    _write_video(tmp_path, [])
    scales = tmp_path / "estimated_scales.yaml"
    assert sdd_scale(scales, "fixture", "video0") == SCALE_M_PER_PX
    with pytest.raises(SddError, match=r"unknown SDD scene 'nowhere'; known: \['fixture', 'other'\]"):
        sdd_scale(scales, "nowhere", "video0")
    with pytest.raises(SddError, match=r"unknown video 'video1' of scene 'other'; known: \['video3'\]"):
        sdd_scale(scales, "other", "video1")
    scales.write_text("fixture:\n  video0:\n    certainty: 1.0\n", encoding="utf-8")
    with pytest.raises(SddError, match="has no positive 'scale' entry"):
        sdd_scale(scales, "fixture", "video0")
    with pytest.raises(FileNotFoundError, match="SDD scale file not found"):
        sdd_scale(tmp_path / "missing.yaml", "fixture", "video0")


def test_windows_carry_labels_speeds_and_class_filter(tmp_path: Path) -> None:
    num_frames = (SEQ_LEN + 1) * 12
    _write_video(tmp_path, _walker_lines(1, "Pedestrian", num_frames, 1) + _walker_lines(2, "Biker", num_frames, 3))
    windows = load_sdd_video(tmp_path, "fixture", "video0")
    assert [window.start_frame for window in windows] == [0.0, 12.0]
    assert all(window.agent_labels == ("Pedestrian", "Biker") for window in windows)
    assert windows[0].scene == "sdd-fixture-video0"
    step_m = np.linalg.norm(np.diff(windows[0].positions_m, axis=1), axis=2)
    np.testing.assert_allclose(step_m * FRAME_RATE_HZ, [[1.5] * (SEQ_LEN - 1), [4.5] * (SEQ_LEN - 1)], rtol=1e-5)
    bikers = load_sdd_video(tmp_path, "fixture", "video0", classes=("Biker",))
    assert [window.agent_labels for window in bikers] == [("Biker",), ("Biker",)]


def test_shard_is_a_provider_split_by_track_with_labels(tmp_path: Path) -> None:
    num_frames = 10 * 30  # 10 s: too short for a time split, enough for windows of every agent
    lines = [line for track in range(5) for line in _walker_lines(track, "Biker", num_frames, 1 + track)]
    _write_video(tmp_path, lines + _walker_lines(9, "Pedestrian", num_frames, 1))
    provider = sdd_shard(tmp_path, 0, 1, classes=["Biker"])
    assert isinstance(provider, DatasetProvider)
    assert provider.domain == "sdd"
    train, test = provider.train_windows(), provider.test_windows()
    train_ids = {int(agent) for window in train for agent in window.agent_ids}
    test_ids = {int(agent) for window in test for agent in window.agent_ids}
    assert (len(train_ids), len(test_ids)) == (4, 1) and not train_ids & test_ids
    assert {label for window in train + test for label in window.agent_labels or ()} == {"Biker"}


def test_shard_rejects_a_video_without_scale_early_and_too_few_agents_on_use(tmp_path: Path) -> None:
    _write_video(tmp_path, _walker_lines(1, "Pedestrian", 30 * 30, 1))
    _write_video(tmp_path, [], scene="fixture", video="video9")
    with pytest.raises(SddError, match="unknown video 'video9'"):
        sdd_shard(tmp_path, 0, 1)
    (tmp_path / "fixture" / "video9" / "annotations.txt").unlink()
    with pytest.raises(EmptyShardError, match=r"SDD .* \(Pedestrian\) yields no test window"):
        sdd_shard(tmp_path, 0, 1).test_windows()


def test_real_death_circle_has_faster_bikers_than_pedestrians() -> None:
    root = datasets_root() / "sdd"
    if not (root / "deathCircle" / "video2" / "annotations.txt").is_file():
        pytest.skip(f"SDD deathCircle/video2 not found under {root} (set FEDVRU_DATASETS to the shared datasets)")
    assert sdd_scale(root / "estimated_scales.yaml", "deathCircle", "video2") == pytest.approx(0.03948382)
    windows = load_sdd_video(root, "deathCircle", "video2", classes=("Pedestrian", "Biker"))
    assert windows
    speeds_m_s: dict[str, list[float]] = {"Pedestrian": [], "Biker": []}
    for window in windows:
        mean_speeds = np.linalg.norm(np.diff(window.positions_m, axis=1), axis=2).mean(axis=1) * FRAME_RATE_HZ
        for label, speed in zip(window.agent_labels or (), mean_speeds.tolist(), strict=True):
            speeds_m_s[label].append(speed)
    pedestrian_m_s, biker_m_s = np.mean(speeds_m_s["Pedestrian"]), np.mean(speeds_m_s["Biker"])
    assert 0.5 < pedestrian_m_s < 2.0
    assert 1.5 < biker_m_s < 8.0
    assert biker_m_s > 1.5 * pedestrian_m_s
    assert read_sdd_video(root, "deathCircle", "video2", ("Biker",)).labels_by_id
