"""Training throughput of Social-LSTM on this CPU: windows per second and one epoch of the ``eth`` fold.

Why: vehicles train the federated model locally on modest CPUs, so a local epoch must stay short.
Goal: one epoch of the ETH/UCY ``eth`` fold's training windows in under 2 minutes on 2 cores.

Setup. The fold's training windows (``$FEDVRU_DATASETS/eth_ucy/eth/train/*.txt``, default
datasets root ``<repo>/../shared/datasets``) are loaded with ``load_ethucy_dir``. For each
thread count (``torch.set_num_threads``) a fresh, seeded model is warmed up on a few batches,
then trained through ``train_local`` — exactly what a vehicle runs — for one epoch with the
default ``LocalTrainingConfig`` except for ``--batch-size``. An epoch is every training window
once; a step is one batch: collate, the model's loss (forward with teacher forcing), backward,
gradient clipping and the Adam step. ``--quick`` trains on a tenth of the windows and
extrapolates the epoch time from the measured throughput.

Figures per thread count: windows/s and agents/s (training windows and agent trajectories per
wall second), ms per step, the epoch's wall time and the process CPU time spent in it (on a shared
machine a CPU time far below threads × wall time means the cores were busy elsewhere).

    python benchmarks/train_throughput.py [--threads 2,1] [--batch-size 16] [--model slstm]
        [--out DIR] [--quick]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shlex
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from fedvru.common.data.ethucy import load_ethucy_dir
from fedvru.common.models.registry import build_model
from fedvru.common.training.local import LocalTrainingConfig, train_local
from fedvru.common.data.windows import SceneWindow

REPO_ROOT = Path(__file__).resolve().parent.parent
DEFAULT_OUT = Path(__file__).resolve().parent / "results"
RESULT_FILE = "train_throughput.json"
FOLD = "eth"
GOAL_EPOCH_S = 120.0
GOAL_THREADS = 2
QUICK_FRACTION = 0.1
WARMUP_WINDOWS = 64
SEED = 0


@dataclass(frozen=True)
class Measurement:
    threads: int
    windows: int
    agents: int
    steps: int
    wall_s: float
    cpu_s: float
    windows_per_s: float
    agents_per_s: float
    ms_per_step: float
    epoch_s: float  # measured, or extrapolated to the whole fold with --quick
    mean_loss: float


def datasets_root() -> Path:
    return Path(os.environ.get("FEDVRU_DATASETS", REPO_ROOT.parent / "shared" / "datasets"))


def measure(
    model_name: str, windows: Sequence[SceneWindow], epoch_windows: int, threads: int, batch_size: int
) -> Measurement:
    """One timed epoch of ``train_local`` over ``windows`` on ``threads`` intra-op threads."""
    torch.set_num_threads(threads)
    torch.manual_seed(SEED)
    model = build_model(model_name)
    config = LocalTrainingConfig(batch_size=batch_size, seed=SEED)
    train_local(model, windows[:WARMUP_WINDOWS], config)
    cpu_started_s = time.process_time()
    result = train_local(model, windows, config)
    cpu_s = time.process_time() - cpu_started_s
    windows_per_s = len(windows) / result.duration_s
    return Measurement(
        threads=threads,
        windows=len(windows),
        agents=result.num_examples,
        steps=result.local_steps,
        wall_s=result.duration_s,
        cpu_s=cpu_s,
        windows_per_s=windows_per_s,
        agents_per_s=result.num_examples / result.duration_s,
        ms_per_step=1000 * result.duration_s / result.local_steps,
        epoch_s=epoch_windows / windows_per_s,
        mean_loss=result.mean_loss,
    )


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--threads", default="2,1", help="comma-separated torch thread counts (default: 2,1)")
    parser.add_argument(
        "--batch-size", type=int, default=LocalTrainingConfig.batch_size, help="windows per step (default: 16)"
    )
    parser.add_argument("--model", default="slstm", help="registered model with default hparams (default: slstm)")
    parser.add_argument(
        "--out", type=Path, default=DEFAULT_OUT, help=f"folder for {RESULT_FILE} (default: benchmarks/results)"
    )
    parser.add_argument(
        "--quick", action="store_true", help=f"train on {100 * QUICK_FRACTION:.0f}%% of the windows and extrapolate"
    )
    args = parser.parse_args(argv)
    try:
        args.threads = [int(value) for value in args.threads.split(",") if value]
    except ValueError:
        parser.error(f"--threads must be comma-separated integers, got {args.threads!r}")
    if not args.threads or min(args.threads) < 1 or args.batch_size < 1:
        parser.error("--threads and --batch-size must be >= 1")
    return args


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    train_dir = datasets_root() / "eth_ucy" / FOLD / "train"
    if not train_dir.is_dir():
        print(f"train_throughput: {train_dir} not found; set FEDVRU_DATASETS", file=sys.stderr)
        return 2
    all_windows = load_ethucy_dir(train_dir)
    order = np.random.default_rng(SEED).permutation(len(all_windows))
    count = max(args.batch_size, round(QUICK_FRACTION * len(all_windows))) if args.quick else len(all_windows)
    windows = [all_windows[index] for index in order[:count]]
    params = sum(param.numel() for param in build_model(args.model).parameters())
    load_average = list(os.getloadavg())
    measurements = [
        measure(args.model, windows, len(all_windows), threads, args.batch_size) for threads in args.threads
    ]
    at_goal_threads = [m for m in measurements if m.threads == GOAL_THREADS]
    summary: dict[str, Any] = {
        "benchmark": "train_throughput",
        "command": shlex.join([sys.executable, *sys.argv]),
        "config": {
            "model": args.model,
            "params": params,
            "fold": FOLD,
            "fold_windows": len(all_windows),
            "fold_agents": sum(window.num_agents for window in all_windows),
            "measured_windows": len(windows),
            "batch_size": args.batch_size,
            "quick": args.quick,
        },
        "machine": {
            "platform": platform.platform(),
            "python": platform.python_version(),
            "torch": torch.__version__,
            "cpu_count": os.cpu_count(),
            "load_average_at_start": load_average,
        },
        "results": [asdict(m) for m in measurements],
        "goal": {
            "epoch_s_below": GOAL_EPOCH_S,
            "threads": GOAL_THREADS,
            "met": at_goal_threads[0].epoch_s < GOAL_EPOCH_S if at_goal_threads else None,
        },
    }
    args.out.mkdir(parents=True, exist_ok=True)
    out_file = args.out / RESULT_FILE
    out_file.write_text(json.dumps(summary, indent=2) + "\n")
    kind = "extrapolated from a tenth" if args.quick else "measured"
    print(
        f"{args.model} ({params:,} parameters), fold {FOLD}: {len(all_windows)} training windows, "
        f"batch {args.batch_size}, load average {load_average[0]:.1f}"
    )
    for m in measurements:
        print(
            f"  {m.threads} thread(s): {m.windows_per_s:6.1f} windows/s  {m.agents_per_s:7.0f} agents/s  "
            f"{m.ms_per_step:6.1f} ms/step  epoch {m.epoch_s:6.1f} s "
            f"({kind}; CPU {m.cpu_s:.1f} s in {m.wall_s:.1f} s wall)"
        )
    if at_goal_threads:
        verdict = "met" if summary["goal"]["met"] else "NOT met"
        print(f"  goal: epoch < {GOAL_EPOCH_S:.0f} s on {GOAL_THREADS} threads: {verdict}")
    print(f"  written to {out_file}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
