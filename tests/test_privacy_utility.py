"""The privacy-utility benchmark's fleets: vehicles sharing scenes or recordings, each holding the pedestrians
dealt to it, so that a fleet of thousands costs one simulation per scene and no pedestrian is in two vehicles."""

from __future__ import annotations

import sys
from pathlib import Path
from unittest import mock

import numpy as np
import pytest

import fedvru.common.data.datasets as datasets
from fedvru.common.data.datasets import (
    PedestrianShare,
    synthetic_scene,
    synthetic_scene_shares,
    synthetic_shard,
)
from fedvru.common.data.ethucy import write_ethucy_file
from fedvru.common.data.synthetic import DOMAINS
from fedvru.common.data.windows import SceneWindow

from conftest import REPO_ROOT

sys.path.insert(0, str(REPO_ROOT / "benchmarks"))
import privacy_utility  # noqa: E402  (a script's folder, not a package)

DURATION_S = 60.0
PER_SCENE = 3


def _pedestrians(share: PedestrianShare) -> set[int]:
    train, test = share.row_splits()
    return {int(agent) for part in (*train, *test) for agent in np.unique(part.rows[:, 1])}


def _keys(windows: list[SceneWindow]) -> list[tuple[str, float, list[int]]]:
    return [(window.scene, window.start_frame, window.agent_ids.tolist()) for window in windows]


def _window_agents(windows: list[SceneWindow]) -> set[int]:
    return {int(agent) for window in windows for agent in window.agent_ids}


@pytest.fixture(scope="module")
def fleet() -> list[PedestrianShare]:
    """Two scenes of three vehicles each, and a seventh vehicle alone in a third scene."""
    return synthetic_scene_shares(2 * PER_SCENE + 1, PER_SCENE, seed=5, duration_s=DURATION_S)


def test_every_pedestrian_of_a_scene_is_dealt_to_exactly_one_vehicle(fleet: list[PedestrianShare]) -> None:
    assert [share.recordings.vehicles for share in fleet] == [PER_SCENE] * (2 * PER_SCENE) + [1]
    for first in (0, PER_SCENE):
        shares = fleet[first : first + PER_SCENE]
        scene = synthetic_scene(shares[0].domain, datasets.client_seed(5, first // PER_SCENE), DURATION_S)
        dealt = [_pedestrians(share) for share in shares]
        assert set().union(*dealt) == {int(agent) for agent in np.unique(scene.rows[:, 1])}
        assert sum(len(pedestrians) for pedestrians in dealt) == len(set().union(*dealt))  # no one in two vehicles
        rows = sum(part.rows.shape[0] for share in shares for split in share.row_splits() for part in split)
        assert rows == scene.rows.shape[0]  # every row of the scene, once
    assert [share.domain for share in fleet[::PER_SCENE]] == list(DOMAINS[:3])


def test_a_vehicle_windows_hold_only_its_own_pedestrians(fleet: list[PedestrianShare]) -> None:
    for share in fleet:
        pedestrians = _pedestrians(share)
        train, test = share.train_windows(), share.test_windows()
        assert train and test
        assert _window_agents(train) | _window_agents(test) <= pedestrians
        assert {window.scene for window in (*train, *test)} == {share.recordings.shares[share.index][0].scene}


def test_a_scene_is_simulated_once_for_all_its_vehicles_and_only_when_used(monkeypatch: pytest.MonkeyPatch) -> None:
    simulate = mock.Mock(wraps=datasets.simulate_crowd)
    monkeypatch.setattr(datasets, "simulate_crowd", simulate)
    shares = synthetic_scene_shares(2 * PER_SCENE, PER_SCENE, seed=5, duration_s=DURATION_S)
    assert simulate.call_count == 0  # lazy: nothing is simulated before a vehicle's windows are asked for
    shares[0].train_windows()
    assert simulate.call_count == 1
    for share in shares:
        share.train_windows()
        share.test_windows()
    domains, durations, seeds = zip(*(call.args for call in simulate.call_args_list))
    assert (domains, durations) == (DOMAINS[:2], (DURATION_S, DURATION_S))
    assert len(set(seeds)) == 2


def test_the_fleet_is_deterministic_for_a_seed(fleet: list[PedestrianShare]) -> None:
    again = synthetic_scene_shares(PER_SCENE, PER_SCENE, seed=5, duration_s=DURATION_S)
    other = synthetic_scene_shares(PER_SCENE, PER_SCENE, seed=6, duration_s=DURATION_S)
    for share, repeat in zip(fleet, again):
        windows, repeated = [*share.train_windows(), *share.test_windows()], [*repeat.train_windows(), *repeat.test_windows()]
        assert _keys(windows) == _keys(repeated)
        for window, repeated_window in zip(windows, repeated):
            np.testing.assert_array_equal(window.positions_m, repeated_window.positions_m)
    assert not np.array_equal(other[0].recordings.shares[0][0].rows, again[0].recordings.shares[0][0].rows)


def test_one_vehicle_a_scene_is_the_fleet_of_a_crowd_per_vehicle(fleet: list[PedestrianShare]) -> None:
    alone = fleet[-1]  # scene 2 of seed 5, dealt to one vehicle: synthetic_shard's vehicle 2
    whole = synthetic_shard(2, 3, seed=5, duration_s=DURATION_S)
    assert _keys(alone.train_windows()) == _keys(whole.train_windows())
    assert _keys(alone.test_windows()) == _keys(whole.test_windows())


def test_the_recordings_fleet_leaves_out_a_vehicle_dealt_no_window(tmp_path: Path) -> None:
    frames = 10.0 * np.arange(120)  # a fifth of it, 24 frames, still holds a test window
    for name, agents in (("a", 2), ("b", 3)):  # five walkers in all, present at every frame
        rows = [(frame, agent, 0.4 * step, 2.0 * agent) for step, frame in enumerate(frames) for agent in range(1, 1 + agents)]
        write_ethucy_file(tmp_path / f"{name}.txt", np.array(rows))
    shares = privacy_utility.ethucy_shares(tmp_path, 4)
    assert len({id(share.recordings) for share in shares}) == 1  # the folder is read once for the fleet
    vehicles, build_s = privacy_utility.build_fleet(shares, str(tmp_path))
    # a: agents 1, 2 to vehicles 0, 1; b: agents 1, 2, 3 to vehicles 0, 1, 2; vehicle 3 has no one
    assert [vehicle.vehicle_id for vehicle in vehicles] == ["vehicle-0", "vehicle-1", "vehicle-2"]
    scenes = [{window.scene for window in vehicle.provider.train_windows()} for vehicle in vehicles]
    assert scenes == [{"a", "b"}, {"a", "b"}, {"b"}]
    assert build_s > 0
