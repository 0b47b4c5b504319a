"""Privacy against utility: ADE/FDE against ε(δ) of client-level DP-FedAvg on a fleet of virtual vehicles.

Why: a privacy budget is only worth its utility cost, and that cost depends on how many
vehicles share each round's noise (the noise on the mean falls as z·C/(q·N)). Each federation
runs through the one round driver in memory (``fedvru simulate --in-memory``'s code path: the
same server, store, strategy and DP aggregator as over gRPC), once per noise multiplier z and
seed; the fleet (its shards' windows, from ``--data-seed``) is built once, timed, and takes part
in every federation. A synthetic fleet's vehicles share simulated scenes, ``--vehicles-per-scene``
to a scene, each holding the pedestrians dealt to it: a fleet of thousands costs one simulation
per scene instead of one per vehicle.
z = 0 is DP off (plain FedAvg, example-weighted); every z > 0 is DP-FedAvg with Poisson
sampling at rate ``--fraction-fit``, clip norm ``--clip-norm`` and the RDP accountant. The
utility is the federated evaluation after the last round over every vehicle's test windows.

    python benchmarks/privacy_utility.py [--vehicles 500] [--vehicles-per-scene 1] [--rounds 10]
        [--noise-multipliers 0 0.5 1 2] [--seeds 0 1 2] [--data ETH/UCY folder] [--out DIR] [--quick]

Prints the table (mean ± std over seeds) and writes ``privacy_utility[_<name>].json`` and a plot
of ADE against ε beside it.
"""

from __future__ import annotations

import argparse
import functools
import json
import statistics
import sys
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import torch
from matplotlib.figure import Figure
from matplotlib.ticker import NullFormatter, ScalarFormatter

from fedvru.common.data.datasets import (
    DEFAULT_DURATION_S,
    DealtRecordings,
    EmptyShardError,
    LabelledRows,
    PedestrianShare,
    synthetic_scene_shares,
)
from fedvru.common.data.ethucy import ethucy_files, read_ethucy_file
from fedvru.common.models.registry import build_model
from fedvru.server.config import ServerConfig
from fedvru.server.memory_fleet import VirtualVehicle, run_in_memory
from fedvru.server.simulation import SimulationPlan, server_settings
from round_overhead import machine_info

DEFAULT_OUT = Path(__file__).resolve().parent / "results"
GOAL_EPSILON = 8.0
GOAL_ADE_RATIO = 1.10  # within 10 % of the non-private model's ADE at ε <= GOAL_EPSILON


@dataclass(frozen=True)
class Run:
    noise_multiplier: float
    seed: int
    epsilon: float | None
    ade_m: float
    fde_m: float
    wall_s: float
    rounds: int


def _plan(args: argparse.Namespace, vehicles: int, seed: int, out_dir: Path) -> SimulationPlan:
    return SimulationPlan(
        clients=vehicles, rounds=args.rounds, out_dir=out_dir, data=None, dataset="ethucy", seed=seed,
        strategy="fedavg", proximal_mu=0.0, trim_fraction=0.1, krum_byzantine=1, krum_select=1,
        fraction_fit=args.fraction_fit, round_timeout_s=args.round_timeout_s, local_epochs=args.local_epochs,
        update_encoding="raw", max_slowdown=1.0, dropout_probability=0.0, eval_every=args.rounds,
        perceive_shards=False,
        optimisation={
            "model": args.model, "model_hparams_json": args.model_hparams_json, "learning_rate": args.learning_rate,
            "batch_size": args.batch_size,
            "server_learning_rate": args.server_learning_rate, "server_momentum": args.server_momentum,
        },
    )


def _privacy(args: argparse.Namespace, noise_multiplier: float) -> dict[str, object]:
    if noise_multiplier == 0:
        return {}
    return {"dp_noise_multiplier": noise_multiplier, "dp_clip_norm": args.clip_norm, "dp_delta": args.delta}


def _ethucy_recordings(folder: Path) -> list[LabelledRows]:
    return [LabelledRows(path.stem, read_ethucy_file(path), None) for path in ethucy_files(folder)]


def ethucy_shares(folder: Path, vehicles: int) -> list[PedestrianShare]:
    """``vehicles`` vehicles sharing every recording of ``folder``, dealt by pedestrian: a fleet of hundreds cannot
    cut eight recordings into time ranges."""
    recordings = DealtRecordings(str(folder), functools.partial(_ethucy_recordings, folder), vehicles)
    return [PedestrianShare("eth_ucy", recordings, index) for index in range(vehicles)]


def build_fleet(shares: Sequence[PedestrianShare], source: str) -> tuple[list[VirtualVehicle], float]:
    """The vehicles whose share holds train and test windows, and the seconds their windows took (every scene is read
    or simulated here, so the federations time training only); a share without (too few pedestrians present for 20
    steps) is left out, and the count is said."""
    start_s = time.perf_counter()
    fleet = []
    for index, share in enumerate(shares):
        try:
            share.train_windows()
        except EmptyShardError:
            continue
        fleet.append(VirtualVehicle(f"vehicle-{index}", share))
    build_s = time.perf_counter() - start_s
    sys.stdout.write(f"{len(fleet)} of {len(shares)} vehicles hold train and test windows of {source} ({build_s:.1f} s)\n")
    sys.stdout.flush()
    return fleet, build_s


def grid_fleet(args: argparse.Namespace) -> tuple[list[VirtualVehicle], float]:
    """The fleet every federation of the grid shares: ``--data``'s pedestrians or synthetic scenes', dealt."""
    if args.data:
        return build_fleet(ethucy_shares(args.data, args.vehicles), str(args.data))
    shares = synthetic_scene_shares(args.vehicles, args.vehicles_per_scene, args.data_seed, args.scene_duration_s)
    return build_fleet(shares, "synthetic crowds")


def run_grid(args: argparse.Namespace, fleet: Sequence[VirtualVehicle], runs_log: Path) -> list[Run]:
    """Every (seed, z) federation on one fleet (its shards from ``--data-seed``, built once); a seed sets the
    model's initialisation, the sampling and the vehicles' batch order. Each run is appended to ``runs_log``
    (JSON lines) as it ends, so an interrupted grid keeps what it measured."""
    runs = []
    with tempfile.TemporaryDirectory(prefix="fedvru-privacy-utility-") as scratch:
        for seed in args.seeds:
            base = _plan(args, len(fleet), seed, Path(scratch))
            vehicles = [replace(vehicle, train_seed=seed * 1000 + index) for index, vehicle in enumerate(fleet)]
            for noise_multiplier in args.noise_multipliers:
                plan = replace(base, privacy=_privacy(args, noise_multiplier))
                config = ServerConfig(**{**server_settings(plan), "insecure": True, "metrics_port": 0})  # type: ignore[arg-type]
                start_s = time.perf_counter()
                state_dir = Path(scratch) / f"seed{seed}-z{noise_multiplier:g}"
                history = run_in_memory(config, vehicles, workers=args.workers, state_dir=state_dir).history
                last = history[-1]
                run = Run(
                    noise_multiplier, seed, last.get("epsilon"), float(last["ade"]), float(last["fde"]),
                    time.perf_counter() - start_s, len(history),
                )
                sys.stdout.write(
                    f"seed {seed} z {noise_multiplier:g}: epsilon {run.epsilon if run.epsilon is not None else '-'} "
                    f"ADE {run.ade_m:.3f} FDE {run.fde_m:.3f} ({run.wall_s:.0f} s)\n"
                )
                sys.stdout.flush()
                with runs_log.open("a") as log_file:
                    log_file.write(json.dumps(run.__dict__) + "\n")
                runs.append(run)
    return runs


def _mean_std(values: Sequence[float]) -> tuple[float, float]:
    return statistics.fmean(values), (statistics.stdev(values) if len(values) > 1 else 0.0)


def summarise(runs: Sequence[Run], noise_multipliers: Sequence[float]) -> list[dict[str, object]]:
    """One row per z: ε (the same for every seed: it depends on q, z, rounds and δ only) and ADE/FDE mean ± std."""
    rows = []
    baseline_ade = None
    for noise_multiplier in noise_multipliers:
        group = [run for run in runs if run.noise_multiplier == noise_multiplier]
        ade, ade_std = _mean_std([run.ade_m for run in group])
        fde, fde_std = _mean_std([run.fde_m for run in group])
        if noise_multiplier == 0:
            baseline_ade = ade
        epsilons = [run.epsilon for run in group if run.epsilon is not None]
        rows.append({
            "noise_multiplier": noise_multiplier,
            "epsilon": max(epsilons) if epsilons else None,
            "ade_m": ade, "ade_std_m": ade_std, "fde_m": fde, "fde_std_m": fde_std,
            "ade_ratio_to_non_private": ade / baseline_ade if baseline_ade else None,
            "seeds": len(group),
        })
    return rows


def plot(rows: Sequence[dict[str, object]], path: Path, title: str) -> None:
    private = [row for row in rows if row["epsilon"] is not None]
    figure = Figure(figsize=(5, 3.5))
    axis = figure.subplots()
    axis.errorbar(
        [row["epsilon"] for row in private], [row["ade_m"] for row in private],
        yerr=[row["ade_std_m"] for row in private], marker="o", capsize=3, label="DP-FedAvg",
    )
    for row in private:
        axis.annotate(f"z={row['noise_multiplier']:g}", (row["epsilon"], row["ade_m"]), textcoords="offset points", xytext=(4, 4))
    for row in rows:
        if row["epsilon"] is None:
            axis.axhline(row["ade_m"], color="k", linestyle="--", linewidth=1, label="non-private")
    axis.set_xscale("log")
    axis.xaxis.set_major_formatter(ScalarFormatter())
    axis.xaxis.set_minor_formatter(NullFormatter())
    axis.set_xticks([row["epsilon"] for row in private])
    axis.set_xlabel("ε (δ = 1e-5)")
    axis.set_ylabel("ADE (m)")
    axis.set_title(title, fontsize=9)
    axis.legend()
    figure.tight_layout()
    figure.savefig(path, dpi=120)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--vehicles", type=int, default=500, help="virtual vehicles in the fleet (default: 500)")
    parser.add_argument("--rounds", type=int, default=10, help="federated rounds (default: 10)")
    parser.add_argument("--fraction-fit", type=float, default=0.2, help="sampling rate q (default: 0.2)")
    parser.add_argument("--noise-multipliers", type=float, nargs="+", default=[0.0, 0.5, 1.0, 2.0], help="z; 0 is DP off")
    parser.add_argument("--clip-norm", type=float, default=0.5, help="C, the L2 clip of each vehicle's update (default: 0.5)")
    parser.add_argument("--delta", type=float, default=1e-5, help="δ of ε(δ) (default: 1e-5)")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2], help="seeds of model, sampling and batches")
    parser.add_argument("--data-seed", type=int, default=0, help="seed of the fleet's shards, the same for every run")
    parser.add_argument("--scene-duration-s", type=float, default=DEFAULT_DURATION_S,
                        help=f"synthetic fleet: seconds of each simulated scene (default: {DEFAULT_DURATION_S:g})")
    parser.add_argument("--vehicles-per-scene", type=int, default=1,
                        help="synthetic fleet: vehicles sharing each simulated scene, its pedestrians dealt among them "
                             "(default: 1: every vehicle sees a whole crowd of its own)")
    parser.add_argument("--data", type=Path, default=None,
                        help="folder of ETH/UCY-format recordings (e.g. eth_ucy/raw/all_data), its pedestrians dealt among the "
                             "vehicles (default: synthetic crowds)")
    parser.add_argument("--model", default="lstm-ed", help="registry name of the model (default: lstm-ed)")
    parser.add_argument("--model-hparams-json", default="{}", help="model hyper-parameters (default: {})")
    parser.add_argument("--learning-rate", type=float, default=ServerConfig.learning_rate, help="client learning rate")
    parser.add_argument("--batch-size", type=int, default=ServerConfig.batch_size, help="windows per local training batch")
    parser.add_argument("--server-learning-rate", type=float, default=ServerConfig.server_learning_rate)
    parser.add_argument("--server-momentum", type=float, default=ServerConfig.server_momentum)
    parser.add_argument("--local-epochs", type=int, default=1)
    parser.add_argument("--round-timeout-s", type=float, default=3600.0, help="round deadline (default: 3600: none binds)")
    parser.add_argument("--workers", type=int, default=1, help="threads training the virtual vehicles (default: 1)")
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads (default: 1: small models, a shared machine)")
    parser.add_argument("--name", default="", help="suffix of the result files, e.g. ethucy")
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT, help="output folder (default: benchmarks/results)")
    parser.add_argument("--quick", action="store_true", help="smoke test: 20 vehicles (5 a scene), 2 rounds, z 0 and 1, one seed")
    parser.add_argument("--from-runs", type=Path, metavar="RUNS_JSONL",
                        help="summarise the runs an earlier (e.g. interrupted) grid logged instead of running; the other "
                             "flags must be that grid's")
    args = parser.parse_args(argv)
    if args.quick:
        args.vehicles, args.vehicles_per_scene, args.rounds, args.noise_multipliers, args.seeds = 20, 5, 2, [0.0, 1.0], [0]
    if 0.0 not in args.noise_multipliers:
        args.noise_multipliers = [0.0, *args.noise_multipliers]  # the non-private reference runs in the same benchmark
    torch.set_num_threads(max(1, args.threads))
    machine = machine_info()
    args.out.mkdir(parents=True, exist_ok=True)
    stem = "privacy_utility" + (f"_{args.name}" if args.name else "")
    fleet_vehicles: int | None = None  # the fleet's size and build time: not measured when summarising --from-runs
    build_s: float | None = None
    if args.from_runs is not None:
        runs = [Run(**json.loads(line)) for line in args.from_runs.read_text().splitlines() if line.strip()]
        args.seeds = sorted({run.seed for run in runs})
        args.noise_multipliers = [z for z in args.noise_multipliers if any(run.noise_multiplier == z for run in runs)]
        wall_s = sum(run.wall_s for run in runs)
    else:
        runs_log = args.out / f"{stem}_runs.jsonl"
        runs_log.unlink(missing_ok=True)
        start_s = time.perf_counter()
        fleet, build_s = grid_fleet(args)
        fleet_vehicles = len(fleet)
        runs = run_grid(args, fleet, runs_log)
        wall_s = time.perf_counter() - start_s
    rows = summarise(runs, args.noise_multipliers)
    parameters = sum(tensor.numel() for tensor in build_model(args.model, json.loads(args.model_hparams_json)).parameters())
    dataset = f"ETH/UCY {args.data.name}" if args.data else "synthetic crowds"
    sharing = "" if args.data else f" ({args.vehicles_per_scene} a scene of {args.scene_duration_s:g} s)"
    built = "" if build_s is None else f", fleet built in {build_s:.1f} s"
    sys.stdout.write(
        f"\n{dataset}, {args.vehicles} vehicles{sharing}, q = {args.fraction_fit:g}, {args.rounds} rounds, "
        f"{args.model} of {parameters} parameters, C = {args.clip_norm:g}, δ = {args.delta:g}, {len(args.seeds)} seed(s), "
        f"{wall_s / 60:.1f} min{built}\n"
        "| z | ε | ADE m | FDE m | ADE / non-private |\n|---|---|---|---|---|\n"
    )
    for row in rows:
        epsilon = "– (DP off)" if row["epsilon"] is None else f"{row['epsilon']:.2f}"
        sys.stdout.write(
            f"| {row['noise_multiplier']:g} | {epsilon} | {row['ade_m']:.3f} ± {row['ade_std_m']:.3f} | "
            f"{row['fde_m']:.3f} ± {row['fde_std_m']:.3f} | {row['ade_ratio_to_non_private']:.3f} |\n"
        )
    within = [
        row for row in rows
        if row["epsilon"] is not None and row["epsilon"] <= GOAL_EPSILON and row["ade_ratio_to_non_private"] <= GOAL_ADE_RATIO
    ]
    sys.stdout.write(
        f"goal (ADE within {GOAL_ADE_RATIO - 1:.0%} of non-private at ε <= {GOAL_EPSILON:g}): "
        + ("met at z = " + ", ".join(f"{row['noise_multiplier']:g}" for row in within) if within else "not met")
        + "\n"
    )
    result = {
        "dataset": dataset, "vehicles": args.vehicles, "fleet_vehicles": fleet_vehicles, "fleet_build_s": build_s,
        "vehicles_per_scene": None if args.data else args.vehicles_per_scene,
        "scene_duration_s": None if args.data else args.scene_duration_s, "local_epochs": args.local_epochs,
        "fraction_fit": args.fraction_fit, "rounds": args.rounds,
        "clip_norm": args.clip_norm, "delta": args.delta, "model": args.model, "model_hparams": json.loads(args.model_hparams_json),
        "model_parameters": parameters,
        "learning_rate": args.learning_rate, "batch_size": args.batch_size, "server_learning_rate": args.server_learning_rate,
        "server_momentum": args.server_momentum, "seeds": args.seeds, "data_seed": args.data_seed, "wall_s": wall_s, "machine": machine,
        "rows": rows, "runs": [run.__dict__ for run in runs], "command": " ".join(sys.argv),
    }
    (args.out / f"{stem}.json").write_text(json.dumps(result, indent=2) + "\n")
    plot(rows, args.out / f"{stem}.png", f"{dataset}, {args.vehicles} vehicles, q = {args.fraction_fit:g}, {args.rounds} rounds")
    sys.stdout.write(f"wrote {args.out / (stem + '.json')} and {args.out / (stem + '.png')}\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
