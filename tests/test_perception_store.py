"""The vehicle's on-disk trajectory store: bounded by age and size, kept across restarts, corrupt files quarantined."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pytest

from fedvru.perception.store import StoreFileError, StoreLimits, TrajectoryStore

DAY_S = 86400.0
ROOMY = StoreLimits(max_age_s=DAY_S, max_bytes=1 << 20)


class Clock:
    """Wall-clock seconds a test moves by hand."""

    def __init__(self, now_s: float = 1.7e9) -> None:
        self.now_s = now_s

    def __call__(self) -> float:
        return self.now_s


def batch(trajectory_id: int, steps: int = 20) -> tuple[np.ndarray, dict[int, str]]:
    """One walker's ETH/UCY rows, 2.5 Hz instants numbered 10 apart, and its label."""
    frames = 10.0 * np.arange(steps)
    rows = np.column_stack((frames, np.full(steps, trajectory_id), 0.5 * np.arange(steps), np.zeros(steps)))
    return rows, {trajectory_id: "pedestrian"}


def stored_ids(store: TrajectoryStore) -> set[int]:
    _, recordings = store.recordings()
    return {int(tid) for recording in recordings for tid in np.unique(recording.rows[:, 1])}


def test_batches_survive_a_restart_merged_per_scene(tmp_path: Path) -> None:
    clock = Clock()
    store = TrajectoryStore(tmp_path / "store", ROOMY, clock)
    store.add("cam-a", *batch(1000))
    clock.now_s += 1
    store.add("cam-a", *batch(2000))
    store.add("cam-b", *batch(1000))
    reopened = TrajectoryStore(tmp_path / "store", ROOMY, clock)
    generation, recordings = reopened.recordings()
    by_scene = {recording.scene: recording for recording in recordings}
    assert set(by_scene) == {"cam-a", "cam-b"}
    assert set(np.unique(by_scene["cam-a"].rows[:, 1])) == {1000, 2000}
    assert by_scene["cam-a"].labels_by_id == {1000: "pedestrian", 2000: "pedestrian"}
    np.testing.assert_array_equal(by_scene["cam-b"].rows, batch(1000)[0])
    assert reopened.size_bytes == store.size_bytes > 0


def test_batches_older_than_the_age_bound_are_deleted(tmp_path: Path) -> None:
    clock = Clock()
    store = TrajectoryStore(tmp_path, StoreLimits(max_age_s=60.0, max_bytes=1 << 20), clock)
    store.add("cam", *batch(1000))
    clock.now_s += 50
    store.add("cam", *batch(2000))
    generation, _ = store.recordings()
    clock.now_s += 20  # the first is 70 s old now, the second 20 s
    assert stored_ids(store) == {2000}
    assert store.recordings()[0] != generation  # the splits are cut anew
    assert len(list(tmp_path.glob("*.json"))) == 1
    clock.now_s += DAY_S
    assert TrajectoryStore(tmp_path, StoreLimits(max_age_s=60.0, max_bytes=1 << 20), clock).recordings()[1] == []


def test_the_oldest_batches_go_beyond_the_size_bound(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    clock = Clock()
    probe = TrajectoryStore(tmp_path / "probe", ROOMY, clock)
    probe.add("cam", *batch(1000))
    one_batch_bytes = probe.size_bytes
    store = TrajectoryStore(tmp_path / "store", StoreLimits(max_age_s=DAY_S, max_bytes=int(2.5 * one_batch_bytes)), clock)
    for index in range(1, 6):
        clock.now_s += 1
        store.add("cam", *batch(1000 * index))
        assert store.size_bytes <= 2.5 * one_batch_bytes
    assert stored_ids(store) == {4000, 5000}
    tiny = TrajectoryStore(tmp_path / "tiny", StoreLimits(max_age_s=DAY_S, max_bytes=10), clock)
    with caplog.at_level(logging.WARNING):
        tiny.add("cam", *batch(1000))
    assert "exceeds max_bytes = 10" in caplog.text and stored_ids(tiny) == set()


def test_a_corrupt_file_is_quarantined_with_a_warning_naming_it(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    clock = Clock()
    store = TrajectoryStore(tmp_path, ROOMY, clock)
    store.add("cam", *batch(1000))
    clock.now_s += 1
    store.add("cam", *batch(2000))
    newest = max(tmp_path.glob("*.json"))
    newest.write_bytes(newest.read_bytes()[:40])  # a disk that lost the end of it
    (tmp_path / f".{newest.name}.tmp-123-456").write_bytes(b"{")  # a write the vehicle died in
    (tmp_path / "notes.txt").write_text("not the store's")
    with caplog.at_level(logging.WARNING):
        reopened = TrajectoryStore(tmp_path, ROOMY, clock)
    assert f"quarantined {newest}" in caplog.text and "not JSON" in caplog.text
    assert "ignoring notes.txt" in caplog.text
    assert stored_ids(reopened) == {1000}
    assert newest.with_name(newest.name + ".corrupt").is_file() and not newest.exists()
    assert not list(tmp_path.glob(".*.tmp-*"))
    clock.now_s += 2 * DAY_S  # a quarantined file ages out like the others, so it cannot fill the disk
    reopened.recordings()
    assert sorted(path.name for path in tmp_path.iterdir()) == ["notes.txt"]


def test_bad_batches_and_limits_are_clear_errors(tmp_path: Path) -> None:
    store = TrajectoryStore(tmp_path / "store", ROOMY)
    rows, labels = batch(1000)
    with pytest.raises(StoreFileError, match=r"trajectories \[1000\] have no label"):
        store.add("cam", rows, {})
    with pytest.raises(StoreFileError, match="finite"):
        store.add("cam", rows[:, :3], labels)
    with pytest.raises(ValueError, match="max_age_s must be positive"):
        StoreLimits(max_age_s=0.0, max_bytes=1)
    with pytest.raises(ValueError, match="max_bytes must be positive"):
        StoreLimits(max_age_s=1.0, max_bytes=0)
    (tmp_path / "file").write_text("")
    with pytest.raises(ValueError, match="is not a folder"):
        TrajectoryStore(tmp_path / "file", ROOMY)
