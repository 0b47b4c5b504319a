"""The fleet-scale benchmark (benchmarks/fleet_scale.py) in its quick mode: a small fleet, TLS and tokens on.

Why: the benchmark is the evidence that the server keeps a large fleet connected and runs full
rounds; this keeps the benchmark itself working (a real server process, real gRPC, one
connection per vehicle) on every change to the server, the protocol or the PKI.
"""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

from conftest import REPO_ROOT

sys.path.insert(0, str(REPO_ROOT / "benchmarks"))
import fleet_scale  # noqa: E402  (a script's folder, not a package)

pytestmark = [pytest.mark.slow, pytest.mark.timeout(120)]


def test_quick_fleet_completes_every_round_with_every_vehicles_update(tmp_path: Path) -> None:
    (plan,), _ = fleet_scale.parse_plans(["--quick"])
    result = fleet_scale.run_fleet(plan, tmp_path)
    assert result.finished and result.every_round_full, result.rounds
    assert result.errors == {}
    assert result.window.calls["UploadUpdate"] == result.accepted_updates == plan.vehicles * plan.rounds
    assert result.server_sockets >= plan.vehicles  # a connection of its own per vehicle
    assert result.cpu_ms_per_update is not None and result.cpu_ms_per_update > 0
    # the small model travels inline with its task: a pull and an upload per update, no download
    assert "DownloadModel" not in result.window.calls and result.calls_per_update == pytest.approx(2, abs=0.1)
    assert result.reference_calls >= fleet_scale.REFERENCE_CALLS // 2 and result.reference_server_cpu_s > 0
    assert result.idle is not None and result.idle.seconds >= plan.idle_s
    assert result.server_at_end.hwm_kib >= result.server_at_end.rss_kib > 0
    assert result.update_bytes > 0 and result.model_bytes > 0
