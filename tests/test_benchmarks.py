"""Benchmark scripts run end to end in their quick mode: they must keep working, not be fast here."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import REPO_ROOT, datasets_root

pytestmark = pytest.mark.slow


@pytest.mark.timeout(300)
def test_round_overhead_quick(tmp_path: Path) -> None:
    # its rounds take a second; the time goes to five processes importing torch, minutes on a loaded machine
    result = subprocess.run(
        [sys.executable, str(REPO_ROOT / "benchmarks" / "round_overhead.py"), "--quick", "--out", str(tmp_path)],
        capture_output=True, text=True, timeout=290, cwd=REPO_ROOT,
    )
    assert result.returncode == 0, result.stdout + result.stderr
    report = json.loads((tmp_path / "round_overhead.json").read_text())
    by_encoding = {entry["encoding"]: entry for entry in report["results"]}
    assert set(by_encoding) == {"raw", "fp16", "int8", "topk"}
    assert by_encoding["int8"]["bytes_up_per_round"] <= 0.26 * by_encoding["raw"]["bytes_up_per_round"]
    steps = list(report["definitions"]["phases"])  # every step the server marks, explained, in its order
    assert steps == ["dispatch", "first_result", "last_result", "close", "aggregate", "commit", "publish"]
    for entry in by_encoding.values():
        assert entry["rounds_measured"] == 2
        assert entry["bytes_up_per_round"] > 0 and entry["bytes_down_per_round"] > 0
        assert entry["round_ms"]["median"] > 0 and entry["server_cpu_ms"]["median"] > 0
        medians = [entry["phases_ms"][step] for step in steps]
        assert medians == sorted(medians) and medians[-1] <= entry["round_ms"]["median"]
        for measured in entry["rounds"]:  # the server's marks keep their order, within the round
            offsets = [measured["phases_s"][step] for step in steps]
            assert 0 <= offsets[0] and offsets == sorted(offsets) and offsets[-1] <= measured["round_s"]
            assert measured["server_cpu_s"] > 0 and measured["clients_cpu_s"] > 0
    assert report["machine"]["cpu_count"] >= 1 and report["command"]
    assert "server cpu ms" in result.stdout and "publish" in result.stdout


@pytest.mark.timeout(120)
def test_tracking_speed_checks_every_sequence_against_the_reference(tmp_path: Path) -> None:
    mot15 = datasets_root() / "mot15"
    if not any(mot15.glob("*/det.txt")):
        pytest.skip(f"MOT15 sequences not found under {mot15} (set FEDVRU_DATASETS)")
    result = subprocess.run(
        [sys.executable, str(REPO_ROOT / "benchmarks" / "tracking_speed.py"), "--data", str(mot15), "--repeats", "1",
         "--out", str(tmp_path)],
        capture_output=True, text=True, timeout=110, cwd=REPO_ROOT,
    )
    assert result.returncode == 0, result.stdout + result.stderr
    report = json.loads((tmp_path / "tracking_speed.json").read_text())
    assert len(report["sequences"]) == 11 and report["all_identical"]
    assert report["total_frames"] == 5500 and report["fps"] > 0


@pytest.mark.timeout(300)
def test_startup_benchmark_times_help_a_fresh_server_and_a_restart(tmp_path: Path) -> None:
    result = subprocess.run(
        [sys.executable, str(REPO_ROOT / "benchmarks" / "startup.py"), "--repeats", "1", "--out", str(tmp_path)],
        capture_output=True, text=True, timeout=290, cwd=REPO_ROOT,
    )
    assert result.returncode == 0, result.stdout + result.stderr
    report = json.loads((tmp_path / "startup.json").read_text())
    assert set(report["figures"]) == {"help", "server_serving", "server_restart"}
    for spread in report["figures"].values():
        assert len(spread["runs_s"]) == 1 and 0 < spread["median_s"] == spread["max_s"] < 60
    assert set(report["goals"]) == {"fedvru --help < 1 s", "server serving within 2 s of launch"}


@pytest.mark.timeout(300)
def test_privacy_utility_runs_the_non_private_reference_and_dp_beside_it(tmp_path: Path) -> None:
    result = subprocess.run(
        [sys.executable, str(REPO_ROOT / "benchmarks" / "privacy_utility.py"), "--quick", "--out", str(tmp_path)],
        capture_output=True, text=True, timeout=290, cwd=REPO_ROOT,
    )
    assert result.returncode == 0, result.stdout + result.stderr
    report = json.loads((tmp_path / "privacy_utility.json").read_text())
    off, on = report["rows"]
    assert (off["noise_multiplier"], off["epsilon"], off["ade_ratio_to_non_private"]) == (0.0, None, 1.0)
    assert on["noise_multiplier"] == 1.0 and 0 < on["epsilon"] < 10 and on["ade_m"] > 0
    assert report["vehicles_per_scene"] == 5 and 0 < report["fleet_vehicles"] <= 20 and report["fleet_build_s"] > 0
    assert (tmp_path / "privacy_utility.png").stat().st_size > 0
    logged = (tmp_path / "privacy_utility_runs.jsonl").read_text().splitlines()
    assert len(logged) == 2  # every run logged as it ended
    again = subprocess.run(  # an interrupted grid is summarised from its log, the same figures
        [sys.executable, str(REPO_ROOT / "benchmarks" / "privacy_utility.py"), "--quick", "--out", str(tmp_path / "again"),
         "--from-runs", str(tmp_path / "privacy_utility_runs.jsonl")],
        capture_output=True, text=True, timeout=120, cwd=REPO_ROOT,
    )
    assert again.returncode == 0, again.stdout + again.stderr
    assert json.loads((tmp_path / "again" / "privacy_utility.json").read_text())["rows"] == report["rows"]
