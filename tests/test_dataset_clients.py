"""SDD and nuScenes as a vehicle's data: split by track, sharded, reached from ClientConfig and fedvru simulate."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from fedvru.client.cli import dataset_provider
from fedvru.client.config import ClientConfig
from fedvru.common.cli import main
from fedvru.common.config import ConfigError
from fedvru.common.data.datasets import LabelledRows, TrackSplitProvider, deal_tracks
from fedvru.common.data.sdd import SddError, sdd_shard
from fedvru.common.data.windows import FRAME_RATE_HZ, SceneWindow

from conftest import datasets_root
from test_nuscenes import ALL_SAMPLES, FixtureAgent, write_database
from test_sdd import _walker_lines, _write_video

NUSCENES_WALKERS = tuple(
    FixtureAgent(f"walker-{index}", "human.pedestrian.adult", 2.0 * index, 0.8 + 0.1 * index, ALL_SAMPLES, ())
    for index in range(10)
)
NUSCENES_RIDERS = tuple(
    FixtureAgent(f"rider-{index}", "vehicle.bicycle", 30.0 + 2.0 * index, 4.0, ALL_SAMPLES, ("cycle.with_rider",))
    for index in range(5)
)


def _agents(windows: list[SceneWindow]) -> set[tuple[str, int]]:
    return {(window.scene, int(agent)) for window in windows for agent in window.agent_ids}


def _rows(first_frames: list[int], length: int = 30, step: int = 10) -> np.ndarray:
    """Agent ``i`` (id ``100 - i``) present from ``first_frames[i]`` for ``length`` frames."""
    return np.array([(first + step * k, 100 - i, float(k), float(i)) for i, first in enumerate(first_frames)
                     for k in range(length)], dtype=np.float64)


def test_deal_tracks_gives_each_agent_one_part_in_order_of_first_appearance() -> None:
    recording = LabelledRows("scene", _rows([50, 0, 30, 10, 20, 40, 60]), {100 - i: f"class{i}" for i in range(7)})
    train, val, test = deal_tracks(recording, (3, 1, 1))
    ids_by_appearance = [99, 97, 96, 98, 95, 100, 94]  # first frames 0, 10, 20, 30, 40, 50, 60
    assert sorted(np.unique(train.rows[:, 1]).astype(int)) == sorted(ids_by_appearance[:3] + ids_by_appearance[5:])
    assert np.unique(val.rows[:, 1]).astype(int).tolist() == [ids_by_appearance[3]]
    assert np.unique(test.rows[:, 1]).astype(int).tolist() == [ids_by_appearance[4]]
    assert sum(part.rows.shape[0] for part in (train, val, test)) == recording.rows.shape[0]
    assert test.labels_by_id == {95: "class5"}
    assert deal_tracks(LabelledRows("scene", _rows([0, 5]), None), (1, 1))[1].labels_by_id is None
    with pytest.raises(ValueError, match="shares must be positive"):
        deal_tracks(recording, (3, 0))


def test_track_split_provider_deals_recordings_or_their_agents() -> None:
    recordings = [LabelledRows(f"rec{i}", _rows(list(range(0, 150, 10))), None) for i in range(2)]
    whole = [TrackSplitProvider("d", "two recordings", lambda: recordings, index, 2) for index in range(2)]
    assert [{w.scene for w in p.train_windows() + p.test_windows()} for p in whole] == [{"rec0"}, {"rec1"}]
    shared = [TrackSplitProvider("d", "two recordings", lambda: recordings, index, 3) for index in range(3)]
    agents = [_agents(p.train_windows()) | _agents(p.test_windows()) for p in shared]
    assert all(not (a & b) for i, a in enumerate(agents) for b in agents[i + 1 :])
    for provider in shared + whole:
        assert not _agents(provider.train_windows()) & _agents(provider.test_windows())
    train_rows, test_rows = whole[0].row_splits()
    assert [part.scene for part in train_rows + test_rows] == ["rec0", "rec0"]
    assert set(np.unique(train_rows[0].rows[:, 1])).isdisjoint(np.unique(test_rows[0].rows[:, 1]))


def _sdd_fixture(root: Path, num_pedestrians: int = 10) -> None:
    root.mkdir(parents=True, exist_ok=True)
    lines = [line for track in range(num_pedestrians) for line in _walker_lines(track, "Pedestrian", 25 * 12, 1 + track % 3)]
    _write_video(root, lines + _walker_lines(99, "Biker", 25 * 12, 5))


def test_sdd_vehicle_from_client_config_pedestrians_unless_asked(tmp_path: Path) -> None:
    _sdd_fixture(tmp_path)
    config = ClientConfig(insecure=True, dataset="sdd", data_path=tmp_path)
    provider = dataset_provider(config)
    assert provider.domain == "sdd"
    train, test = provider.train_windows(), provider.test_windows()
    assert {label for w in train + test for label in w.agent_labels or ()} == {"Pedestrian"}
    assert len(_agents(train)) == 8 and len(_agents(test)) == 2  # 4:1 by track
    speeds_m_s = np.linalg.norm(np.diff(train[0].positions_m, axis=1), axis=2) * FRAME_RATE_HZ
    assert np.allclose(speeds_m_s, speeds_m_s[:, :1], atol=1e-4)  # 2.5 Hz: every 12th frame, constant speed kept
    with_cyclists = dataset_provider(ClientConfig(insecure=True, dataset="sdd", data_path=tmp_path, with_cyclists=True))
    labels = {label for w in with_cyclists.train_windows() + with_cyclists.test_windows() for label in w.agent_labels or ()}
    assert labels == {"Pedestrian", "Biker"}
    with pytest.raises(ConfigError, match="dataset=sdd needs data_path"):
        ClientConfig(insecure=True, dataset="sdd")
    with pytest.raises(SddError, match="unknown SDD classes"):
        sdd_shard(tmp_path, 0, 1, ("Cyclist",))


def test_sdd_vehicles_on_the_real_videos_hold_one_video_each() -> None:
    root = datasets_root() / "sdd"
    if not (root / "estimated_scales.yaml").is_file():
        pytest.skip(f"SDD not found under {root} (set FEDVRU_DATASETS to the shared datasets)")
    scenes = []
    for index in range(3):
        provider = dataset_provider(ClientConfig(insecure=True, dataset="sdd", data_path=root, shard_index=index, num_shards=3))
        train, test = provider.train_windows(), provider.test_windows()
        assert not _agents(train) & _agents(test)
        scenes.append({w.scene for w in train + test})
        speeds_m_s = [np.linalg.norm(np.diff(w.positions_m, axis=1), axis=2).mean() * FRAME_RATE_HZ for w in train]
        assert 0.2 < float(np.median(speeds_m_s)) < 2.5  # pedestrians in metres per second at 2.5 Hz
    assert scenes == [{"sdd-deathCircle-video2"}, {"sdd-hyang-video8"}, {"sdd-quad-video0"}]


@pytest.fixture(scope="module")
def nuscenes_tables(tmp_path_factory: pytest.TempPathFactory) -> Path:
    pytest.importorskip("nuscenes.nuscenes", reason="nuscenes-devkit is not installed (the fedvru[nuscenes] extra)")
    root = tmp_path_factory.mktemp("nuscenes")
    write_database(root, NUSCENES_WALKERS + NUSCENES_RIDERS, version="v1.0-mini", location="boston-seaport")
    return root / "v1.0-mini"


def test_nuscenes_vehicle_from_client_config(nuscenes_tables: Path) -> None:
    provider = dataset_provider(ClientConfig(insecure=True, dataset="nuscenes", data_path=nuscenes_tables))
    assert provider.domain == "nuscenes"
    train, test = provider.train_windows(), provider.test_windows()
    assert len(_agents(train)) == 8 and len(_agents(test)) == 2
    assert {label for w in train + test for label in w.agent_labels or ()} == {"pedestrian"}
    riders = dataset_provider(ClientConfig(insecure=True, dataset="nuscenes", data_path=nuscenes_tables, with_cyclists=True))
    assert len(_agents(riders.train_windows()) | _agents(riders.test_windows())) == 15
    with pytest.raises(FileNotFoundError, match="nuScenes tables folder not found"):
        dataset_provider(ClientConfig(insecure=True, dataset="nuscenes", data_path=nuscenes_tables.parent / "v1.0-trainval"))


def test_simulate_in_memory_takes_an_sdd_root(tmp_path: Path) -> None:
    _sdd_fixture(tmp_path / "sdd")
    out = tmp_path / "sim"
    code = main(["simulate", "--in-memory", "--dataset", "sdd", "--data", str(tmp_path / "sdd"), "--clients", "2",
                 "--rounds", "1", "--out", str(out), "--workers", "1"])
    assert code == 0
    history = json.loads((out / "history.json").read_text())
    assert [entry["completed"] for entry in history] == [2]
    assert history[0]["ade"] is not None
