"""benchmarks/vs_flower.py end to end in its quick mode: it must keep working, not be fast here.

Flower's current runtime starts a ClientApp process per message and needs well over a minute for
the quick mode's two rounds on this machine, so the test runs fedvru against Flower legacy only.
"""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import REPO_ROOT

BENCHMARK = REPO_ROOT / "benchmarks" / "vs_flower.py"
EXIT_NO_FLOWER = 3  # vs_flower.EXIT_NO_FLOWER; the module itself cannot be imported without flwr


def test_vs_flower_says_so_when_flwr_is_missing() -> None:
    hide_flwr = f"import runpy, sys; sys.modules['flwr'] = None; runpy.run_path({str(BENCHMARK)!r}, run_name='__main__')"
    result = subprocess.run([sys.executable, "-c", hide_flwr, "--quick"], capture_output=True, text=True, timeout=60)
    assert result.returncode == EXIT_NO_FLOWER, result.stdout + result.stderr
    assert "Flower is not installed" in result.stderr and "pip install --no-deps flwr==1.42.0" in result.stderr


@pytest.mark.slow
@pytest.mark.skipif(
    importlib.util.find_spec("flwr") is None,
    reason="flwr is not installed: pip install -e '.[bench]' && pip install --no-deps flwr==1.42.0",
)
@pytest.mark.timeout(300)  # 89 s on this 2-core machine at load 13-15 (the benchmark alone: ~40 CPU-s); longer when busier
def test_vs_flower_quick_runs_both_systems(tmp_path: Path) -> None:
    benchmark = subprocess.Popen(
        [sys.executable, str(BENCHMARK), "--quick", "--systems", "fedvru,flower-legacy", "--out", str(tmp_path)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO_ROOT,
    )
    try:
        stdout, stderr = benchmark.communicate(timeout=280)
    finally:  # SIGTERM, not run()'s SIGKILL: the benchmark then ends the server and client processes it started
        if benchmark.poll() is None:
            benchmark.terminate()
            benchmark.communicate(timeout=15)
    assert benchmark.returncode == 0, stdout + stderr
    report = json.loads((tmp_path / "vs_flower.json").read_text())
    assert set(report["results"]) == {"fedvru", "flower-legacy"}
    for system, entry in report["results"].items():
        # run_system raised unless every round of the federation aggregated all 3 clients' updates
        assert entry["clients"] == 3 and entry["rounds_measured"] == 1, system
        for figure in ("round_s", "cpu_s_per_round", "server_cpu_s_per_round", "clients_cpu_s_per_round"):
            assert entry[figure]["median"] > 0, (system, figure)
    assert report["ratios"]["flower-legacy"]["round_median"] > 0
    assert report["goal"]["verdict"] in {"PASS", "FAIL"}
    assert report["versions"]["flwr"] and report["machine"]["load_average_at_end"]
    assert "goal fedvru <= 0.5 x flower-legacy" in stdout
