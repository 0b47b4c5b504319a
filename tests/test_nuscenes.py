"""nuScenes loader on a tiny database in the devkit's table format, read through the real devkit."""

from __future__ import annotations

import json
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from fedvru.common.data.nuscenes import GRID_STEP_S, OBS_HORIZON_S, PRED_HORIZON_S, load_nuscenes
from fedvru.common.data.windows import SEQ_LEN, SceneWindow

VERSION = "v1.0-fixture"
NUM_SAMPLES = 24
# Keyframes about 0.5 s apart with the jitter real logs have, so the 2.5 Hz grid never matches them.
SAMPLE_TIMES_S = 0.5 * np.arange(NUM_SAMPLES) + 0.03 * np.sin(np.arange(NUM_SAMPLES))
START_US = 1_532_402_927_647_951
CATEGORIES = ("human.pedestrian.adult", "human.pedestrian.child", "vehicle.bicycle", "vehicle.car")
ATTRIBUTES = ("pedestrian.moving", "cycle.with_rider", "cycle.without_rider", "vehicle.moving")


@dataclass(frozen=True)
class FixtureAgent:
    """An agent moving along x at ``speed_m_s`` on the line y = ``lane_y_m``; present at ``samples``."""

    token: str
    category: str
    lane_y_m: float
    speed_m_s: float
    samples: tuple[int, ...]
    attributes: tuple[str, ...]
    rider_until_sample: int = NUM_SAMPLES  # from this sample on the bicycle is without rider

    def x_m(self, time_s: np.ndarray | float) -> np.ndarray | float:
        return 100.0 + self.speed_m_s * time_s


ALL_SAMPLES = tuple(range(NUM_SAMPLES))
AGENTS = (
    FixtureAgent("walker", "human.pedestrian.adult", 0.0, 1.2, ALL_SAMPLES, ("pedestrian.moving",)),
    # Missed at samples 10 and 11: interpolating across would give it windows.
    FixtureAgent("child", "human.pedestrian.child", 5.0, 1.0, tuple(range(10)) + tuple(range(12, 24)), ()),
    FixtureAgent("rider", "vehicle.bicycle", 10.0, 4.0, ALL_SAMPLES, ("cycle.with_rider",)),
    FixtureAgent("dismount", "vehicle.bicycle", 15.0, 3.0, ALL_SAMPLES, ("cycle.with_rider",), rider_until_sample=18),
    FixtureAgent("parked", "vehicle.bicycle", 20.0, 0.0, ALL_SAMPLES, ("cycle.without_rider",)),
    FixtureAgent("car", "vehicle.car", 25.0, 8.0, ALL_SAMPLES, ("vehicle.moving",)),
)


def _chain(tokens: list[str], index: int) -> dict[str, str]:
    return {
        "prev": tokens[index - 1] if index > 0 else "",
        "next": tokens[index + 1] if index + 1 < len(tokens) else "",
    }


def _annotations(agent: FixtureAgent, sample_tokens: list[str]) -> list[dict[str, object]]:
    tokens = [f"{agent.token}-{sample}" for sample in agent.samples]
    return [
        {
            "token": tokens[index],
            "sample_token": sample_tokens[sample],
            "instance_token": agent.token,
            "attribute_tokens": [
                "cycle.without_rider" if name == "cycle.with_rider" and sample >= agent.rider_until_sample else name
                for name in agent.attributes
            ],
            "visibility_token": "4",
            "translation": [float(agent.x_m(SAMPLE_TIMES_S[sample])), agent.lane_y_m, 1.0],
            "size": [0.7, 1.8, 1.7],
            "rotation": [1.0, 0.0, 0.0, 0.0],
            "num_lidar_pts": 12,
            "num_radar_pts": 0,
            **_chain(tokens, index),
        }
        for index, sample in enumerate(agent.samples)
    ]


def write_database(
    dataroot: Path, agents: Sequence[FixtureAgent] = AGENTS, version: str = VERSION, location: str = "singapore-onenorth"
) -> None:
    """Every table the devkit's constructor loads, with the fields of its schema: one scene of ``agents``."""
    timestamps_us = [START_US + round(time_s * 1e6) for time_s in SAMPLE_TIMES_S]
    samples = [f"sample-{index}" for index in range(NUM_SAMPLES)]
    lidar = [f"lidar-{index}" for index in range(NUM_SAMPLES)]
    tables: dict[str, list[dict[str, object]]] = {
        "category": [{"token": name, "name": name, "description": name} for name in CATEGORIES],
        "attribute": [{"token": name, "name": name, "description": name} for name in ATTRIBUTES],
        "visibility": [
            {"token": str(level), "level": bin_name, "description": f"visibility of whole object is {bin_name}"}
            for level, bin_name in enumerate(("v0-40", "v40-60", "v60-80", "v80-100"), start=1)
        ],
        "instance": [
            {
                "token": agent.token,
                "category_token": agent.category,
                "nbr_annotations": len(agent.samples),
                "first_annotation_token": f"{agent.token}-{agent.samples[0]}",
                "last_annotation_token": f"{agent.token}-{agent.samples[-1]}",
            }
            for agent in agents
        ],
        "sensor": [{"token": "lidar-top", "channel": "LIDAR_TOP", "modality": "lidar"}],
        "calibrated_sensor": [
            {
                "token": "lidar-calibration",
                "sensor_token": "lidar-top",
                "translation": [0.94, 0.0, 1.84],
                "rotation": [0.7, 0.0, 0.0, -0.7],
                "camera_intrinsic": [],
            }
        ],
        "ego_pose": [
            {"token": f"ego-{index}", "translation": [90.0, -5.0, 0.0], "rotation": [1.0, 0.0, 0.0, 0.0], "timestamp": ts}
            for index, ts in enumerate(timestamps_us)
        ],
        "log": [
            {
                "token": "log-0",
                "logfile": "n015-2018-07-24-11-22-45+0800",
                "vehicle": "n015",
                "date_captured": "2018-07-24",
                "location": location,
            }
        ],
        "scene": [
            {
                "token": "scene-token",
                "name": "scene-fixture",
                "description": "walker, child missed twice, two riders, a parked bicycle, a car",
                "log_token": "log-0",
                "nbr_samples": NUM_SAMPLES,
                "first_sample_token": samples[0],
                "last_sample_token": samples[-1],
            }
        ],
        "sample": [
            {"token": samples[index], "timestamp": ts, "scene_token": "scene-token", **_chain(samples, index)}
            for index, ts in enumerate(timestamps_us)
        ],
        "sample_data": [
            {
                "token": lidar[index],
                "sample_token": samples[index],
                "ego_pose_token": f"ego-{index}",
                "calibrated_sensor_token": "lidar-calibration",
                "filename": f"samples/LIDAR_TOP/{lidar[index]}.pcd.bin",
                "fileformat": "pcd",
                "width": 0,
                "height": 0,
                "timestamp": ts,
                "is_key_frame": True,
                **_chain(lidar, index),
            }
            for index, ts in enumerate(timestamps_us)
        ],
        "sample_annotation": [record for agent in agents for record in _annotations(agent, samples)],
        "map": [
            {"token": "map-0", "log_tokens": ["log-0"], "category": "semantic_prior", "filename": "maps/fixture.png"}
        ],
    }
    (dataroot / version).mkdir(parents=True)
    for name, records in tables.items():
        (dataroot / version / f"{name}.json").write_text(json.dumps(records), encoding="utf-8")
    (dataroot / "maps").mkdir()
    (dataroot / "maps" / "fixture.png").write_bytes(b"")  # the devkit only checks it exists until drawn


@pytest.fixture(scope="module")
def dataroot(tmp_path_factory: pytest.TempPathFactory) -> Path:
    pytest.importorskip("nuscenes.nuscenes", reason="nuscenes-devkit is not installed (the fedvru[nuscenes] extra)")
    root = tmp_path_factory.mktemp("nuscenes")
    write_database(root)
    return root


def _agent_of(window: SceneWindow, index: int) -> FixtureAgent:
    """The fixture agent of a window's row, told apart by its lane."""
    return next(agent for agent in AGENTS if abs(agent.lane_y_m - float(window.positions_m[index, 0, 1])) < 1e-6)


def test_horizon_is_stated_at_2_5_hz() -> None:
    assert (GRID_STEP_S, OBS_HORIZON_S, PRED_HORIZON_S) == pytest.approx((0.4, 3.2, 4.8))


def test_pedestrians_and_ridden_bicycles_interpolated_to_2_5_hz(dataroot: Path) -> None:
    windows = load_nuscenes(dataroot, version=VERSION)
    last_grid_frame = int(SAMPLE_TIMES_S[-1] / GRID_STEP_S)
    assert [window.start_frame for window in windows] == list(range(last_grid_frame - SEQ_LEN + 2))
    for window in windows:
        assert window.scene == "scene-fixture"
        agents = [_agent_of(window, index) for index in range(window.num_agents)]
        assert {agent.token for agent in agents} <= {"walker", "rider", "dismount"}
        expected_labels = tuple("pedestrian" if agent.token == "walker" else "cyclist" for agent in agents)
        assert window.agent_labels == expected_labels
        grid_times_s = (window.start_frame + np.arange(SEQ_LEN)) * GRID_STEP_S
        for index, agent in enumerate(agents):
            np.testing.assert_allclose(window.positions_m[index, :, 0], agent.x_m(grid_times_s), atol=1e-4)
    tokens = [{_agent_of(window, index).token for index in range(window.num_agents)} for window in windows]
    assert tokens[0] == {"walker", "rider", "dismount"}
    assert tokens[-1] == {"walker", "rider"}


def test_a_dismounted_bicycle_ends_its_track(dataroot: Path) -> None:
    dismount_end_s = SAMPLE_TIMES_S[17]
    for window in load_nuscenes(dataroot, version=VERSION):
        for index in range(window.num_agents):
            if _agent_of(window, index).token == "dismount":
                assert (window.start_frame + SEQ_LEN - 1) * GRID_STEP_S <= dismount_end_s


def test_categories_select_the_classes(dataroot: Path) -> None:
    cyclists = load_nuscenes(dataroot, version=VERSION, categories=("vehicle.bicycle",))
    assert cyclists and all(set(window.agent_labels or ()) == {"cyclist"} for window in cyclists)
    with pytest.raises(ValueError, match=r"unsupported nuScenes categories \['vehicle.car'\]"):
        load_nuscenes(dataroot, version=VERSION, categories=("vehicle.car",))


def test_missing_version_folder_is_a_clear_error(dataroot: Path) -> None:
    with pytest.raises(FileNotFoundError, match="nuScenes tables not found"):
        load_nuscenes(dataroot, version="v1.0-trainval")


def test_without_devkit_the_error_says_how_to_install(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setitem(sys.modules, "nuscenes", None)
    monkeypatch.setitem(sys.modules, "nuscenes.nuscenes", None)
    with pytest.raises(ImportError, match=r'pip install "fedvru\[nuscenes\]" && pip install --no-deps nuscenes-devkit'):
        load_nuscenes(tmp_path)
