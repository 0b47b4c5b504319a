"""The cross-dataset suite: a client per ETH/UCY scene, SDD video and nuScenes city, on fixtures and on the real data."""

from __future__ import annotations

import json
import statistics
from pathlib import Path

import numpy as np
import pytest

from fedvru.common.cli import main
from fedvru.common.data.ethucy import write_ethucy_file
from fedvru.server.trajectory_benchmark import FOLDS

from conftest import datasets_root
from test_dataset_clients import NUSCENES_WALKERS
from test_nuscenes import write_database
from test_sdd import _walker_lines, _write_video

pytestmark = pytest.mark.timeout(300)


def _write_eth_ucy(root: Path) -> None:
    """Each scene's full recording (``<scene>/test``): ten straight walkers at 1 m/s, entering 2 s apart."""
    for scene in FOLDS:
        rows = [(10.0 * (5 * agent + step), float(agent), 0.4 * step, 1.5 * agent)
                for agent in range(10) for step in range(40)]
        write_ethucy_file(root / scene / "test" / f"{scene}.txt", np.asarray(rows))


def _stat(results: dict, experiment: str, method: str, row: str, metric: str = "ade") -> dict:
    return results[experiment][method][row][metric]


def test_fixture_suite_with_nuscenes_reports_every_dataset_and_the_cross_domain_split(tmp_path: Path) -> None:
    pytest.importorskip("nuscenes.nuscenes", reason="nuscenes-devkit is not installed (the fedvru[nuscenes] extra)")
    _write_eth_ucy(tmp_path / "eth_ucy")
    (tmp_path / "sdd").mkdir()
    _write_video(tmp_path / "sdd", [line for track in range(10) for line in _walker_lines(track, "Pedestrian", 25 * 12, 2)])
    write_database(tmp_path / "nuscenes", NUSCENES_WALKERS, version="v1.0-mini", location="boston-seaport")
    out = tmp_path / "out"
    code = main(["benchmark", "cross-dataset", "--eth-ucy", str(tmp_path / "eth_ucy"), "--sdd", str(tmp_path / "sdd"),
                 "--nuscenes", str(tmp_path / "nuscenes" / "v1.0-mini"), "--out", str(out), "--quick", "--window-stride", "1",
                 "--methods", "cv,slstm-local,slstm-fedavg", "--best-of", "1", "--threads", "1"])
    assert code == 0
    results = json.loads((out / "results.json").read_text())
    clients = [*FOLDS, "sdd-fixture-video0", "nuscenes-boston-seaport"]
    assert list(results["in-domain"]["cv"]) == [*FOLDS, "ETH/UCY (mean)", "sdd-fixture-video0", "SDD (mean)",
                                                "nuscenes-boston-seaport", "nuScenes (mean)"]
    assert list(results["cross-domain"]["slstm-fedavg"]) == ["sdd-fixture-video0", "SDD (mean)", "nuscenes-boston-seaport",
                                                             "nuScenes (mean)"]
    for client in clients:  # straight walkers in metres at 2.5 Hz in every dataset: constant velocity is exact
        assert _stat(results, "in-domain", "cv", client)["mean"] == pytest.approx(0.0, abs=1e-3)
    assert _stat(results, "in-domain", "slstm-fedavg", "ETH/UCY (mean)")["mean"] == pytest.approx(
        statistics.fmean(_stat(results, "in-domain", "slstm-fedavg", scene)["mean"] for scene in FOLDS))
    curves = json.loads((out / "curves.json").read_text())
    in_domain, cross_domain = curves["slstm-fedavg"]["in-domain"]["0"], curves["slstm-fedavg"]["cross-domain"]["0"]
    assert [h["completed"] for h in in_domain] == [7, 7]  # five ETH/UCY scenes, one SDD video, one nuScenes city
    assert [h["completed"] for h in cross_domain] == [5, 5]  # only the ETH/UCY scenes train
    assert json.loads((out / "selected.json").read_text())["slstm-local"]["in-domain"]["0"] == [1] * 7
    markdown = (out / "results.md").read_text()
    assert markdown.count("Command: `fedvru benchmark cross-dataset") == markdown.count("### ") == 3


def test_quick_suite_on_the_real_data_runs_fedavg_over_eight_cities(tmp_path: Path) -> None:
    root = datasets_root()
    if not (root / "eth_ucy" / "zara1" / "test").is_dir() or not (root / "sdd" / "estimated_scales.yaml").is_file():
        pytest.skip(f"ETH/UCY or SDD not found under {root} (set FEDVRU_DATASETS)")
    out = tmp_path / "out"
    code = main(["benchmark", "cross-dataset", "--eth-ucy", str(root / "eth_ucy"), "--sdd", str(root / "sdd"), "--out", str(out),
                 "--quick", "--rounds", "1", "--best-of", "1", "--methods", "cv,slstm-fedavg", "--threads", "1"])
    assert code == 0
    results = json.loads((out / "results.json").read_text())
    videos = ["sdd-deathCircle-video2", "sdd-hyang-video8", "sdd-quad-video0"]
    assert list(results["cross-domain"]["cv"]) == [*videos, "SDD (mean)"]
    for scene in FOLDS:
        assert 0.2 < _stat(results, "in-domain", "cv", scene)["mean"] < 1.5  # pedestrians, metres, 4.8 s ahead
    for experiment in ("in-domain", "cross-domain"):
        sdd_mean = _stat(results, experiment, "slstm-fedavg", "SDD (mean)")["mean"]
        assert sdd_mean == pytest.approx(statistics.fmean(_stat(results, experiment, "slstm-fedavg", v)["mean"] for v in videos))
    curves = json.loads((out / "curves.json").read_text())
    assert curves["slstm-fedavg"]["in-domain"]["0"][0]["completed"] == 8
    assert curves["slstm-fedavg"]["cross-domain"]["0"][0]["completed"] == 5
