"""Benchmark forecasters: ETH/UCY leave-one-scene-out, or clients across ETH/UCY, SDD and nuScenes.

``fedvru benchmark trajectories`` follows Social GAN (Gupta et al., CVPR 2018): for each of the
five scenes, train on the other four (``<scene>/train``), select nothing on the test scene, and
report deterministic ADE/FDE in metres on ``<scene>/test`` (8 observed, 12 predicted steps at
2.5 Hz). ``fedvru benchmark cross-dataset`` (:mod:`fedvru.server.cross_dataset_benchmark`) runs
the same methods with each recording site as a client. This module holds what both share.

Federated methods put one virtual vehicle on each client's windows and run the server's own
round driver, service and strategy with the real vehicle code, in memory
(:mod:`fedvru.server.memory_fleet`); vehicles evaluate on their validation windows every round,
which gives the training curves. The checkpoint kept is the epoch (or round) with the lowest ADE
on the clients' validation windows only (:class:`_BestOnValidation` for central and local
training, :func:`best_round` of the federated history, whose ADE the vehicles compute on their
validation windows); the test sets are never looked at. Every figure is the mean ± sample
standard deviation over seeds. Best-of-k numbers are reported in a separate table and never
mixed with the deterministic ones.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import multiprocessing
import shlex
import statistics
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Protocol

import torch
from matplotlib import colormaps
from matplotlib.figure import Figure

from fedvru.common.data.datasets import GivenWindows
from fedvru.common.data.ethucy import ethucy_files, load_ethucy_files
from fedvru.common.models.registry import TrajectoryModel, build_model, collate_windows, model_names
from fedvru.common.models.social_lstm import best_of_k_errors
from fedvru.common.training.local import LocalTrainingConfig, evaluate, train_local
from fedvru.common.data.windows import OBS_LEN, SceneWindow
from fedvru.common.config import add_setting_argument
from fedvru.server.config import PRIVACY_SETTINGS, ServerConfig
from fedvru.server.memory_fleet import VirtualVehicle, run_in_memory
from fedvru.server.service import ModelVersion
from fedvru.server.strategy import LearningRateSchedule

log = logging.getLogger(__name__)

FOLDS = ("eth", "hotel", "univ", "zara1", "zara2")
# Baselines with their own fixed architecture; every other learnt method trains ``--model``.
FIXED_CENTRAL_MODELS = {"vlstm": "vlstm", "olstm": "olstm"}
# Federated methods: the ServerConfig fields each one sets (the rest come from the plan). FedAdam and
# FedYogi (Reddi et al. 2021) keep the paper's beta1 0.9, beta2 0.99, tau 1e-3 (ServerConfig's defaults)
# and take the plan's server_learning_rate; FedNova (Wang et al. 2020) averages per-step directions.
FEDERATED_METHODS: dict[str, dict[str, object]] = {
    "slstm-fedavg": {"strategy": "fedavg"},
    "slstm-fedprox": {"strategy": "fedprox"},
    "slstm-fedadam": {"strategy": "fedavg", "server_optimizer": "adam"},
    "slstm-fedyogi": {"strategy": "fedavg", "server_optimizer": "yogi"},
    "slstm-fednova": {"strategy": "fednova"},
}
METHODS = ("cv", *FIXED_CENTRAL_MODELS, "slstm-central", "slstm-local", *FEDERATED_METHODS)
# What a run does without --methods: the published comparison (server optimisers only when asked).
DEFAULT_METHODS = ("cv", *FIXED_CENTRAL_MODELS, "slstm-central", "slstm-local", "slstm-fedavg", "slstm-fedprox")
DEFAULT_MODEL = "slstm"
# Federated rounds wait for every vehicle: a deadline that CPU training never reaches.
FEDERATED_DEADLINE_S = 24 * 3600.0
PUBLISHED_SLSTM = {"eth": (1.09, 2.35), "hotel": (0.79, 1.76), "univ": (0.67, 1.40), "zara1": (0.47, 1.00),
                   "zara2": (0.56, 1.17)}
# --quick: the smallest run that still exercises every step (two rounds make a curve).
QUICK = {"epochs": 1, "rounds": 2, "best_of": 3, "seeds": 1, "window_stride": 25}
FULL = {"epochs": 10, "rounds": 10, "best_of": 20, "seeds": 3, "window_stride": 1}
METRICS = ("ade", "fde")
# ServerConfig settings every federated method takes from flags of the same name: how updates
# travel, and client-level DP. Every scene's vehicle takes part in every round (the quorum is the
# fleet), so of the DP settings the benchmark takes all but the quorum.
ENCODING_SETTINGS = ("update_encoding", "topk_fraction", "topk_dense_max_values", "topk_error_feedback")
BENCHMARK_PRIVACY_SETTINGS = tuple(name for name in PRIVACY_SETTINGS if name != "min_fit_results")
# ServerConfig settings of the client learning rate over rounds; centralised and local-only training
# follow the same schedule over their epochs.
SCHEDULE_SETTINGS = ("lr_schedule", "lr_min_fraction", "lr_step_rounds", "lr_step_gamma")

Table = dict[str, dict[str, dict[str, float]]]  # method -> test set (or group) -> metric -> metres
Stats = dict[str, dict[str, dict[str, object]]]  # method -> row -> metric -> {mean, std, per_seed}


@dataclass(frozen=True)
class TrainingPlan:
    """How every method is trained and scored: the same for every fold, experiment and seed."""

    methods: tuple[str, ...] = DEFAULT_METHODS
    model: str = DEFAULT_MODEL  # the architecture of every slstm-* method
    model_hparams: Mapping[str, object] = field(default_factory=dict)  # its hyper-parameters (the rest: defaults)
    epochs: int = FULL["epochs"]  # centralized and local training
    rounds: int = FULL["rounds"]  # federated rounds
    local_epochs: int = 1
    batch_size: int = 16
    learning_rate: float = 3e-3
    proximal_mu: float = 0.01
    adaptive_server_learning_rate: float = 0.01  # eta of slstm-fedadam / -fedyogi (per coordinate, not sgd's 1)
    mu_sweep: tuple[float, ...] = ()  # extra FedProx runs, one per mu, only when asked
    best_of: int = FULL["best_of"]
    window_stride: int = FULL["window_stride"]  # keep every n-th training and validation window
    select_on_validation: bool = True  # keep the epoch / round with the best validation ADE, not the last
    federation: Mapping[str, object] = field(default_factory=dict)  # proximal_mode, ENCODING_SETTINGS and DP settings of every federated method
    schedule: Mapping[str, object] = field(default_factory=dict)  # SCHEDULE_SETTINGS: over rounds, or over epochs

    def learning_rates(self, epochs: int) -> tuple[float, ...]:
        """The client learning rate of each of ``epochs`` epochs under the plan's schedule (taking epochs for rounds)."""
        schedule = LearningRateSchedule(
            str(self.schedule.get("lr_schedule", "constant")), epochs,  # type: ignore[arg-type]
            float(self.schedule.get("lr_min_fraction", LearningRateSchedule.min_fraction)),  # type: ignore[arg-type]
            int(self.schedule.get("lr_step_rounds", LearningRateSchedule.step_rounds)),  # type: ignore[call-overload]
            float(self.schedule.get("lr_step_gamma", LearningRateSchedule.step_gamma)),  # type: ignore[arg-type]
        )
        return tuple(schedule.learning_rate(self.learning_rate, epoch) for epoch in range(1, epochs + 1))

    @property
    def model_label(self) -> str:
        """The model as the tables name it: its registry name, and its hyper-parameters if any are set."""
        return f"{self.model} {json.dumps(dict(self.model_hparams), sort_keys=True)}" if self.model_hparams else self.model

    def hparams_of(self, model: str) -> Mapping[str, object]:
        """The hyper-parameters a method's ``model`` is built with: the plan's for its own model, none for a fixed baseline."""
        return self.model_hparams if model == self.model else {}

    @property
    def trains(self) -> bool:
        """Whether any method learns (needs the training and validation windows)."""
        return any(label != "cv" for label in self.labels)

    @property
    def labels(self) -> tuple[str, ...]:
        """Every method run, the μ sweep's FedProx runs included."""
        return (*self.methods, *(mu_label(mu) for mu in self.mu_sweep))

    def federated_overrides(self, label: str) -> dict[str, object] | None:
        """The ServerConfig fields of a federated method, or ``None`` if ``label`` is not federated."""
        if label in FEDERATED_METHODS:
            overrides = {"proximal_mu": self.proximal_mu, **FEDERATED_METHODS[label]}
            if "server_optimizer" in overrides:  # every one in the table is adaptive
                overrides["server_learning_rate"] = self.adaptive_server_learning_rate
            return overrides
        sweep = {mu_label(mu): mu for mu in self.mu_sweep}
        return {"strategy": "fedprox", "proximal_mu": sweep[label]} if label in sweep else None


@dataclass(frozen=True)
class RunSettings:
    """What a suite runs on, apart from training: seeds, processes, output."""

    out_dir: Path
    seeds: tuple[int, ...] = (0, 1, 2)
    workers: int = 1  # units (folds, experiments) trained in parallel, one process each
    threads_per_worker: int = 1


def mu_label(mu: float) -> str:
    return f"slstm-fedprox-mu{mu:g}"


@dataclass
class FoldData:
    """Each client's training and validation windows (one federated vehicle each), and the test sets."""

    train_by_client: dict[str, list[SceneWindow]]
    val_by_client: dict[str, list[SceneWindow]]  # keyed like train_by_client
    tests: dict[str, list[SceneWindow]]

    @property
    def pooled_train(self) -> list[SceneWindow]:
        return [w for windows in self.train_by_client.values() for w in windows]

    @property
    def pooled_val(self) -> list[SceneWindow]:
        return [w for windows in self.val_by_client.values() for w in windows]


class BenchmarkUnit(Protocol):
    """One fold or experiment: what a worker process loads and trains every method on."""

    @property
    def name(self) -> str: ...

    def load(self, window_stride: int, training: bool) -> FoldData:
        """The fold's windows; without ``training`` the clients' training and validation windows may be left out."""
        ...


@dataclass
class SeedResults:
    """One seed's figures; folds of a suite are disjoint, so merging never overwrites."""

    deterministic: Table = field(default_factory=dict)
    best_of_k: Table = field(default_factory=dict)
    curves: dict[str, dict[str, list[dict[str, object]]]] = field(default_factory=dict)  # method -> unit -> history
    selected: dict[str, dict[str, list[int]]] = field(default_factory=dict)  # method -> unit -> epoch(s) / round kept

    def record(self, table: Table, method: str, test: str, ade: float, fde: float) -> None:
        table.setdefault(method, {})[test] = {"ade": ade, "fde": fde}

    def merge(self, other: SeedResults) -> None:
        for mine, theirs in ((self.deterministic, other.deterministic), (self.best_of_k, other.best_of_k),
                             (self.curves, other.curves), (self.selected, other.selected)):
            for method, per_key in theirs.items():
                mine.setdefault(method, {}).update(per_key)  # type: ignore[attr-defined]


def _training_config(plan: TrainingPlan, epochs: int, seed: int) -> LocalTrainingConfig:
    return LocalTrainingConfig(epochs=epochs, batch_size=plan.batch_size, learning_rate=plan.learning_rate, seed=seed,
                               epoch_learning_rates=plan.learning_rates(epochs))


def _fresh_model(name: str, hparams: Mapping[str, object], seed: int) -> TrajectoryModel:
    torch.manual_seed(seed)
    return build_model(name, hparams)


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
        log.info("epoch %d: validation ADE %.4f m", epoch, ade)
        if ade < self.best_ade:
            self.best_ade, self.best_epoch = ade, epoch
            self._best_state = {name: t.detach().clone() for name, t in self.model.state_dict().items()}

    def restore(self) -> None:
        self.model.load_state_dict(self._best_state)


def _train_central(
    plan: TrainingPlan, model_name: str, windows: list[SceneWindow], val_windows: list[SceneWindow], seed: int
) -> tuple[TrajectoryModel, int]:
    """A model trained for ``plan.epochs`` and the epoch kept (the best on ``val_windows``, or the last)."""
    model = _fresh_model(model_name, plan.hparams_of(model_name), seed)
    if not (plan.select_on_validation and val_windows):
        train_local(model, windows, _training_config(plan, plan.epochs, seed))
        return model, plan.epochs
    best = _BestOnValidation(model, val_windows)
    train_local(model, windows, _training_config(plan, plan.epochs, seed), on_epoch_end=best.observe)
    best.restore()
    return model, best.best_epoch


def _federated(
    plan: TrainingPlan, fold: FoldData, overrides: Mapping[str, object], seed: int
) -> tuple[TrajectoryModel, list[dict[str, object]], int]:
    """The federated model and its curve, and the round kept (the best federated validation ADE, or the last)."""
    vehicles = [
        VirtualVehicle(name, GivenWindows(name, tuple(windows), tuple(fold.val_by_client[name])), train_seed=seed * 1000 + index)
        for index, (name, windows) in enumerate(fold.train_by_client.items())
    ]
    everyone = len(vehicles)
    settings: dict[str, object] = {
        "insecure": True, "metrics_port": 0, "num_rounds": plan.rounds, "seed": seed, "model": plan.model,
        "model_hparams_json": json.dumps(dict(plan.model_hparams)), **plan.schedule,
        "local_epochs": plan.local_epochs, "batch_size": plan.batch_size, "learning_rate": plan.learning_rate,
        "min_available_clients": everyone, "min_fit_clients": everyone, "min_fit_results": everyone,
        "min_evaluate_clients": everyone, "round_timeout_s": FEDERATED_DEADLINE_S, "eval_timeout_s": FEDERATED_DEADLINE_S,
        "eval_every": 1, **overrides, **plan.federation,
    }
    states: dict[int, dict[str, torch.Tensor]] = {}

    def keep(round_number: int, model: ModelVersion) -> None:
        states[round_number] = {name: tensor.clone() for name, tensor in model.state.items()}

    run = run_in_memory(ServerConfig(**settings), vehicles, on_commit=keep)  # type: ignore[arg-type]
    kept = best_round(run.history) if plan.select_on_validation else plan.rounds
    model = build_model(plan.model, plan.model_hparams)
    model.load_state_dict(states[kept])
    return model, run.history, kept


def best_round(history: Sequence[dict[str, object]]) -> int:
    """The evaluated round with the lowest federated ADE (the earliest on a tie)."""
    evaluated = [entry for entry in history if entry.get("ade") is not None]
    if not evaluated:
        raise ValueError("no round of this history was evaluated")
    return int(min(evaluated, key=lambda entry: float(entry["ade"]))["round"])  # type: ignore[arg-type,call-overload]


def _score(results: SeedResults, plan: TrainingPlan, method: str, model: TrajectoryModel, fold: FoldData, seed: int) -> None:
    """Deterministic (and, for a learnt model, best-of-k) errors of one model on every test set."""
    for test, windows in fold.tests.items():
        result = evaluate(model, windows)
        results.record(results.deterministic, method, test, result.ade_m, result.fde_m)
        if method != "cv" and plan.best_of > 1:
            best = best_of_k_errors(model, windows, k=plan.best_of, seed=seed)
            results.record(results.best_of_k, method, test, best.per_pedestrian_min_ade_m, best.per_pedestrian_min_fde_m)


def _score_local(results: SeedResults, models: Mapping[str, TrajectoryModel], fold: FoldData) -> None:
    """A client's own test set is scored by its own model; any other test set by the mean over all local models."""
    for test, windows in fold.tests.items():
        scored = [models[test]] if test in models else list(models.values())
        local = [evaluate(model, windows) for model in scored]
        results.record(results.deterministic, "slstm-local", test, statistics.fmean(r.ade_m for r in local),
                       statistics.fmean(r.fde_m for r in local))


def run_methods(plan: TrainingPlan, fold: FoldData, unit: str, seed: int) -> tuple[SeedResults, dict[str, TrajectoryModel]]:
    """Train and score every method of the plan on one fold with one seed; return the figures and the models."""
    results = SeedResults()
    models: dict[str, TrajectoryModel] = {}
    for method in plan.labels:
        started = time.perf_counter()
        overrides = plan.federated_overrides(method)
        if method == "cv":
            models[method] = build_model("cv")
        elif method in FIXED_CENTRAL_MODELS or method == "slstm-central":
            name = FIXED_CENTRAL_MODELS.get(method, plan.model)
            models[method], epoch = _train_central(plan, name, fold.pooled_train, fold.pooled_val, seed)
            results.selected.setdefault(method, {})[unit] = [epoch]
        elif method == "slstm-local":
            trained = {name: _train_central(plan, plan.model, windows, fold.val_by_client[name], seed)
                       for name, windows in fold.train_by_client.items()}
            _score_local(results, {name: model for name, (model, _) in trained.items()}, fold)
            results.selected.setdefault(method, {})[unit] = [epoch for _, epoch in trained.values()]
            log.info("%s seed %d %s: %.1f s", unit, seed, method, time.perf_counter() - started)
            continue
        elif overrides is not None:
            models[method], history, kept_round = _federated(plan, fold, overrides, seed)
            results.curves.setdefault(method, {})[unit] = history
            results.selected.setdefault(method, {})[unit] = [kept_round]
        else:
            raise ValueError(f"unknown method {method!r}; choose from {', '.join(METHODS)}")
        _score(results, plan, method, models[method], fold, seed)
        log.info("%s seed %d %s: %s (%.1f s)", unit, seed, method,
                 ", ".join(f"{test} {v['ade']:.3f}/{v['fde']:.3f}" for test, v in results.deterministic[method].items()),
                 time.perf_counter() - started)
    return results, models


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


def plot_curves(curves: Mapping[str, Mapping[str, Mapping[int, object]]], path: Path) -> None:
    """Validation ADE per round, the mean over seeds, one panel per unit."""
    units = sorted({unit for per_unit in curves.values() for unit in per_unit})
    figure = Figure(figsize=(4.5 * len(units), 3.8))
    axes = figure.subplots(1, len(units), squeeze=False)
    for axis, unit in zip(axes[0], units):
        for method, per_unit in curves.items():
            histories: list[list[dict[str, object]]] = list(per_unit.get(unit, {}).values())  # type: ignore[arg-type]
            if not histories:
                continue
            rounds = [h["round"] for h in histories[0]]
            mean_ade = [statistics.fmean(float(history[i]["ade"]) for history in histories)  # type: ignore[arg-type]
                        for i in range(len(rounds))]
            axis.plot(rounds, mean_ade, marker="o", markersize=3, label=method)
        axis.set_title(unit)
        axis.set_xlabel("round")
        axis.set_ylabel("validation ADE (m), mean over seeds")
    axes[0][0].legend(fontsize=7)
    figure.tight_layout()
    figure.savefig(path, dpi=110)


def _worker_setup(threads: int, log_level: int) -> None:
    torch.set_num_threads(threads)
    logging.basicConfig(level=log_level, format="%(asctime)s %(levelname)s %(processName)s %(name)s: %(message)s")


def run_unit(plan: TrainingPlan, unit: BenchmarkUnit, seeds: tuple[int, ...], plots_dir: Path) -> dict[int, SeedResults]:
    """One unit loaded once and run with every seed, the first seed's learnt models plotted (a plot costs
    seconds; constant velocity alone is not worth one): a worker's job."""
    fold = unit.load(plan.window_stride, plan.trains)
    log.info("%s: %d clients, %d train / %d val windows; tests %s", unit.name, len(fold.train_by_client),
             len(fold.pooled_train), len(fold.pooled_val), {test: len(w) for test, w in fold.tests.items()})
    by_seed: dict[int, SeedResults] = {}
    for seed in seeds:
        by_seed[seed], models = run_methods(plan, fold, unit.name, seed)
        if seed == seeds[0] and plan.trains:
            _plot_samples(models, next(iter(fold.tests.values())), plots_dir / f"samples_{unit.name}.png")
    return by_seed


def run_units(plan: TrainingPlan, units: Sequence[BenchmarkUnit], run: RunSettings) -> dict[int, dict[str, SeedResults]]:
    """Every unit with every seed, units in parallel processes when asked (2 single-threaded processes beat 1
    process with 2 threads on small LSTMs); units start in the given order, so put the largest first."""
    plots = run.out_dir / "plots"
    plots.mkdir(parents=True, exist_ok=True)
    if run.workers <= 1:
        outputs = [run_unit(plan, unit, run.seeds, plots) for unit in units]
    else:
        with ProcessPoolExecutor(max_workers=run.workers, mp_context=multiprocessing.get_context("spawn"),
                                 initializer=_worker_setup,
                                 initargs=(run.threads_per_worker, logging.getLogger().getEffectiveLevel())) as pool:
            outputs = list(pool.map(run_unit, *zip(*[(plan, unit, run.seeds, plots) for unit in units])))
    return {seed: {unit.name: output[seed] for unit, output in zip(units, outputs, strict=True)} for seed in run.seeds}


def with_groups(table: Table, groups: Mapping[str, Sequence[str]]) -> Table:
    """The table with one row per group: the plain mean over the group's test sets a method was scored on."""
    grouped: Table = {}
    for method, per_test in table.items():
        grouped[method] = dict(per_test)
        for group, members in groups.items():
            scored = [per_test[m] for m in members if m in per_test]
            if scored:
                grouped[method][group] = {metric: statistics.fmean(v[metric] for v in scored) for metric in METRICS}
    return grouped


def seed_statistics(per_seed: Mapping[int, Table]) -> Stats:
    """Mean, sample standard deviation (``None`` with one seed) and per-seed values of every figure."""
    stats: Stats = {}
    seeds = sorted(per_seed)
    methods = list(dict.fromkeys(method for seed in seeds for method in per_seed[seed]))
    for method in methods:
        rows = list(dict.fromkeys(row for seed in seeds for row in per_seed[seed].get(method, {})))
        for row in rows:
            for metric in METRICS:
                values = {seed: per_seed[seed][method][row][metric] for seed in seeds if row in per_seed[seed].get(method, {})}
                stats.setdefault(method, {}).setdefault(row, {})[metric] = {
                    "mean": statistics.fmean(values.values()),
                    "std": statistics.stdev(values.values()) if len(values) > 1 else None,
                    "per_seed": {str(seed): value for seed, value in values.items()},
                }
    return stats


def _cell(stat: Mapping[str, Mapping[str, object]]) -> str:
    def one(metric: str) -> str:
        mean, std = stat[metric]["mean"], stat[metric]["std"]
        return f"{mean:.2f}" if std is None else f"{mean:.2f} ± {std:.2f}"  # type: ignore[str-format]

    return f"{one('ade')} / {one('fde')}"


def fixed_figures(figures: Mapping[str, tuple[float, float]]) -> dict[str, dict[str, dict[str, object]]]:
    """Figures taken from elsewhere (a paper) in the statistics' shape: no seeds, no spread."""
    return {row: {metric: {"mean": value, "std": None, "per_seed": {}} for metric, value in zip(METRICS, pair)}
            for row, pair in figures.items()}


@dataclass(frozen=True)
class RunRecord:
    """What goes beside every table: how the figures were made."""

    command: str
    wall_time_s: float
    seeds: tuple[int, ...]
    model: str

    def caption(self) -> str:
        seeds = ", ".join(map(str, self.seeds))
        spread = "mean ± sample std over" if len(self.seeds) > 1 else "one seed, no spread:"
        return (f"Command: `{self.command}`  \nWall time: {self.wall_time_s / 60:.1f} min (whole run)  \n"
                f"Model of the slstm-* methods: `{self.model}`; {spread} seeds {seeds}; ADE / FDE in metres\n")


def markdown_table(stats: Stats, rows: Sequence[str], title: str, record: RunRecord) -> str:
    methods = list(stats)
    lines = [f"### {title}", "", record.caption(), "| | " + " | ".join(methods) + " |", "|---" * (len(methods) + 1) + "|"]
    for row in rows:
        cells = [_cell(stats[m][row]) if row in stats[m] else "-" for m in methods]
        lines.append(f"| {row} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def selection_table(selected: Mapping[str, Mapping[str, Mapping[int, object]]], units: Sequence[str], on_validation: bool,
                    record: RunRecord) -> str:
    """Which epoch (central, one per local model) or round (federated) each unit's model is from, per seed."""
    title = "best validation ADE" if on_validation else "the last one"
    lines = [f"### Epoch / round kept ({title}); seeds separated by ';'", "", record.caption(),
             "| method | " + " | ".join(units) + " |", "|---" * (len(units) + 1) + "|"]
    for method, per_unit in selected.items():
        cells = ["; ".join(",".join(map(str, kept)) for kept in per_unit.get(unit, {}).values()) or "-"  # type: ignore[call-overload]
                 for unit in units]
        lines.append(f"| {method} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def merged_seed_results(by_seed: Mapping[int, Mapping[str, SeedResults]], units: Sequence[str]) -> dict[int, SeedResults]:
    """Per seed, the given units' results merged (they are disjoint)."""
    merged: dict[int, SeedResults] = {}
    for seed, per_unit in by_seed.items():
        merged[seed] = SeedResults()
        for unit in units:
            merged[seed].merge(per_unit[unit])
    return merged


def by_unit_and_seed(per_seed: Mapping[int, SeedResults], kind: str) -> dict[str, dict[str, dict[int, object]]]:
    """method -> unit -> seed -> value of ``kind`` ("curves": federated history, "selected": epoch(s) / round kept)."""
    regrouped: dict[str, dict[str, dict[int, object]]] = {}
    for seed, results in per_seed.items():
        for method, per_unit in getattr(results, kind).items():
            for unit, value in per_unit.items():
                regrouped.setdefault(method, {}).setdefault(unit, {})[seed] = value
    return regrouped


def write_json(path: Path, value: object) -> None:
    path.write_text(json.dumps(value, indent=2) + "\n")


# ---------------------------------------------------------------------------------------------------
# ETH/UCY leave-one-scene-out


@dataclass(frozen=True)
class EthUcyFold:
    """Leave-one-scene-out fold ``scene`` of a Social GAN layout root: clients are the training files."""

    data_root: Path
    scene: str

    @property
    def name(self) -> str:
        return self.scene

    @property
    def training_bytes(self) -> int:
        return sum(p.stat().st_size for p in ethucy_files(self.data_root / self.scene / "train"))

    def load(self, window_stride: int, training: bool) -> FoldData:
        fold = self.data_root / self.scene
        if not fold.is_dir():
            raise FileNotFoundError(f"fold folder {fold} does not exist (expected the Social GAN layout <scene>/train|val|test)")
        test = {self.scene: load_ethucy_files(ethucy_files(fold / "test"))}
        if not training:
            return FoldData({}, {}, test)
        train = {path.stem: load_ethucy_files([path])[::window_stride] for path in ethucy_files(fold / "train")}
        val_files = {path.stem: path for path in ethucy_files(fold / "val")}
        val = {name: load_ethucy_files([val_files[name.replace("_train", "_val")]])[::window_stride] for name in train}
        return FoldData(train, val, test)


@dataclass(frozen=True)
class BenchmarkPlan:
    data_root: Path
    training: TrainingPlan
    run: RunSettings
    scenes: tuple[str, ...] = FOLDS


def write_run_files(
    plan: object, training: TrainingPlan, run: RunSettings, command: str, started_s: float,
    deterministic: Mapping[str, object], best_of_k: Mapping[str, object], per_seed: Mapping[int, SeedResults],
) -> tuple[RunRecord, dict[str, dict[str, dict[int, object]]]]:
    """What every suite writes beside its tables: results, best-of-k, curves (and their plot), selection, run.

    Returns the record that goes beside each table and the epochs / rounds kept.
    """
    curves = by_unit_and_seed(per_seed, "curves")
    selected = by_unit_and_seed(per_seed, "selected")
    if curves:
        plot_curves(curves, run.out_dir / "plots" / "federated_curves.png")
    record = RunRecord(command, time.perf_counter() - started_s, run.seeds, training.model_label)
    out = run.out_dir
    write_json(out / "results.json", deterministic)
    if training.best_of > 1:
        write_json(out / f"results_best_of_{training.best_of}.json", best_of_k)
    write_json(out / "curves.json", curves)
    write_json(out / "selected.json", selected)
    write_json(out / "run.json", {"command": record.command, "wall_time_s": record.wall_time_s,
                                  "plan": json.loads(json.dumps(asdict(plan), default=str))})  # type: ignore[call-overload]
    return record, selected


def run_benchmark(plan: BenchmarkPlan, command: str) -> Stats:
    """All folds and seeds; writes results(.json|.md), results_best_of_{k}.json, curves, selection, plots."""
    started = time.perf_counter()
    folds = [EthUcyFold(plan.data_root, scene) for scene in plan.scenes]
    if plan.run.workers > 1:
        folds.sort(key=lambda fold: -fold.training_bytes)
    per_seed = merged_seed_results(run_units(plan.training, folds, plan.run), plan.scenes)
    groups = {"avg": plan.scenes}
    deterministic = seed_statistics({seed: with_groups(r.deterministic, groups) for seed, r in per_seed.items()})
    best_of_k = seed_statistics({seed: with_groups(r.best_of_k, groups) for seed, r in per_seed.items()})
    record, selected = write_run_files(plan, plan.training, plan.run, command, started, deterministic, best_of_k, per_seed)
    out = plan.run.out_dir
    published_figures = {s: PUBLISHED_SLSTM[s] for s in plan.scenes}
    published_avg = (statistics.fmean(a for a, _ in published_figures.values()),
                     statistics.fmean(f for _, f in published_figures.values()))
    published = {"published-slstm": fixed_figures({**published_figures, "avg": published_avg})}
    rows = [*plan.scenes, "avg"]
    markdown = ["# Trajectory benchmark (ETH/UCY leave-one-scene-out)\n",
                markdown_table({**deterministic, **published}, rows, "Deterministic ADE/FDE (m)", record)]
    if best_of_k:
        markdown.append(markdown_table(best_of_k, rows, f"Best-of-{plan.training.best_of} ADE/FDE (m), per pedestrian", record))
    if selected:
        markdown.append(selection_table(selected, plan.scenes, plan.training.select_on_validation, record))
    (out / "results.md").write_text("\n".join(markdown))
    return deterministic


# ---------------------------------------------------------------------------------------------------
# Command line


def add_training_arguments(parser: argparse.ArgumentParser, default_methods: Sequence[str]) -> None:
    """The options every suite shares: methods, model, training budget, seeds, processes."""
    q, f = QUICK, FULL
    parser.add_argument("--out", type=Path, required=True, help="output folder")
    parser.add_argument("--methods", default=",".join(default_methods),
                        help=f"comma-separated methods, run exactly as listed, from {','.join(METHODS)} "
                             f"(default: {','.join(default_methods)})")
    parser.add_argument("--model", choices=[m for m in model_names() if m != "cv"], default=DEFAULT_MODEL,
                        help=f"architecture of every slstm-* method (central, local, federated); default {DEFAULT_MODEL}")
    add_setting_argument(parser, ServerConfig, "model_hparams_json")
    parser.add_argument("--epochs", type=int, default=None,
                        help=f"centralized/local training epochs (default: {f['epochs']}; --quick: {q['epochs']})")
    parser.add_argument("--rounds", type=int, default=None,
                        help=f"federated rounds (default: {f['rounds']}; --quick: {q['rounds']})")
    parser.add_argument("--local-epochs", type=int, default=TrainingPlan.local_epochs, help="epochs per federated round")
    parser.add_argument("--learning-rate", type=float, default=TrainingPlan.learning_rate,
                        help="Adam learning rate (of the first round / epoch under --lr-schedule)")
    schedule = parser.add_argument_group("client learning rate over federated rounds (centralised and local-only "
                                         "training: over their epochs)")
    for name in SCHEDULE_SETTINGS:
        add_setting_argument(schedule, ServerConfig, name)
    parser.add_argument("--proximal-mu", type=float, default=TrainingPlan.proximal_mu, help="FedProx mu of slstm-fedprox")
    add_setting_argument(parser, ServerConfig, "proximal_mode")
    parser.add_argument("--adaptive-server-learning-rate", type=float, default=TrainingPlan.adaptive_server_learning_rate,
                        help="server step size eta of slstm-fedadam and slstm-fedyogi (default: "
                             f"{TrainingPlan.adaptive_server_learning_rate:g})")
    parser.add_argument("--mu-sweep", default="",
                        help="FedProx mu values run in addition, as slstm-fedprox-mu<mu> (default: none; e.g. 0.001,0.01,0.1,1)")
    parser.add_argument("--best-of", type=int, default=None,
                        help=f"k of the best-of-k table (default: {f['best_of']}; --quick: {q['best_of']}; 1: none)")
    parser.add_argument("--seeds", type=int, default=None,
                        help=f"seeds run, from --seed on; figures are mean ± std (default: {f['seeds']}; --quick: {q['seeds']})")
    parser.add_argument("--seed", type=int, default=0, help="first seed (of initialisation, batch order, sampling)")
    parser.add_argument("--window-stride", type=int, default=None,
                        help=f"keep every n-th training/validation window (default: {f['window_stride']}; "
                             f"--quick: {q['window_stride']})")
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads per process")
    parser.add_argument("--workers", type=int, default=1, help="units (folds, experiments) x seeds trained in parallel")
    parser.add_argument("--selection", choices=["best-val", "last"], default="best-val",
                        help="checkpoint kept: best validation ADE (default) or the last epoch/round")
    encoding = parser.add_argument_group("update encoding of the federated methods")
    for name in ENCODING_SETTINGS:
        add_setting_argument(encoding, ServerConfig, name)
    privacy = parser.add_argument_group("client-level differential privacy of the federated methods (DP-FedAvg)")
    for name in BENCHMARK_PRIVACY_SETTINGS:
        add_setting_argument(privacy, ServerConfig, name)
    parser.add_argument("--quick", action="store_true",
                        help=f"smoke test: {q['epochs']} epoch, {q['rounds']} rounds, every {q['window_stride']}th "
                             f"training window, best-of-{q['best_of']}, {q['seeds']} seed (explicit flags still win)")


def _budget(args: argparse.Namespace, name: str) -> int:
    value = getattr(args, name)
    return int(value if value is not None else (QUICK if args.quick else FULL)[name])


def training_from_args(args: argparse.Namespace) -> tuple[TrainingPlan, RunSettings]:
    methods = tuple(m for m in args.methods.split(",") if m)
    unknown = sorted(set(methods) - set(METHODS))
    if unknown or not methods:
        raise ValueError(f"unknown method(s) {', '.join(unknown) or '(none given)'}; choose from {', '.join(METHODS)}")
    seeds = _budget(args, "seeds")
    model_hparams = model_hparams_from_json(args.model, args.model_hparams_json)
    if min(seeds, _budget(args, "epochs"), _budget(args, "rounds"), _budget(args, "best_of"), _budget(args, "window_stride")) < 1:
        raise ValueError("--seeds, --epochs, --rounds, --best-of and --window-stride must be >= 1")
    training = TrainingPlan(
        methods=methods, model=args.model, model_hparams=model_hparams, epochs=_budget(args, "epochs"), rounds=_budget(args, "rounds"),
        local_epochs=args.local_epochs, learning_rate=args.learning_rate, proximal_mu=args.proximal_mu,
        adaptive_server_learning_rate=args.adaptive_server_learning_rate,
        mu_sweep=tuple(float(m) for m in args.mu_sweep.split(",") if m), best_of=_budget(args, "best_of"),
        window_stride=_budget(args, "window_stride"), select_on_validation=args.selection == "best-val",
        federation={name: getattr(args, name) for name in ("proximal_mode", *ENCODING_SETTINGS, *BENCHMARK_PRIVACY_SETTINGS)},
        schedule={name: getattr(args, name) for name in SCHEDULE_SETTINGS},
    )
    training.learning_rates(training.epochs)  # the schedule refuses bad settings here, before any training
    run = RunSettings(out_dir=args.out, seeds=tuple(range(args.seed, args.seed + seeds)), workers=max(1, args.workers),
                      threads_per_worker=max(1, args.threads))
    return training, run


def model_hparams_from_json(model: str, text: str) -> dict[str, object]:
    """``--model-hparams-json`` as the server reads its ``model_hparams_json``, checked by building ``model`` with it."""
    hparams = ServerConfig(insecure=True, model=model, model_hparams_json=text).model_hparams  # as every federation here
    build_model(model, hparams)  # unknown names and wrongly typed values fail here, before any training
    return hparams


_NOT_OPTIONS = {"command", "handler", "suite", "suite_run", "log_level"}


def command_line(args: argparse.Namespace) -> str:
    """The command that repeats this run, every option spelled out (the defaults of the day included)."""
    words = ["fedvru", "benchmark", args.suite]
    for name, value in vars(args).items():
        if name in _NOT_OPTIONS or value is None or value is False or value == "":
            continue
        words.append(f"--{name.replace('_', '-')}" + ("" if value is True else f" {shlex.quote(str(value))}"))
    return " ".join(words)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from fedvru.server import cross_dataset_benchmark

    suites = parser.add_subparsers(dest="suite", required=True, metavar="SUITE")
    trajectories = suites.add_parser("trajectories", help="ETH/UCY leave-one-scene-out (Social GAN protocol)",
                                     description="ETH/UCY leave-one-scene-out (Social GAN protocol).")
    trajectories.add_argument("--data", type=Path, required=True, help="ETH/UCY root in the Social GAN layout")
    trajectories.add_argument("--scenes", default=",".join(FOLDS), help="comma-separated folds (default: all five)")
    add_training_arguments(trajectories, DEFAULT_METHODS)
    trajectories.set_defaults(suite_run=run_trajectories)
    cross = suites.add_parser("cross-dataset", help=cross_dataset_benchmark.SUMMARY, description=cross_dataset_benchmark.SUMMARY)
    cross_dataset_benchmark.add_arguments(cross)
    cross.set_defaults(suite_run=cross_dataset_benchmark.run)


def run_trajectories(args: argparse.Namespace) -> int:
    torch.set_num_threads(max(1, args.threads))
    training, run_settings = training_from_args(args)
    plan = BenchmarkPlan(data_root=args.data, training=training, run=run_settings,
                         scenes=tuple(s for s in args.scenes.split(",") if s))
    results = run_benchmark(plan, command_line(args))
    sys.stdout.write((run_settings.out_dir / "results.md").read_text())
    return 0 if all(math.isfinite(float(v["avg"]["ade"]["mean"])) for v in results.values()) else 1  # type: ignore[arg-type]


def run(args: argparse.Namespace) -> int:
    handler: Callable[[argparse.Namespace], int] = args.suite_run
    return handler(args)
