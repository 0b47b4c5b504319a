"""The leave-one-scene-out benchmark harness on the real ETH/UCY files (quick mode)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from fedvru.common.cli import main
from conftest import datasets_root

pytestmark = pytest.mark.timeout(300)

WALL_CLOCK_KEYS = {"duration_s", "phases"}


def without_wall_clock(value: object) -> object:
    """The learning figures of a benchmark output, without the timings that differ between any two runs."""
    if isinstance(value, dict):
        return {key: without_wall_clock(item) for key, item in value.items() if key not in WALL_CLOCK_KEYS}
    if isinstance(value, list):
        return [without_wall_clock(item) for item in value]
    return value


def test_quick_benchmark_writes_tables_curves_and_plots(tmp_path: Path) -> None:
    data = datasets_root() / "eth_ucy"
    if not (data / "zara1" / "train").is_dir():
        pytest.skip(f"ETH/UCY data not found under {data} (set FEDVRU_DATASETS)")
    out = tmp_path / "bench"
    code = main(["benchmark", "trajectories", "--data", str(data), "--out", str(out), "--quick", "--scenes", "zara1",
                 "--methods", "cv,slstm-central,slstm-fedprox", "--threads", "1"])
    assert code == 0
    results = json.loads((out / "results.json").read_text())
    assert set(results) == {"cv", "slstm-central", "slstm-fedprox"}
    assert results["cv"]["zara1"]["ade"] == pytest.approx(0.43, abs=0.01)  # the known constant-velocity figure
    assert results["cv"]["avg"] == results["cv"]["zara1"]
    best = json.loads((out / "results_best_of_20.json").read_text())
    assert set(best) == {"slstm-central", "slstm-fedprox"}
    curves = json.loads((out / "curves.json").read_text())
    assert [h["round"] for h in curves["slstm-fedprox"]["zara1"]] == [1, 2]
    kept_round = min(curves["slstm-fedprox"]["zara1"], key=lambda h: h["ade"])["round"]
    assert "| ZARA1 |" in (out / "results.md").read_text()
    assert "Epoch / round kept (best validation ADE)" in (out / "results.md").read_text()
    assert json.loads((out / "selected.json").read_text()) == {"slstm-central": {"zara1": [1]},
                                                               "slstm-fedprox": {"zara1": [kept_round]}}
    assert (out / "plots" / "samples_zara1.png").stat().st_size > 10_000
    assert (out / "plots" / "federated_curves.png").stat().st_size > 10_000


def test_parallel_folds_give_the_serial_numbers(tmp_path: Path) -> None:
    data = datasets_root() / "eth_ucy"
    if not (data / "zara1" / "train").is_dir():
        pytest.skip(f"ETH/UCY data not found under {data} (set FEDVRU_DATASETS)")
    common = ["benchmark", "trajectories", "--data", str(data), "--quick", "--scenes", "zara1,hotel",
              "--methods", "cv,slstm-fedavg", "--threads", "1"]
    assert main([*common, "--out", str(tmp_path / "serial")]) == 0
    assert main([*common, "--out", str(tmp_path / "parallel"), "--workers", "2"]) == 0
    for name in ("results.json", "results_best_of_20.json", "curves.json", "selected.json"):
        serial = without_wall_clock(json.loads((tmp_path / "serial" / name).read_text()))
        parallel = without_wall_clock(json.loads((tmp_path / "parallel" / name).read_text()))
        assert parallel == serial, name
        assert list(parallel["slstm-fedavg"]) == ["zara1", "hotel"] + (["avg"] if name.startswith("results") else [])
