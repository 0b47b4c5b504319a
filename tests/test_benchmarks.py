"""Benchmark scripts run end to end in their quick mode: they must keep working, not be fast here."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import REPO_ROOT, datasets_root

pytestmark = pytest.mark.slow


@pytest.mark.timeout(120)
def test_round_overhead_quick(tmp_path: Path) -> None:
    result = subprocess.run(
        [sys.executable, str(REPO_ROOT / "benchmarks" / "round_overhead.py"), "--quick", "--out", str(tmp_path)],
        capture_output=True, text=True, timeout=110, cwd=REPO_ROOT,
    )
    assert result.returncode == 0, result.stdout + result.stderr
    report = json.loads((tmp_path / "round_overhead.json").read_text())
    by_encoding = {entry["encoding"]: entry for entry in report["results"]}
    assert set(by_encoding) == {"raw", "fp16", "int8", "topk"}
    assert by_encoding["int8"]["bytes_up_per_round"] <= 0.26 * by_encoding["raw"]["bytes_up_per_round"]
    for entry in by_encoding.values():
        assert entry["rounds_measured"] == 2
        assert entry["bytes_up_per_round"] > 0 and entry["bytes_down_per_round"] > 0
        for timing in ("round_ms", "fit_ms", "compute_max_ms", "own_work_max_ms", "end_to_end_max_ms"):
            assert entry[timing]["median"] > 0, timing
        for measured in entry["rounds"]:  # a client's phases nest: compute within own work within end to end
            assert measured["compute_max_s"] <= measured["own_work_max_s"] <= measured["end_to_end_max_s"]
            assert measured["overhead_b_s"] <= measured["overhead_c_s"] <= measured["overhead_a_s"]
        # the server's own telemetry, over the measured rounds only: 3 clients x 2 rounds, 2 closes
        assert entry["update_processing"]["count"] == 6 and entry["update_processing"]["mean_ms"] > 0
        assert entry["round_close"]["count"] == 2 and entry["round_close"]["mean_ms"] > 0
    assert report["machine"]["cpu_count"] >= 1 and report["command"]
    assert "overhead_c" in result.stdout and "overhead_a" in result.stdout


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
