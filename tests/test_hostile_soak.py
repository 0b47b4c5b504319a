"""The hostile soak (benchmarks/hostile_soak.py) at a small scale: every fault kind at least once, same goals.

Why: the benchmark is the evidence that no request a peer can send breaks the server; this keeps
that evidence current on every change to the service, transport and codec.
"""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

from conftest import REPO_ROOT

sys.path.insert(0, str(REPO_ROOT / "benchmarks"))
import hostile_soak  # noqa: E402  (a script's folder, not a package)

pytestmark = [pytest.mark.slow, pytest.mark.timeout(240)]

# What the protocol itself says these requests get, whatever the server's checks look like inside.
PROTOCOL_STATUS = {
    "duplicate_upload": "ALREADY_EXISTS",
    "evaluation_duplicate": "ALREADY_EXISTS",
    "other_vehicles_task": "PERMISSION_DENIED",
    "evaluation_other_vehicles_task": "PERMISSION_DENIED",
    "header_unknown_client": "NOT_FOUND",
    "pull_unknown_client": "NOT_FOUND",
    "wrong_round": "FAILED_PRECONDITION",
    "wrong_base_version": "FAILED_PRECONDITION",
    "hang_up_mid_stream": "CANCELLED",
    "message_over_grpc_limit": "RESOURCE_EXHAUSTED",
    "total_bytes_huge": "RESOURCE_EXHAUSTED",
}


def test_hostile_requests_get_named_refusals_and_a_correct_round_follows(tmp_path: Path) -> None:
    settings = hostile_soak.SoakSettings(requests=600, seconds=120, threads=4, seed=1)
    result = hostile_soak.run_soak(settings, tmp_path)
    assert result.uncovered_cases == []
    assert result.requests_sent == result.requests_planned >= settings.requests
    assert set(result.by_rpc) == set(hostile_soak.RPCS)
    assert result.failures == [], "UNKNOWN/INTERNAL answers"
    assert result.wrongly_accepted == []
    assert result.unanswered == [], "requests that stalled the server"
    assert result.server_alive
    assert result.server_log_errors == []
    assert result.rss_growth_mb < hostile_soak.GOAL_RSS_GROWTH_MB
    assert result.racing_duplicates == {"OK": 1, "ALREADY_EXISTS": hostile_soak.RACING_COPIES - 1}
    assert result.stalled_heartbeat_s < hostile_soak.GOAL_STALLED_HEARTBEAT_S
    for name, status in PROTOCOL_STATUS.items():
        assert set(result.by_case[name]) == {status}, (name, result.details[name])
    # round 1 ran under the soak, round 2 after it: each the weighted mean of its six acknowledged deltas
    for check, version in ((result.soak_round, 1), (result.normal_round, 2)):
        assert (check.version_after, check.acknowledged) == (version, len(hostile_soak.PARTICIPANTS)), check
        assert check.ok and check.max_abs_error is not None and check.max_abs_error <= hostile_soak.STEP_TOLERANCE
    assert all(result.goals().values()), result.goals()
