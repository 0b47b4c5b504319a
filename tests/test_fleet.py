"""Whole fleets as separate processes: the simulate command, and a server killed mid-round."""

from __future__ import annotations

import json
import os
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest

from fedvru.common.retry_policy import reconnect_window_s
from conftest import REPO_ROOT, fedvru_process

pytestmark = [pytest.mark.slow, pytest.mark.timeout(400)]

# The kill -9 test's vehicles retry quickly, so the restarted server's grace derives from these.
CLIENT_MAX_BACKOFF_S = 1.0
CLIENT_RPC_TIMEOUT_S = 5.0


def test_simulate_runs_a_fleet_and_ade_falls(tmp_path: Path) -> None:
    out = tmp_path / "sim"
    result = subprocess.run(
        [sys.executable, "-m", "fedvru.common.cli", "simulate", "--clients", "3", "--rounds", "4", "--out", str(out),
         "--round-timeout-s", "20", "--max-slowdown", "2"],
        capture_output=True, text=True, timeout=360, cwd=REPO_ROOT,
    )
    assert result.returncode == 0, result.stdout + result.stderr
    history = json.loads((out / "history.json").read_text())
    assert [entry["round"] for entry in history] == [1, 2, 3, 4]
    required = {"round", "selected", "completed", "late", "rejected", "train_loss", "ade", "fde", "duration_s",
                "bytes_up", "bytes_down"}
    for entry in history:
        assert required <= entry.keys()
        assert entry["selected"] == 3 and entry["completed"] == 3 and entry["bytes_up"] > 0
    assert history[-1]["ade"] < history[0]["ade"]
    assert "train_loss" in result.stdout and "history.json" in result.stdout
    assert "TLS, vehicles authenticated by tokens" in (out / "logs" / "server.log").read_text()


def _server_args(state_dir: Path, port: int) -> list[str]:
    return [
        "fedvru.server", f"--state-dir={state_dir}", f"--listen-address=127.0.0.1:{port}", "--num-rounds=4",
        "--min-available-clients=2", "--min-fit-clients=2", "--min-fit-results=1", "--round-timeout-s=6",
        "--eval-every=0", "--metrics-port=0", "--heartbeat-interval-s=1", "--max-long-poll-s=2",
        '--model-hparams-json={"hidden_dim": 16, "embedding_dim": 8}', "--insecure",
        f"--resume-grace-s={reconnect_window_s(CLIENT_MAX_BACKOFF_S, CLIENT_RPC_TIMEOUT_S)}",
    ]


def _client_args(tmp_path: Path, port: int, index: int, dropout: float) -> list[str]:
    return [
        "fedvru.client", f"--server-address=127.0.0.1:{port}", f"--state-dir={tmp_path / f'vehicle-{index}'}",
        f"--shard-index={index}", "--num-shards=2", f"--dropout-probability={dropout}", "--long-poll-s=2",
        "--initial-backoff-s=0.2", f"--max-backoff-s={CLIENT_MAX_BACKOFF_S}", f"--rpc-timeout-s={CLIENT_RPC_TIMEOUT_S}",
        "--insecure",
    ]


def _open_round_with_journaled_update(db_path: Path) -> tuple[int, int, list[str]] | None:
    if not db_path.exists():
        return None
    try:
        with sqlite3.connect(f"file:{db_path}?mode=ro", uri=True, timeout=5) as db:
            row = db.execute("SELECT round, attempt FROM rounds WHERE phase='fit'").fetchone()
            if row is None:
                return None
            tasks = [t for (t,) in db.execute("SELECT task_id FROM updates WHERE round=? AND attempt=?", row)]
    except sqlite3.OperationalError:  # the server has not created its schema yet
        return None
    return (row[0], row[1], tasks) if tasks else None


def test_kill_9_mid_round_loses_and_double_counts_nothing(tmp_path: Path, unused_tcp_port: int) -> None:
    state_dir = tmp_path / "state"
    db_path = state_dir / "federation.sqlite3"
    logs = tmp_path
    server = fedvru_process(_server_args(state_dir, unused_tcp_port), logs / "server-1.log")
    # vehicle 1 never answers, so every round stays open until its deadline with one update journaled
    clients = [
        fedvru_process(_client_args(tmp_path, unused_tcp_port, 0, 0.0), logs / "vehicle-0.log"),
        fedvru_process(_client_args(tmp_path, unused_tcp_port, 1, 1.0), logs / "vehicle-1.log"),
    ]
    try:
        deadline = time.monotonic() + 120
        crashed = None
        while crashed is None or crashed[0] < 2:  # crash in round 2, after a round was completed
            assert time.monotonic() < deadline, (logs / "server-1.log").read_text()[-3000:]
            crashed = _open_round_with_journaled_update(db_path)
            time.sleep(0.1)
        os.kill(server.pid, signal.SIGKILL)
        server.wait()
        time.sleep(1.0)
        server = fedvru_process(_server_args(state_dir, unused_tcp_port), logs / "server-2.log")
        assert server.wait(timeout=180) == 0, (logs / "server-2.log").read_text()[-3000:]
        for client in clients:
            assert client.wait(timeout=60) == 0
    finally:
        for process in [server, *clients]:
            if process.poll() is None:
                process.kill()
    round_number, attempt, journaled = crashed
    with sqlite3.connect(db_path) as db:
        done = db.execute("SELECT round, attempt, stats FROM rounds WHERE phase='done' ORDER BY round").fetchall()
        updates = db.execute(
            "SELECT task_id, num_examples FROM updates WHERE round=? AND attempt=?", (round_number, attempt)
        ).fetchall()
        models = db.execute("SELECT COUNT(*) FROM models").fetchone()[0]
    assert [r for r, _, _ in done] == [1, 2, 3, 4] and models == 5
    crashed_stats = json.loads(next(s for r, a, s in done if (r, a) == (round_number, attempt)))
    assert set(journaled) <= {task for task, _ in updates}  # nothing accepted before the crash was lost
    assert crashed_stats["completed"] == len(updates)  # ... nor counted twice
    assert crashed_stats["num_examples"] == sum(n for _, n in updates)
    assert "resumed round" in (logs / "server-2.log").read_text()
