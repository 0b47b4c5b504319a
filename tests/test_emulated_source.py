"""Annotation emulation as a perception source: `fedvru perceive --emulate`, the client's
emulated source and perceived shards, and `fedvru simulate --perceive-shards`."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np
import pytest
from conftest import datasets_root

from fedvru.client.cli import dataset_provider
from fedvru.client.config import ClientConfig
from fedvru.common.cli import build_parser, main
from fedvru.common.config import ConfigError, config_from_args, load_config
from fedvru.common.data.datasets import files_shard, synthetic_shard
from fedvru.common.data.ethucy import read_ethucy_file, windows_from_rows, write_ethucy_file
from fedvru.common.data.windows import SEQ_LEN, SceneWindow
from fedvru.perception.providers import ContinuousPerceptionProvider, PerceivedShardProvider
from fedvru.server.devcerts import generate_dev_pki, vehicle_ids
from fedvru.server.simulation import client_command, plan_from_args

# An oblique camera: image → world homography with perspective terms (metres), 45-70 px/m on the walkers.
OBLIQUE_WORLD_FROM_IMAGE = np.array([[0.011, 0.0007, -3.3], [-0.0016, 0.0116, -5.4], [0.00011, 0.000014, 0.54]])
WALKER_STEPS = 40  # 16 s at 2.5 Hz
EXACT_FLAGS = [
    *("--position-noise-px", "0", "--size-noise-frac", "0"),
    *("--miss-probability", "0", "--false-positives-per-frame", "0"),
]
OFFLINE = {"insecure": True}  # no server is contacted here


def walker_rows() -> np.ndarray:
    """ETH/UCY rows of four walkers on straight lines, two pairs meeting head-on on lanes 1.2 m apart."""
    starts_m = [(0.0, 0.0), (14.0, 1.2), (1.0, 4.0), (13.0, 5.2)]
    speeds_mps = [1.2, -1.2, 1.0, -1.4]
    steps = np.arange(WALKER_STEPS)
    rows = [
        np.column_stack((10 * steps, np.full(steps.size, agent), x_m + speed * 0.4 * steps, y_m + 0.004 * steps))
        for agent, ((x_m, y_m), speed) in enumerate(zip(starts_m, speeds_mps, strict=True), start=1)
    ]
    return np.concatenate(rows).astype(np.float64)


def corridor_rows(repeats: int) -> np.ndarray:
    """The walkers again and again, each time as new agents: a recording of ``repeats`` × 16 s."""
    rows = walker_rows()
    return np.concatenate([rows + [10 * WALKER_STEPS * repeat, 10 * repeat, 0, 0] for repeat in range(repeats)])


def nearest_truth(truth: np.ndarray, perceived: np.ndarray) -> tuple[np.ndarray, dict[int, set[int]]]:
    """Each perceived row's distance to the nearest true position at its frame, and which true
    agents each trajectory id lands nearest to."""
    errors_m, agents_by_id = [], {}
    for frame, trajectory_id, *xy_m in perceived:
        present = truth[truth[:, 0] == frame]
        distances_m = np.hypot(*(present[:, 2:4] - xy_m).T)
        errors_m.append(distances_m.min())
        agents_by_id.setdefault(int(trajectory_id), set()).add(int(present[distances_m.argmin(), 1]))
    return np.array(errors_m), agents_by_id


def perceive_walkers(tmp_path: Path, *flags: str) -> tuple[np.ndarray, np.ndarray, Path]:
    """`fedvru perceive --emulate` on the walkers seen by the oblique camera: truth, trajectories, out folder."""
    truth = walker_rows()
    rows_path, homography_path, out = tmp_path / "walkers.txt", tmp_path / "H.txt", tmp_path / "out"
    write_ethucy_file(rows_path, truth)
    np.savetxt(homography_path, OBLIQUE_WORLD_FROM_IMAGE)
    argv = ["perceive", "--emulate", str(rows_path), "--homography", str(homography_path), "--out", str(out)]
    assert main([*argv, "--no-progress", *flags]) == 0
    return truth, read_ethucy_file(out / "trajectories.txt"), out


def test_perceive_emulate_lands_on_the_walkers_without_bridging_them(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    truth, perceived, out = perceive_walkers(tmp_path)
    assert "positions in metres" in capsys.readouterr().out
    assert sorted(path.name for path in out.iterdir()) == ["summary.json", "tracks.csv", "trajectories.txt"]  # no pixels
    summary = json.loads((out / "summary.json").read_text())
    assert summary["units"] == "metres" and summary["scene"] == "walkers" and summary["camera_fps"] == 25.0
    errors_m, agents_by_id = nearest_truth(truth, perceived)
    # Measured with emulator seeds 0-4: median 0.014-0.018 m, max 0.047-0.072 m (2 px noise at 45-70 px/m).
    assert np.median(errors_m) < 0.04 and errors_m.max() < 0.15
    assert all(len(agents) == 1 for agents in agents_by_id.values())  # no trajectory jumps to another walker
    assert set().union(*agents_by_id.values()) == {1, 2, 3, 4}
    assert len(perceived) >= 0.95 * len(truth)  # tracks start after min_hits frames and misses are coasted


def test_exact_emulation_reproduces_the_walkers(tmp_path: Path) -> None:
    # SORT reports tracks from the first frame on (min_hits is waived while the run is younger than it)
    truth, perceived, _ = perceive_walkers(tmp_path, *EXACT_FLAGS, "--tracker", "sort")
    errors_m, agents_by_id = nearest_truth(truth, perceived)
    assert len(perceived) == len(truth) and len(agents_by_id) == 4  # one unbroken trajectory per walker
    assert errors_m.max() < 0.002  # measured 0.0006 m: SORT's Kalman posterior on exact boxes
    np.testing.assert_array_equal(np.unique(perceived[:, 0]), np.unique(truth[:, 0]))  # same 2.5 Hz frames


def test_the_virtual_camera_rate_does_not_move_the_trajectories_in_time(tmp_path: Path) -> None:
    truth, perceived, out = perceive_walkers(tmp_path, *EXACT_FLAGS, "--fps", "10")
    assert json.loads((out / "summary.json").read_text())["camera_fps"] == 10.0
    errors_m, _ = nearest_truth(truth, perceived)
    # A walker covers 0.4-0.56 m per step: a time slip of one camera frame would cost 0.1 m.
    assert errors_m.max() < 0.01


def perceived_offsets_m(perceived: list[SceneWindow], annotated: list[SceneWindow]) -> np.ndarray:
    """Per perceived agent of each window, the mean distance to the nearest annotated agent's
    positions in the annotated window of the same scene and start."""
    annotated_by_start = {(window.scene, window.start_frame): window for window in annotated}
    offsets_m = []
    for window in perceived:
        truth = annotated_by_start[(window.scene, window.start_frame)]
        distances_m = np.linalg.norm(window.positions_m[:, None] - truth.positions_m[None], axis=-1).mean(axis=2)
        offsets_m.extend(distances_m.min(axis=1))
    return np.array(offsets_m)


def test_a_simulated_vehicle_trains_on_its_perceived_synthetic_shard(tmp_path: Path) -> None:
    settings = {"perceive_shard": True, "shard_index": 1, "num_shards": 2, "data_seed": 3, **OFFLINE}
    settings |= {"perception_keep_files": True, "state_dir": str(tmp_path / "vehicle")}
    provider = dataset_provider(load_config(ClientConfig, environ={}, flag_values=settings))
    assert isinstance(provider, PerceivedShardProvider)
    annotated = synthetic_shard(1, 2, seed=3)
    assert provider.domain == annotated.domain
    train, test = provider.train_windows(), provider.test_windows()
    assert len(train) > len(test) > 0
    assert max(window.start_frame for window in train) + (SEQ_LEN - 1) * 10 < min(window.start_frame for window in test)
    assert all(window.agent_labels is not None for window in train + test)
    for perceived, truth in ((train, annotated.train_windows()), (test, annotated.test_windows())):
        offsets_m = perceived_offsets_m(perceived, truth)
        # Measured on the four domains (seed 0): median 0.021-0.023 m, max 0.069 m; ≥ 88 % of the agents.
        assert 0.005 < np.median(offsets_m) < 0.05 and offsets_m.max() < 0.15  # tracked, not copied
        assert len(offsets_m) >= 0.8 * sum(window.num_agents for window in truth)
    scene = train[0].scene
    assert len(read_ethucy_file(tmp_path / "vehicle" / "perception" / f"{scene}-train" / "trajectories.txt")) > 0
    assert provider.train_windows() is train  # the chain ran once


def test_a_perceived_ethucy_shard_keeps_its_time_split(tmp_path: Path) -> None:
    rows = corridor_rows(repeats=3)
    write_ethucy_file(tmp_path / "data" / "corridor.txt", rows)
    settings = {"dataset": "ethucy", "data_path": str(tmp_path / "data"), "perceive_shard": True, **OFFLINE}
    provider = dataset_provider(load_config(ClientConfig, environ={}, flag_values=settings))
    assert isinstance(provider, PerceivedShardProvider) and provider.domain == "data"
    train, test = provider.train_windows(), provider.test_windows()
    split_frame = 0.8 * rows[:, 0].max()
    assert max(window.start_frame for window in train) + (SEQ_LEN - 1) * 10 < split_frame
    assert min(window.start_frame for window in test) >= split_frame
    annotated = files_shard(tmp_path / "data", 0, 1)
    for perceived, truth in ((train, annotated.train_windows()), (test, annotated.test_windows())):
        assert perceived_offsets_m(perceived, truth).max() < 0.15  # each window is one of the annotations'


def test_a_vehicle_perceives_an_emulated_recording(tmp_path: Path) -> None:
    rows = corridor_rows(repeats=3)
    write_ethucy_file(tmp_path / "corridor.txt", rows)
    settings = {"dataset": "perception", "perception_source_kind": "emulated", "state_dir": str(tmp_path / "vehicle")}
    settings |= {"perception_source": str(tmp_path / "corridor.txt"), "perception_metres_per_pixel": "0.02", **OFFLINE}
    provider = dataset_provider(load_config(ClientConfig, environ={}, flag_values=settings))
    assert isinstance(provider, ContinuousPerceptionProvider) and provider.domain == "corridor"
    assert provider.perceived.source.fps == 25.0
    with provider:
        assert provider.wait(timeout_s=120)  # a recording simply ends
    assert provider.error is None
    assert len(provider.train_windows()) > len(provider.test_windows()) > 0


def test_bad_emulation_inputs_are_clear_errors(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    out = str(tmp_path / "out")
    rows, three_columns, empty = tmp_path / "rows.txt", tmp_path / "three.txt", tmp_path / "empty.txt"
    write_ethucy_file(rows, walker_rows())
    three_columns.write_text("0\t1\t2.5\n")
    empty.write_text("")
    homography = tmp_path / "H.txt"
    np.savetxt(homography, OBLIQUE_WORLD_FROM_IMAGE)
    calibrated = ["--homography", str(homography)]
    cases = [
        (["--emulate", str(tmp_path / "absent.txt"), *calibrated], "trajectory file not found"),
        (["--emulate", str(three_columns), *calibrated], "three.txt:1: expected 4 columns"),
        (["--emulate", str(empty), *calibrated], "holds no frame ped_id x y rows"),
        (["--emulate", str(rows)], "needs the virtual camera's calibration"),
        (["--emulate", str(rows), "--detector", "hog", *calibrated], "brings its own detections"),
        (["--emulate", str(rows), "--miss-probability", "1.5", *calibrated], "miss_probability must lie in [0, 1]"),
        (["--emulate", str(rows), "--fps", "0", *calibrated], "fps must be positive and finite, got 0.0"),
        (["--det", str(rows), "--fps", "10", "--emulator-seed", "4"], "--emulator-seed set the detection emulator"),
    ]
    for flags, message in cases:
        caplog.clear()
        with caplog.at_level(logging.ERROR):
            assert main(["perceive", *flags, "--out", out, "--no-progress"]) == 2
        assert message in caplog.text, flags
    uncalibrated = {"dataset": "perception", "perception_source_kind": "emulated", "perception_source": str(rows)}
    with pytest.raises(ConfigError, match="perception_homography or perception_metres_per_pixel"):
        load_config(ClientConfig, environ={}, flag_values={**uncalibrated, **OFFLINE})
    emulated = {**uncalibrated, "perception_metres_per_pixel": "0.02", **OFFLINE}
    with pytest.raises(ConfigError, match="perceive_shard perceives a simulated vehicle's shard"):
        load_config(ClientConfig, environ={}, flag_values={**emulated, "perceive_shard": True})
    with pytest.raises(ConfigError, match="perceive_shard_metres_per_pixel must be positive"):
        load_config(ClientConfig, environ={}, flag_values={"perceive_shard_metres_per_pixel": "0", **OFFLINE})


@pytest.mark.parametrize("perceive", [True, False])
def test_simulate_perceive_shards_reaches_every_vehicle(tmp_path: Path, perceive: bool) -> None:
    argv = ["simulate", "--clients", "2", "--out", str(tmp_path / "sim")] + (["--perceive-shards"] if perceive else [])
    plan = plan_from_args(build_parser("simulate").parse_args(argv))
    pki = generate_dev_pki(tmp_path / "pki", vehicle_ids(plan.clients))
    for index in range(plan.clients):
        command = client_command(plan, index, "127.0.0.1:50051", pki)
        assert command[1:3] == ["-m", "fedvru.client"]
        config = config_from_args(ClientConfig, build_parser("client").parse_args(["client", *command[3:]]), "client")
        assert config.perceive_shard is perceive and config.shard_index == index


def test_perceive_emulate_on_a_real_ethucy_recording(tmp_path: Path) -> None:
    root = datasets_root() / "eth_ucy"
    rows_path, homography_path = root / "raw" / "all_data" / "crowds_zara01.txt", root / "homography" / "zara01_H.txt"
    if not (rows_path.is_file() and homography_path.is_file()):
        pytest.skip(f"ETH/UCY crowds_zara01 or its homography not found under {root} (set FEDVRU_DATASETS)")
    out = tmp_path / "out"
    argv = ["perceive", "--emulate", str(rows_path), "--homography", str(homography_path), "--out", str(out)]
    assert main([*argv, "--no-progress"]) == 0
    truth, perceived = read_ethucy_file(rows_path), read_ethucy_file(out / "trajectories.txt")
    errors_m, agents_by_id = nearest_truth(truth, perceived)
    summary = json.loads((out / "summary.json").read_text())
    # Measured (emulator seed 0): 148 annotated pedestrians → 154 tracks, 153 trajectories, 677 of the
    # annotations' 705 windows; median error 0.020 m, 95th percentile 0.044 m; 1 trajectory ends
    # nearer another pedestrian than its own (two walking side by side).
    assert 140 <= summary["trajectories"] == len(agents_by_id) <= 170
    assert 0.9 * len(windows_from_rows(truth, "zara01")) <= summary["windows"]
    assert 0.01 <= np.median(errors_m) <= 0.04 and np.percentile(errors_m, 95) < 0.1
    assert sum(len(agents) > 1 for agents in agents_by_id.values()) <= 5
