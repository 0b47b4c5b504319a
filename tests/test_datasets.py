"""Dataset providers and fleet sharding over synthetic domains and ETH/UCY folders."""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np
import pytest

import fedvru.common.data.datasets as datasets
from fedvru.common.data.datasets import (
    DEFAULT_DURATION_S,
    DatasetProvider,
    EmptyShardError,
    EthUcyFilesProvider,
    SyntheticCrowdProvider,
    files_shard,
    split_by_time,
    synthetic_shard,
    time_slice,
)
from fedvru.common.data.ethucy import load_ethucy_dir, write_ethucy_file
from fedvru.common.data.synthetic import DOMAINS
from fedvru.common.data.windows import SEQ_LEN, SceneWindow

from conftest import datasets_root

FRAME_STEP = 10


def _walkers(num_frames: int, num_agents: int = 2, first_frame: int = 0) -> np.ndarray:
    """Agents walking in parallel lines, all present at every frame."""
    frames = first_frame + FRAME_STEP * np.arange(num_frames)
    return np.array(
        [
            (frame, agent + 1, 0.4 * index, 2.0 * agent)
            for index, frame in enumerate(frames)
            for agent in range(num_agents)
        ],
        dtype=np.float64,
    )


def _last_frame(window: SceneWindow) -> float:
    return window.start_frame + (SEQ_LEN - 1) * FRAME_STEP


def _assert_split_in_time(provider: DatasetProvider) -> None:
    """Per scene, every train window ends before any test window starts."""
    train, test = provider.train_windows(), provider.test_windows()
    assert train
    assert test
    for scene in {window.scene for window in test}:
        train_end = max(_last_frame(window) for window in train if window.scene == scene)
        test_start = min(window.start_frame for window in test if window.scene == scene)
        assert train_end < test_start


def _starts(windows: list[SceneWindow]) -> set[tuple[str, float]]:
    return {(window.scene, window.start_frame) for window in windows}


def test_time_slices_partition_the_rows() -> None:
    rows = _walkers(50)
    parts = [time_slice(rows, lo, hi) for lo, hi in ((0.0, 0.3), (0.3, 0.8), (0.8, 1.0))]
    assert sum(part.shape[0] for part in parts) == rows.shape[0]
    np.testing.assert_array_equal(np.concatenate(parts), rows)
    assert parts[0][:, 0].max() < parts[1][:, 0].min()


def test_split_by_time_keeps_windows_on_their_side() -> None:
    train, test = split_by_time(_walkers(100), scene="walk")
    assert len(train) == 80 - SEQ_LEN + 1
    assert len(test) == 20 - SEQ_LEN + 1
    assert max(_last_frame(window) for window in train) < min(window.start_frame for window in test)


def test_synthetic_provider_splits_by_time_and_simulates_once(monkeypatch: pytest.MonkeyPatch) -> None:
    calls: list[tuple[str, float, int]] = []
    simulate = datasets.simulate_crowd

    def counting_simulate(domain: str, duration_s: float, seed: int) -> np.ndarray:
        calls.append((domain, duration_s, seed))
        return simulate(domain, duration_s, seed)

    monkeypatch.setattr(datasets, "simulate_crowd", counting_simulate)
    provider = SyntheticCrowdProvider("sidewalk", seed=4, duration_s=45.0)
    assert isinstance(provider, DatasetProvider)
    assert provider.domain == "sidewalk"
    assert calls == []
    _assert_split_in_time(provider)
    assert provider.train_windows() is provider.train_windows()
    assert calls == [("sidewalk", 45.0, 4)]


def test_synthetic_provider_rejects_unknown_domain_and_too_short_scene() -> None:
    with pytest.raises(ValueError, match="known domains"):
        SyntheticCrowdProvider("moon", seed=0)
    with pytest.raises(ValueError, match="at least 40"):
        SyntheticCrowdProvider("plaza", seed=0, duration_s=30.0)


@pytest.mark.parametrize("domain", DOMAINS)
def test_default_duration_gives_a_small_local_training_set(domain: str) -> None:
    provider = SyntheticCrowdProvider(domain, seed=0)
    train_trajectories = sum(window.num_agents for window in provider.train_windows())
    test_trajectories = sum(window.num_agents for window in provider.test_windows())
    assert 300 <= train_trajectories <= 2500
    assert 0.03 * train_trajectories < test_trajectories < 0.5 * train_trajectories


def test_synthetic_shards_cycle_domains_with_their_own_seeds() -> None:
    num_clients = len(DOMAINS) + 1
    shards = [synthetic_shard(index, num_clients, seed=9) for index in range(num_clients)]
    assert [shard.domain for shard in shards] == [*DOMAINS, DOMAINS[0]]
    assert len({shard.seed for shard in shards}) == num_clients
    assert synthetic_shard(1, num_clients, seed=9).seed == shards[1].seed
    assert synthetic_shard(1, num_clients, seed=10).seed != shards[1].seed
    first, again = shards[0].test_windows(), shards[-1].test_windows()
    assert first[0].positions_m.shape != again[0].positions_m.shape or not np.array_equal(
        first[0].positions_m, again[0].positions_m
    )
    assert shards[0].duration_s == DEFAULT_DURATION_S


@pytest.mark.parametrize(("index", "num_clients"), [(-1, 3), (3, 3), (0, 0)])
def test_shards_reject_an_index_outside_the_fleet(tmp_path: Path, index: int, num_clients: int) -> None:
    write_ethucy_file(tmp_path / "scene.txt", _walkers(60))
    with pytest.raises(ValueError, match="shard index"):
        synthetic_shard(index, num_clients, seed=0)
    with pytest.raises(ValueError, match="shard index"):
        files_shard(tmp_path, index, num_clients)


def test_files_provider_splits_each_file_by_time(tmp_path: Path) -> None:
    write_ethucy_file(tmp_path / "north.txt", _walkers(150))  # 120 train frames, 30 test frames
    write_ethucy_file(tmp_path / "south.txt", _walkers(200, num_agents=3, first_frame=1000))  # 160 + 40
    provider = EthUcyFilesProvider(tmp_path)
    assert isinstance(provider, DatasetProvider)
    assert provider.domain == tmp_path.name
    _assert_split_in_time(provider)
    assert {window.scene for window in provider.train_windows()} == {"north", "south"}
    assert len(provider.train_windows()) == (120 - SEQ_LEN + 1) + (160 - SEQ_LEN + 1)
    assert len(provider.test_windows()) == (30 - SEQ_LEN + 1) + (40 - SEQ_LEN + 1)


def test_files_provider_uses_social_gan_train_and_test_folders(tmp_path: Path) -> None:
    for split, name, num_frames in (
        ("train", "a", 40),
        ("train", "b", 30),
        ("val", "v", 40),
        ("test", "t", 25),
    ):
        write_ethucy_file(tmp_path / split / f"{name}.txt", _walkers(num_frames))
    provider = EthUcyFilesProvider(tmp_path)
    assert {window.scene for window in provider.train_windows()} == {"a", "b"}
    assert len(provider.train_windows()) == (40 - SEQ_LEN + 1) + (30 - SEQ_LEN + 1)
    assert {window.scene for window in provider.test_windows()} == {"t"}
    assert len(provider.test_windows()) == 25 - SEQ_LEN + 1


def test_files_provider_accepts_a_single_file(tmp_path: Path) -> None:
    path = tmp_path / "lone.txt"
    write_ethucy_file(path, _walkers(150))
    provider = EthUcyFilesProvider(path)
    assert provider.domain == "lone"
    _assert_split_in_time(provider)


def test_files_shard_deals_whole_files_round_robin(tmp_path: Path) -> None:
    for name in ("d", "a", "c", "b", "e"):
        write_ethucy_file(tmp_path / f"{name}.txt", _walkers(120))
    scenes = [
        {window.scene for window in files_shard(tmp_path, index, 2).train_windows()} for index in range(2)
    ]
    assert scenes == [{"a", "c", "e"}, {"b", "d"}]


def test_files_shard_cuts_too_few_files_into_time_ranges(tmp_path: Path) -> None:
    write_ethucy_file(tmp_path / "long.txt", _walkers(300))
    shards = [files_shard(tmp_path, index, 3) for index in range(3)]
    ranges = []
    for shard in shards:
        _assert_split_in_time(shard)
        windows = shard.train_windows() + shard.test_windows()
        ranges.append(
            (min(window.start_frame for window in windows), max(_last_frame(window) for window in windows))
        )
    assert ranges == sorted(ranges)
    assert all(previous[1] < following[0] for previous, following in itertools.pairwise(ranges))
    assert ranges[0][0] == 0.0
    assert ranges[-1][1] == 299 * FRAME_STEP


def test_missing_folder_no_files_and_empty_shard_raise(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="not found"):
        EthUcyFilesProvider(tmp_path / "absent")
    with pytest.raises(FileNotFoundError, match=r"no \*\.txt"):
        files_shard(tmp_path, 0, 2)
    write_ethucy_file(tmp_path / "short.txt", _walkers(60))
    shard = files_shard(tmp_path, 1, 3)  # 20 frames: too few for a train and a test window
    with pytest.raises(EmptyShardError, match="shard 1 of 3"):
        shard.train_windows()


def test_social_gan_folder_of_the_real_dataset() -> None:
    scene_root = datasets_root() / "eth_ucy" / "zara1"
    if not (scene_root / "test").is_dir():
        pytest.skip(
            f"ETH/UCY zara1 split not found at {scene_root} (set FEDVRU_DATASETS to the datasets root)"
        )
    provider = EthUcyFilesProvider(scene_root)
    assert provider.domain == "zara1"
    assert _starts(provider.test_windows()) == _starts(load_ethucy_dir(scene_root / "test"))
    train_scenes = {path.stem for path in (scene_root / "train").glob("*.txt")}
    assert {window.scene for window in provider.train_windows()} == train_scenes
