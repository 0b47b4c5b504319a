"""How long fedvru takes to start: ``fedvru --help``, and a server from launch to serving.

Why: an operator restarting a crashed server, or a vehicle's supervisor restarting its client,
waits for this; commands that import torch, gRPC and OpenCV before parsing their arguments took
3.5-6 s each.

Definitions, each over ``--repeats`` fresh processes (the median and the largest reported):

* help: wall time of ``fedvru --help`` until it exits.
* server serving: wall time from launching ``fedvru server`` (plaintext on 127.0.0.1, a fresh
  state folder, a free port, the default model) until the gRPC health service answers SERVING
  for the federation service. The health check is polled every 20 ms, so the figure is at most
  20 ms late.
* server restart: the same, launched on the state folder a killed (SIGKILL) server left behind,
  so the store is opened and the model and open round recovered.

    python benchmarks/startup.py [--repeats 5] [--out DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import grpc
from grpc_health.v1 import health_pb2, health_pb2_grpc

from round_overhead import machine_info

SERVICE_NAME = "fedvru.v1.Federation"
DEFAULT_OUT = Path(__file__).resolve().parent / "results"
RESULT_FILE = "startup.json"
POLL_S = 0.02
LAUNCH_TIMEOUT_S = 60.0
GOAL_HELP_S = 1.0
GOAL_SERVING_S = 2.0


class StartupError(RuntimeError):
    """A process did not start as it should."""


@dataclass(frozen=True)
class Spread:
    median_s: float
    max_s: float
    runs_s: list[float]

    @classmethod
    def of(cls, runs_s: list[float]) -> Spread:
        return cls(statistics.median(runs_s), max(runs_s), runs_s)


def fedvru_command(*args: str) -> list[str]:
    return [sys.executable, "-m", "fedvru.common.cli", *args]


def time_help() -> float:
    started = time.perf_counter()
    subprocess.run(fedvru_command("--help"), check=True, stdout=subprocess.DEVNULL)
    return time.perf_counter() - started


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return int(probe.getsockname()[1])


def _serving(address: str) -> bool:
    with grpc.insecure_channel(address) as channel:
        try:
            answer = health_pb2_grpc.HealthStub(channel).Check(health_pb2.HealthCheckRequest(service=SERVICE_NAME), timeout=0.5)
        except grpc.RpcError:
            return False
    return answer.status == health_pb2.HealthCheckResponse.SERVING


def launch_until_serving(state_dir: Path, log_path: Path) -> tuple[subprocess.Popen[bytes], float]:
    """A server process and the seconds from its launch to its first SERVING answer."""
    address = f"127.0.0.1:{free_port()}"
    command = fedvru_command(
        "server", "--insecure", f"--listen-address={address}", "--metrics-port=0", f"--state-dir={state_dir}",
        "--num-rounds=1000", "--min-available-clients=1000",
    )
    with log_path.open("ab") as log:
        started = time.perf_counter()
        process = subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT)
    while not _serving(address):
        if process.poll() is not None:
            raise StartupError(f"the server exited with {process.returncode} before serving; see {log_path}")
        if time.perf_counter() - started > LAUNCH_TIMEOUT_S:
            process.kill()
            raise StartupError(f"the server did not serve within {LAUNCH_TIMEOUT_S:.0f} s; see {log_path}")
        time.sleep(POLL_S)
    return process, time.perf_counter() - started


def time_server(work_dir: Path) -> tuple[float, float]:
    """Fresh start and restart after SIGKILL on the same state folder."""
    state_dir = work_dir / "state"
    log_path = work_dir / "server.log"
    first, fresh_s = launch_until_serving(state_dir, log_path)
    first.send_signal(signal.SIGKILL)
    first.wait()
    second, restart_s = launch_until_serving(state_dir, log_path)
    second.terminate()
    second.wait(timeout=30)
    return fresh_s, restart_s


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5, help="fresh processes per figure (default: 5)")
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT, help=f"folder for {RESULT_FILE} (default: benchmarks/results)")
    args = parser.parse_args(argv)
    if args.repeats < 1:
        parser.error("--repeats must be >= 1")
    machine = machine_info()
    help_runs, fresh_runs, restart_runs = [], [], []
    for _ in range(args.repeats):
        help_runs.append(time_help())
        work_dir = Path(tempfile.mkdtemp(prefix="fedvru-startup-"))
        try:
            fresh_s, restart_s = time_server(work_dir)
        finally:
            shutil.rmtree(work_dir, ignore_errors=True)
        fresh_runs.append(fresh_s)
        restart_runs.append(restart_s)
    figures = {"help": Spread.of(help_runs), "server_serving": Spread.of(fresh_runs), "server_restart": Spread.of(restart_runs)}
    print(f"{'what':16} {'median s':>9} {'max s':>7}   (over {args.repeats} fresh processes; load {os.getloadavg()[0]:.1f})")
    for name, spread in figures.items():
        print(f"{name:16} {spread.median_s:9.2f} {spread.max_s:7.2f}")
    goals = {
        f"fedvru --help < {GOAL_HELP_S:g} s": figures["help"].max_s < GOAL_HELP_S,
        f"server serving within {GOAL_SERVING_S:g} s of launch": figures["server_serving"].max_s <= GOAL_SERVING_S,
    }
    for goal, met in goals.items():
        print(f"{'PASS' if met else 'FAIL':5} {goal} (largest of the runs)")
    args.out.mkdir(parents=True, exist_ok=True)
    out_file = args.out / RESULT_FILE
    report = {"machine": machine, "repeats": args.repeats, "figures": {k: asdict(v) for k, v in figures.items()}, "goals": goals}
    out_file.write_text(json.dumps(report, indent=2) + "\n")
    print(f"wrote {out_file}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
