"""Benchmark forecasters on ETH/UCY leave-one-scene-out: centralized vs local vs FedAvg vs FedProx.

The protocol of Social GAN (Gupta et al., CVPR 2018): for each of the five scenes, train on the
other four (``<scene>/train``), select nothing on the test scene, and report deterministic
ADE/FDE in metres on ``<scene>/test`` (8 observed, 12 predicted steps at 2.5 Hz). Federated
methods put one virtual vehicle on each training scene file and run the server's own round
driver, service and strategy with the real vehicle code, in memory
(:mod:`fedvru.server.memory_fleet`); vehicles evaluate on their local validation split every
round, which gives the training curves. By default the
checkpoint kept is the epoch (or round) with the lowest ADE on the training scenes' ``val``
split, as Social GAN selects its checkpoints; the test scene is never looked at. Best-of-20
numbers are reported in a separate table and never mixed with the deterministic ones.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import multiprocessing
import sys
import time
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch
from matplotlib import colormaps
from matplotlib.figure import Figure

from fedvru.common.ethucy import ethucy_files, load_ethucy_files
from fedvru.common.models import TrajectoryModel, build_model, collate_windows
from fedvru.common.social_lstm import best_of_k_errors
from fedvru.common.training import LocalTrainingConfig, evaluate, train_local
from fedvru.common.windows import OBS_LEN, SceneWindow
from fedvru.common.datasets import GivenWindows
from fedvru.server.config import ServerConfig
from fedvru.server.memory_fleet import VirtualVehicle, run_in_memory
from fedvru.server.service import ModelVersion

log = logging.getLogger(__name__)

FOLDS = ("eth", "hotel", "univ", "zara1", "zara2")
CENTRAL_MODELS = {"vlstm": "vlstm", "olstm": "olstm", "slstm-central": "slstm"}
METHODS = ("cv", "vlstm", "olstm", "slstm-central", "slstm-local", "slstm-fedavg", "slstm-fedprox")
# Federated rounds wait for every vehicle: a deadline that CPU training never reaches.
FEDERATED_DEADLINE_S = 24 * 3600.0
PUBLISHED_SLSTM = {"eth": (1.09, 2.35), "hotel": (0.79, 1.76), "univ": (0.67, 1.40), "zara1": (0.47, 1.00),
                   "zara2": (0.56, 1.17)}


@dataclass(frozen=True)
class BenchmarkPlan:
    data_root: Path
    out_dir: Path
    methods: tuple[str, ...] = METHODS
    scenes: tuple[str, ...] = FOLDS
    epochs: int = 10  # centralized and local training
    rounds: int = 10  # federated rounds
    local_epochs: int = 1
    batch_size: int = 16
    learning_rate: float = 3e-3
    proximal_mu: float = 0.01
    mu_sweep: tuple[float, ...] = ()
    best_of: int = 20
    seed: int = 0
    window_stride: int = 1  # keep every n-th training window (``--quick`` thins them; tests stay whole)
    select_on_validation: bool = True  # keep the epoch / round with the best validation ADE, not the last
    workers: int = 1  # folds trained in parallel, one process each
    threads_per_worker: int = 1


@dataclass
class FoldData:
    """Training windows per training-scene file (one federated client each), validation, test."""

    train_by_scene: dict[str, list[SceneWindow]]
    val_by_scene: dict[str, list[SceneWindow]]
    test: list[SceneWindow]

    @property
    def pooled_train(self) -> list[SceneWindow]:
        return [w for windows in self.train_by_scene.values() for w in windows]

    @property
    def pooled_val(self) -> list[SceneWindow]:
        return [w for windows in self.val_by_scene.values() for w in windows]

    def val_of(self, train_scene: str) -> list[SceneWindow]:
        """The validation windows recorded where ``train_scene`` was (``<name>_train`` ↔ ``<name>_val``)."""
        return self.val_by_scene.get(train_scene.replace("_train", "_val"), [])


@dataclass
class BenchmarkResults:
    deterministic: dict[str, dict[str, dict[str, float]]] = field(default_factory=dict)
    best_of_k: dict[str, dict[str, dict[str, float]]] = field(default_factory=dict)
    curves: dict[str, dict[str, list[dict[str, object]]]] = field(default_factory=dict)
    selected: dict[str, dict[str, list[int]]] = field(default_factory=dict)  # epoch or round kept, per model

    def record(self, table: dict[str, dict[str, dict[str, float]]], method: str, scene: str, ade: float, fde: float) -> None:
        table.setdefault(method, {})[scene] = {"ade": ade, "fde": fde}

    def record_selected(self, method: str, scene: str, kept: list[int]) -> None:
        self.selected.setdefault(method, {})[scene] = kept

    def merge(self, other: BenchmarkResults) -> None:
        """Fold another fold's results in (folds are disjoint, so nothing is overwritten)."""
        for mine, theirs in ((self.deterministic, other.deterministic), (self.best_of_k, other.best_of_k),
                             (self.curves, other.curves), (self.selected, other.selected)):
            for method, per_scene in theirs.items():
                mine.setdefault(method, {}).update(per_scene)


def _per_file(folder: Path, stride: int) -> dict[str, list[SceneWindow]]:
    return {path.stem: load_ethucy_files([path])[::stride] for path in ethucy_files(folder)}


def load_fold(data_root: Path, scene: str, stride: int = 1) -> FoldData:
    fold = data_root / scene
    if not fold.is_dir():
        raise FileNotFoundError(f"fold folder {fold} does not exist (expected the Social GAN layout <scene>/train|val|test)")
    test = [w for windows in _per_file(fold / "test", 1).values() for w in windows]
    return FoldData(_per_file(fold / "train", stride), _per_file(fold / "val", stride), test)


def _training_config(plan: BenchmarkPlan, epochs: int, seed: int) -> LocalTrainingConfig:
    return LocalTrainingConfig(epochs=epochs, batch_size=plan.batch_size, learning_rate=plan.learning_rate, seed=seed)


def _fresh_model(name: str, seed: int) -> TrajectoryModel:
    torch.manual_seed(seed)
    return build_model(name)


class _BestOnValidation:
    """Keeps the weights of the epoch with the lowest validation ADE (the model is left holding them)."""

    def __init__(self, model: TrajectoryModel, val_windows: list[SceneWindow]) -> None:
        self.model = model
        self.val_windows = val_windows
        self.best_ade = math.inf
        self.best_epoch = 0
        self._best_state: dict[str, torch.Tensor] = {}

    def observe(self, epoch: int) -> None:
        ade = evaluate(self.model, self.val_windows).ade_m
        if ade < self.best_ade:
            self.best_ade, self.best_epoch = ade, epoch
            self._best_state = {name: t.detach().clone() for name, t in self.model.state_dict().items()}

    def restore(self) -> None:
        self.model.load_state_dict(self._best_state)


def _train_central(
    plan: BenchmarkPlan, model_name: str, windows: list[SceneWindow], val_windows: list[SceneWindow], seed: int
) -> tuple[TrajectoryModel, int]:
    """A model trained for ``plan.epochs`` and the epoch kept (the best on ``val_windows``, or the last)."""
    model = _fresh_model(model_name, seed)
    if not (plan.select_on_validation and val_windows):
        train_local(model, windows, _training_config(plan, plan.epochs, seed))
        return model, plan.epochs
    best = _BestOnValidation(model, val_windows)
    train_local(model, windows, _training_config(plan, plan.epochs, seed), on_epoch_end=best.observe)
    best.restore()
    return model, best.best_epoch


def _federated(
    plan: BenchmarkPlan, fold: FoldData, strategy_name: str, mu: float
) -> tuple[TrajectoryModel, list[dict[str, object]], int]:
    """The federated model and its curve, and the round kept (the best federated validation ADE, or the last)."""
    vehicles = [
        VirtualVehicle(name, GivenWindows(name, tuple(windows), tuple(fold.val_of(name))), train_seed=plan.seed * 1000 + index)
        for index, (name, windows) in enumerate(fold.train_by_scene.items())
    ]
    everyone = len(vehicles)
    config = ServerConfig(
        insecure=True, metrics_port=0, num_rounds=plan.rounds, seed=plan.seed, model="slstm", strategy=strategy_name,  # type: ignore[arg-type]
        proximal_mu=mu, local_epochs=plan.local_epochs, batch_size=plan.batch_size, learning_rate=plan.learning_rate,
        min_available_clients=everyone, min_fit_clients=everyone, min_fit_results=everyone, min_evaluate_clients=everyone,
        round_timeout_s=FEDERATED_DEADLINE_S, eval_timeout_s=FEDERATED_DEADLINE_S, eval_every=1,
    )
    states: dict[int, dict[str, torch.Tensor]] = {}

    def keep(round_number: int, model: ModelVersion) -> None:
        states[round_number] = {name: tensor.clone() for name, tensor in model.state.items()}

    run = run_in_memory(config, vehicles, on_commit=keep)
    kept = best_round(run.history) if plan.select_on_validation else plan.rounds
    model = build_model("slstm")
    model.load_state_dict(states[kept])
    return model, run.history, kept


def best_round(history: Sequence[dict[str, object]]) -> int:
    """The evaluated round with the lowest federated ADE (the earliest on a tie)."""
    evaluated = [entry for entry in history if entry.get("ade") is not None]
    if not evaluated:
        raise ValueError("no round of this history was evaluated")
    return int(min(evaluated, key=lambda entry: float(entry["ade"]))["round"])  # type: ignore[arg-type,call-overload]


def _mu_label(mu: float) -> str:
    return f"slstm-fedprox-mu{mu:g}"


def run_fold(plan: BenchmarkPlan, scene: str, results: BenchmarkResults) -> dict[str, TrajectoryModel]:
    """Train and evaluate every method on one leave-one-out fold; return the trained models."""
    fold = load_fold(plan.data_root, scene, plan.window_stride)
    log.info("fold %s: %d training scenes, %d train / %d test windows", scene, len(fold.train_by_scene),
             len(fold.pooled_train), len(fold.test))
    models: dict[str, TrajectoryModel] = {}
    for method in plan.methods:
        started = time.perf_counter()
        if method == "cv":
            models[method] = build_model("cv")
        elif method in CENTRAL_MODELS:
            models[method], epoch = _train_central(plan, CENTRAL_MODELS[method], fold.pooled_train, fold.pooled_val, plan.seed)
            results.record_selected(method, scene, [epoch])
        elif method == "slstm-local":
            trained = [_train_central(plan, "slstm", w, fold.val_of(name), plan.seed) for name, w in fold.train_by_scene.items()]
            local = [evaluate(model, fold.test) for model, _ in trained]
            results.record_selected(method, scene, [epoch for _, epoch in trained])
            results.record(results.deterministic, method, scene, sum(r.ade_m for r in local) / len(local),
                           sum(r.fde_m for r in local) / len(local))
            log.info("fold %s %s: %.1f s", scene, method, time.perf_counter() - started)
            continue
        elif method in ("slstm-fedavg", "slstm-fedprox"):
            strategy_name = method.removeprefix("slstm-")
            mu = plan.proximal_mu if strategy_name == "fedprox" else 0.0
            models[method], history, kept_round = _federated(plan, fold, strategy_name, mu)
            results.curves.setdefault(method, {})[scene] = history
            results.record_selected(method, scene, [kept_round])
        else:
            raise ValueError(f"unknown method {method!r}; choose from {', '.join(METHODS)}")
        result = evaluate(models[method], fold.test)
        results.record(results.deterministic, method, scene, result.ade_m, result.fde_m)
        if method != "cv" and plan.best_of > 1:
            best = best_of_k_errors(models[method], fold.test, k=plan.best_of, seed=plan.seed)
            results.record(results.best_of_k, method, scene, best.per_pedestrian_min_ade_m, best.per_pedestrian_min_fde_m)
        log.info("fold %s %s: ADE %.3f FDE %.3f (%.1f s)", scene, method, result.ade_m, result.fde_m,
                 time.perf_counter() - started)
    for mu in plan.mu_sweep:
        model, history, kept_round = _federated(plan, fold, "fedprox", mu)
        result = evaluate(model, fold.test)
        results.record(results.deterministic, _mu_label(mu), scene, result.ade_m, result.fde_m)
        results.curves.setdefault(_mu_label(mu), {})[scene] = history
        results.record_selected(_mu_label(mu), scene, [kept_round])
        log.info("fold %s %s: ADE %.3f FDE %.3f", scene, _mu_label(mu), result.ade_m, result.fde_m)
    return models


def add_averages(table: dict[str, dict[str, dict[str, float]]]) -> None:
    for scenes in table.values():
        folds = [v for k, v in scenes.items() if k != "avg"]
        scenes["avg"] = {metric: sum(v[metric] for v in folds) / len(folds) for metric in ("ade", "fde")}


def markdown_table(table: dict[str, dict[str, dict[str, float]]], scenes: Sequence[str], title: str) -> str:
    methods = list(table)
    lines = [f"### {title}", "", "| scene | " + " | ".join(methods) + " |", "|---" * (len(methods) + 1) + "|"]
    for scene in [*scenes, "avg"]:
        cells = [f"{table[m][scene]['ade']:.2f}/{table[m][scene]['fde']:.2f}" if scene in table[m] else "-" for m in methods]
        lines.append(f"| {scene.upper()} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def selection_table(selected: dict[str, dict[str, list[int]]], scenes: Sequence[str], on_validation: bool) -> str:
    """Which epoch (central, one per local model) or round (federated) each fold's model is from."""
    title = "best validation ADE" if on_validation else "the last one"
    lines = [f"### Epoch / round kept ({title})", "", "| method | " + " | ".join(s.upper() for s in scenes) + " |",
             "|---" * (len(scenes) + 1) + "|"]
    for method, per_scene in selected.items():
        lines.append(f"| {method} | " + " | ".join(",".join(map(str, per_scene.get(s, []))) or "-" for s in scenes) + " |")
    return "\n".join(lines) + "\n"


def _plot_samples(models: dict[str, TrajectoryModel], windows: list[SceneWindow], path: Path, count: int = 4) -> None:
    chosen = sorted(windows, key=lambda w: -w.num_agents)[:count]
    figure = Figure(figsize=(4.5 * len(chosen), 4.5))
    axes = figure.subplots(1, len(chosen), squeeze=False)
    for axis, window in zip(axes[0], chosen):
        batch = collate_windows([window])
        truth = window.positions_m
        for agent in range(window.num_agents):
            axis.plot(truth[agent, :OBS_LEN, 0], truth[agent, :OBS_LEN, 1], "k-", linewidth=1.5)
            axis.plot(truth[agent, OBS_LEN - 1 :, 0], truth[agent, OBS_LEN - 1 :, 1], "k--", linewidth=1.0)
        for color, (method, model) in zip(colormaps["tab10"].colors, models.items()):
            predicted = model.predict(batch).numpy()
            for agent in range(window.num_agents):
                axis.plot(predicted[agent, :, 0], predicted[agent, :, 1], color=color, linewidth=1.0,
                          label=method if agent == 0 else None)
        axis.set_title(f"{window.scene} frame {window.start_frame:g}")
        axis.set_aspect("equal", adjustable="datalim")
    axes[0][0].legend(fontsize=7)
    figure.suptitle("observed (solid black), future (dashed black), predictions (colour)")
    figure.tight_layout()
    figure.savefig(path, dpi=110)


def _plot_curves(curves: dict[str, dict[str, list[dict[str, object]]]], path: Path) -> None:
    scenes = sorted({scene for per_scene in curves.values() for scene in per_scene})
    figure = Figure(figsize=(4.5 * len(scenes), 3.8))
    axes = figure.subplots(1, len(scenes), squeeze=False)
    for axis, scene in zip(axes[0], scenes):
        for method, per_scene in curves.items():
            history = per_scene.get(scene, [])
            axis.plot([h["round"] for h in history], [h["ade"] for h in history], marker="o", markersize=3, label=method)
        axis.set_title(f"fold {scene}")
        axis.set_xlabel("round")
        axis.set_ylabel("validation ADE (m)")
    axes[0][0].legend(fontsize=7)
    figure.tight_layout()
    figure.savefig(path, dpi=110)


def _worker_setup(threads: int, log_level: int) -> None:
    torch.set_num_threads(threads)
    logging.basicConfig(level=log_level, format="%(asctime)s %(levelname)s %(processName)s %(name)s: %(message)s")


def benchmark_fold(plan: BenchmarkPlan, scene: str) -> BenchmarkResults:
    """One fold end to end, plots included: the unit of work a worker process runs."""
    results = BenchmarkResults()
    models = run_fold(plan, scene, results)
    if models:
        _plot_samples(models, load_fold(plan.data_root, scene, plan.window_stride).test,
                      plan.out_dir / "plots" / f"samples_{scene}.png")
    return results


def _run_folds(plan: BenchmarkPlan) -> BenchmarkResults:
    """Run the folds, in parallel processes when asked (2 single-threaded processes beat 1 process with 2
    threads on small LSTMs); the largest fold goes first so the workers finish together."""
    results = BenchmarkResults()
    if plan.workers <= 1:
        for scene in plan.scenes:
            results.merge(benchmark_fold(plan, scene))
        return results
    by_size = sorted(plan.scenes, key=lambda s: -sum(p.stat().st_size for p in ethucy_files(plan.data_root / s / "train")))
    with ProcessPoolExecutor(max_workers=plan.workers, mp_context=multiprocessing.get_context("spawn"),
                             initializer=_worker_setup,
                             initargs=(plan.threads_per_worker, logging.getLogger().getEffectiveLevel())) as pool:
        for fold_results in pool.map(benchmark_fold, [plan] * len(by_size), by_size):
            results.merge(fold_results)
    for table in (results.deterministic, results.best_of_k, results.curves, results.selected):
        for method, per_scene in table.items():
            table[method] = {scene: per_scene[scene] for scene in plan.scenes if scene in per_scene}
    return results


def run_benchmark(plan: BenchmarkPlan, command: str) -> BenchmarkResults:
    started = time.perf_counter()
    plan.out_dir.mkdir(parents=True, exist_ok=True)
    plots = plan.out_dir / "plots"
    plots.mkdir(exist_ok=True)
    results = _run_folds(plan)
    for table in (results.deterministic, results.best_of_k):
        add_averages(table)
    if results.curves:
        _plot_curves(results.curves, plots / "federated_curves.png")
    wall_s = time.perf_counter() - started
    (plan.out_dir / "results.json").write_text(json.dumps(results.deterministic, indent=2) + "\n")
    (plan.out_dir / "results_best_of_20.json").write_text(json.dumps(results.best_of_k, indent=2) + "\n")
    (plan.out_dir / "curves.json").write_text(json.dumps(results.curves, indent=2) + "\n")
    (plan.out_dir / "selected.json").write_text(json.dumps(results.selected, indent=2) + "\n")
    run_info = {"command": command, "wall_time_s": wall_s, "plan": {k: str(v) for k, v in asdict(plan).items()}}
    (plan.out_dir / "run.json").write_text(json.dumps(run_info, indent=2) + "\n")
    published = {"published-slstm": {s: {"ade": a, "fde": f} for s, (a, f) in PUBLISHED_SLSTM.items() if s in plan.scenes}}
    add_averages(published)
    markdown = [
        f"# Trajectory benchmark (ETH/UCY leave-one-scene-out)\n\nCommand: `{command}`  \nWall time: {wall_s / 60:.1f} min\n",
        markdown_table({**results.deterministic, **published}, plan.scenes, "Deterministic ADE/FDE (m)"),
    ]
    if results.best_of_k:
        markdown.append(markdown_table(results.best_of_k, plan.scenes, f"Best-of-{plan.best_of} ADE/FDE (m), per pedestrian"))
    if results.selected:
        markdown.append(selection_table(results.selected, plan.scenes, plan.select_on_validation))
    (plan.out_dir / "results.md").write_text("\n".join(markdown))
    return results


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("suite", choices=["trajectories"], help="which benchmark to run")
    parser.add_argument("--data", type=Path, required=True, help="ETH/UCY root in the Social GAN layout")
    parser.add_argument("--methods", default=",".join(METHODS), help=f"comma-separated subset of {','.join(METHODS)}")
    parser.add_argument("--scenes", default=",".join(FOLDS), help="comma-separated folds (default: all five)")
    parser.add_argument("--out", type=Path, required=True, help="output folder")
    parser.add_argument("--epochs", type=int, default=BenchmarkPlan.epochs, help="centralized/local training epochs")
    parser.add_argument("--rounds", type=int, default=BenchmarkPlan.rounds, help="federated rounds")
    parser.add_argument("--local-epochs", type=int, default=BenchmarkPlan.local_epochs, help="epochs per federated round")
    parser.add_argument("--learning-rate", type=float, default=BenchmarkPlan.learning_rate, help="Adam learning rate")
    parser.add_argument("--proximal-mu", type=float, default=BenchmarkPlan.proximal_mu, help="FedProx mu of slstm-fedprox")
    parser.add_argument("--mu-sweep", default="0.001,0.01,0.1,1", help="FedProx mu values also run ('' for none)")
    parser.add_argument("--seed", type=int, default=0, help="seed of initialisation and batch order")
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads per fold process")
    parser.add_argument("--workers", type=int, default=1, help="folds trained in parallel (one process each)")
    parser.add_argument("--selection", choices=["best-val", "last"], default="best-val",
                        help="checkpoint kept: best validation ADE (default) or the last epoch/round")
    parser.add_argument("--quick", action="store_true", help="smoke test: 1 epoch/round, thinned data, no sweep")


def run(args: argparse.Namespace) -> int:
    torch.set_num_threads(max(1, args.threads))
    methods = tuple(m for m in args.methods.split(",") if m)
    unknown = sorted(set(methods) - set(METHODS))
    if unknown:
        raise ValueError(f"unknown method(s) {', '.join(unknown)}; choose from {', '.join(METHODS)}")
    plan = BenchmarkPlan(
        data_root=args.data,
        out_dir=args.out,
        methods=methods,
        scenes=tuple(s for s in args.scenes.split(",") if s),
        epochs=1 if args.quick else args.epochs,
        rounds=2 if args.quick else args.rounds,
        local_epochs=args.local_epochs,
        learning_rate=args.learning_rate,
        proximal_mu=args.proximal_mu,
        mu_sweep=() if args.quick else tuple(float(m) for m in args.mu_sweep.split(",") if m),
        best_of=3 if args.quick else 20,
        seed=args.seed,
        window_stride=25 if args.quick else 1,
        workers=max(1, args.workers),
        select_on_validation=args.selection == "best-val",
        threads_per_worker=max(1, args.threads),
    )
    results = run_benchmark(plan, " ".join(["fedvru", *sys.argv[1:]]))
    sys.stdout.write((plan.out_dir / "results.md").read_text())
    return 0 if all(math.isfinite(v["avg"]["ade"]) for v in results.deterministic.values()) else 1
