"""The social-force crowd simulator: format, determinism, physical plausibility, domain contrasts."""

from __future__ import annotations

from functools import cache
from pathlib import Path

import numpy as np
import pytest

from fedvru.common.data.ethucy import read_ethucy_file, windows_from_rows
from fedvru.common.data.synthetic import DOMAINS, FRAME_STEP, crowd_spec, simulate_crowd, write_synthetic_scenes
from fedvru.common.data.windows import FRAME_RATE_HZ

DURATION_S = 120.0
SEED = 3


@cache
def _scene(domain: str) -> np.ndarray:
    return simulate_crowd(domain, DURATION_S, SEED)


def _speeds_mps(rows: np.ndarray) -> np.ndarray:
    """Speeds between consecutive samples of the same agent."""
    order = np.lexsort((rows[:, 0], rows[:, 1]))
    ordered = rows[order]
    same_agent = (np.diff(ordered[:, 1]) == 0) & (np.diff(ordered[:, 0]) == FRAME_STEP)
    steps_m = np.linalg.norm(np.diff(ordered[:, 2:], axis=0), axis=1)
    return steps_m[same_agent] * FRAME_RATE_HZ


def _velocities_mps(rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Positions and velocities (to the next sample) of every sample that has a successor."""
    order = np.lexsort((rows[:, 0], rows[:, 1]))
    ordered = rows[order]
    same_agent = (np.diff(ordered[:, 1]) == 0) & (np.diff(ordered[:, 0]) == FRAME_STEP)
    velocities = np.diff(ordered[:, 2:], axis=0) * FRAME_RATE_HZ
    return ordered[:-1][same_agent, 2:], velocities[same_agent]


def _last_rows(rows: np.ndarray) -> np.ndarray:
    """Each agent's last sample (rows are sorted by frame)."""
    _, index_from_end = np.unique(rows[::-1, 1], return_index=True)
    return rows[rows.shape[0] - 1 - index_from_end]


def _mean_density_per_m2(domain: str) -> float:
    rows = _scene(domain)
    _, counts = np.unique(rows[:, 0], return_counts=True)
    return float(counts.mean()) / crowd_spec(domain).area_size_m2


def test_domains_cover_the_required_kinds() -> None:
    assert {"plaza", "crosswalk", "sidewalk", "campus"} <= set(DOMAINS)


def test_unknown_domain_lists_the_known_ones() -> None:
    with pytest.raises(ValueError, match=r"plaza.*crosswalk.*sidewalk.*campus"):
        simulate_crowd("autobahn", 10.0, 0)


@pytest.mark.parametrize("domain", DOMAINS)
def test_output_follows_the_ethucy_layout(domain: str) -> None:
    rows = _scene(domain)
    assert rows.shape[1] == 4
    assert rows.dtype == np.float64
    assert np.all(np.isfinite(rows))
    order = np.lexsort((rows[:, 1], rows[:, 0]))
    np.testing.assert_array_equal(order, np.arange(rows.shape[0]))
    frames = np.unique(rows[:, 0])
    np.testing.assert_array_equal(frames, FRAME_STEP * np.arange(int(DURATION_S * FRAME_RATE_HZ)))
    keys = rows[:, 0] * 1e6 + rows[:, 1]
    assert np.unique(keys).size == rows.shape[0]
    np.testing.assert_array_equal(np.unique(rows[:, 1]), np.arange(1, np.unique(rows[:, 1]).size + 1))
    assert len(windows_from_rows(rows, domain)) > 0


@pytest.mark.parametrize("domain", DOMAINS)
def test_agents_arrive_and_leave_during_the_scene(domain: str) -> None:
    rows = _scene(domain)
    ids, first_index = np.unique(rows[:, 1], return_index=True)
    arrivals = int(np.sum(rows[first_index, 0] > 0))
    departures = int(np.sum(_last_rows(rows)[:, 0] < rows[-1, 0]))
    _, counts = np.unique(rows[:, 0], return_counts=True)
    assert arrivals > 10
    assert departures > 10
    assert ids.size > 2 * counts.mean()


def test_same_seed_same_scene_other_seed_other_scene() -> None:
    first = simulate_crowd("crosswalk", 20.0, 11)
    np.testing.assert_array_equal(first, simulate_crowd("crosswalk", 20.0, 11))
    other = simulate_crowd("crosswalk", 20.0, 12)
    assert first.shape != other.shape or not np.array_equal(first, other)


@pytest.mark.parametrize("domain", DOMAINS)
def test_agents_do_not_walk_through_each_other(domain: str) -> None:
    rows = _scene(domain)
    frame_starts = np.flatnonzero(np.diff(rows[:, 0], prepend=-1.0))
    close_pairs = near_pairs = num_pairs = 0
    for positions_m in np.split(rows[:, 2:], frame_starts[1:]):
        offsets_m = positions_m[:, None] - positions_m[None]
        distances_m = np.linalg.norm(offsets_m, axis=-1)[np.triu_indices(len(positions_m), 1)]
        num_pairs += distances_m.size
        close_pairs += int(np.sum(distances_m < 0.3))
        near_pairs += int(np.sum(distances_m < 1.5))
    assert near_pairs > 0.001 * num_pairs  # agents do interact
    assert close_pairs <= 0.001 * num_pairs


@pytest.mark.parametrize("domain", DOMAINS)
def test_agents_stay_within_the_area(domain: str) -> None:
    rows = _scene(domain)
    x_min, y_min, x_max, y_max = crowd_spec(domain).area_m
    assert np.all((rows[:, 2] >= x_min) & (rows[:, 2] <= x_max))
    assert np.all((rows[:, 3] >= y_min) & (rows[:, 3] <= y_max))


def test_sidewalk_walls_hold_agents_leave_through_the_ends() -> None:
    rows = _scene("sidewalk")
    length_m = crowd_spec("sidewalk").area_m[2]
    last_rows = _last_rows(rows)
    departed = last_rows[last_rows[:, 0] < rows[-1, 0]]
    assert departed.shape[0] > 20
    assert np.all((departed[:, 2] < 2.0) | (departed[:, 2] > length_m - 2.0))


def test_campus_is_faster_and_sidewalk_denser_than_plaza() -> None:
    plaza_speeds, campus_speeds = _speeds_mps(_scene("plaza")), _speeds_mps(_scene("campus"))
    assert campus_speeds.mean() > 1.5 * plaza_speeds.mean()
    assert np.percentile(campus_speeds, 95) > 3.5  # cyclists
    assert np.percentile(plaza_speeds, 99) < 2.5  # walkers only
    assert _mean_density_per_m2("sidewalk") > 4.0 * _mean_density_per_m2("plaza")


def test_crosswalk_flows_are_orthogonal_and_keep_to_the_zebra() -> None:
    rows = _scene("crosswalk")
    positions_m, velocities_mps = _velocities_mps(rows)
    moving = np.linalg.norm(velocities_mps, axis=1) > 0.5
    on_road = (positions_m[:, 1] > 9.0) & (positions_m[:, 1] < 15.0)
    along_sidewalk = ~on_road & ((positions_m[:, 0] < 12.0) | (positions_m[:, 0] > 28.0))
    crossing_abs = np.abs(velocities_mps[moving & on_road])
    walking_abs = np.abs(velocities_mps[moving & along_sidewalk])
    assert crossing_abs.shape[0] > 100
    assert walking_abs.shape[0] > 100
    assert crossing_abs[:, 1].mean() > 3.0 * crossing_abs[:, 0].mean()
    assert walking_abs[:, 0].mean() > 4.0 * walking_abs[:, 1].mean()
    road_rows = rows[(rows[:, 3] > 8.5) & (rows[:, 3] < 15.5)]
    assert np.all((road_rows[:, 2] > 17.0) & (road_rows[:, 2] < 23.0))


def test_crosswalk_signal_empties_the_road_during_red() -> None:
    rows = _scene("crosswalk")
    frames = np.unique(rows[:, 0])
    road_frames = np.unique(rows[(rows[:, 3] > 8.5) & (rows[:, 3] < 15.5), 0])
    occupied_fraction = road_frames.size / frames.size
    assert 0.2 < occupied_fraction < 0.8


def test_write_synthetic_scenes_writes_one_readable_file_per_domain(tmp_path: Path) -> None:
    paths = write_synthetic_scenes(tmp_path / "scenes", ("plaza", "campus"), 20.0, 5)
    assert [path.name for path in paths] == ["plaza.txt", "campus.txt"]
    for domain, path in zip(("plaza", "campus"), paths, strict=True):
        expected = simulate_crowd(domain, 20.0, 5)
        read_back = read_ethucy_file(path)
        np.testing.assert_array_equal(read_back[:, :2], expected[:, :2])
        np.testing.assert_allclose(read_back[:, 2:], expected[:, 2:], atol=1e-6)
