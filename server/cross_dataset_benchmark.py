"""Benchmark forecasters across datasets: every ETH/UCY scene, SDD video and nuScenes city is a client.

Each client stands for a city's fleet: the five ETH/UCY scenes (``<scene>/test/*.txt`` of the
Social GAN layout, the scenes' full recordings), each SDD video (pedestrians, or cyclists too
with ``--with-cyclists``; metres through ``estimated_scales.yaml``, 2.5 Hz) and, with
``--nuscenes``, each nuScenes location. Every client's agents are dealt 3:1:1 into train,
validation and test by order of first appearance (:func:`fedvru.common.data.datasets.deal_tracks`):
the SDD excerpts last 14-19 s and nuScenes scenes 20 s, too short to cut by time, and one rule
for every dataset keeps the figures comparable.

Two experiments, with the methods, selection and seeds of :mod:`fedvru.server.trajectory_benchmark`:

- in-domain: every client trains (local-only, centralised on the pooled clients, FedAvg and
  FedProx over all clients through the one round driver, in memory); each client's test agents
  are scored, and a dataset's figure is the plain mean over its clients;
- cross-domain: only the ETH/UCY clients train; the other datasets' clients are scored.

Local-only models are scored on their own client's test agents (in-domain) and, on a client that
did not train, as the mean over the local models (cross-domain).
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import torch

from fedvru.common.data.datasets import LabelledRows, deal_tracks, require_windows
from fedvru.common.data.ethucy import ethucy_files, read_ethucy_file
from fedvru.common.data.nuscenes import read_nuscenes, split_tables_path, vru_categories
from fedvru.common.data.sdd import sdd_recording, sdd_videos, vru_classes
from fedvru.common.data.windows import SceneWindow
from fedvru.server.trajectory_benchmark import (
    FOLDS,
    FoldData,
    RunSettings,
    Stats,
    TrainingPlan,
    add_training_arguments,
    command_line,
    markdown_table,
    merged_seed_results,
    run_units,
    seed_statistics,
    selection_table,
    training_from_args,
    with_groups,
    write_run_files,
)

SUMMARY = __doc__.splitlines()[0]
DEFAULT_METHODS = ("cv", "slstm-local", "slstm-central", "slstm-fedavg", "slstm-fedprox")
SPLIT_SHARES = (3, 1, 1)  # train, validation, test agents of every five
DATASET_TITLES = {"eth_ucy": "ETH/UCY", "sdd": "SDD", "nuscenes": "nuScenes"}
IN_DOMAIN = "in-domain"
CROSS_DOMAIN = "cross-domain"


@dataclass(frozen=True)
class DatasetRoots:
    eth_ucy: Path  # Social GAN layout root
    sdd: Path  # the folder holding estimated_scales.yaml
    nuscenes: Path | None  # tables folder <dataroot>/<version>
    with_cyclists: bool = False

    @property
    def datasets(self) -> tuple[str, ...]:
        return ("eth_ucy", "sdd") if self.nuscenes is None else ("eth_ucy", "sdd", "nuscenes")


def _recordings(roots: DatasetRoots, dataset: str) -> dict[str, list[LabelledRows]]:
    """Client name -> its recordings, for one dataset."""
    if dataset == "eth_ucy":
        return {scene: [LabelledRows(path.stem, read_ethucy_file(path), None) for path in ethucy_files(roots.eth_ucy / scene / "test")]
                for scene in FOLDS}
    if dataset == "sdd":
        classes = vru_classes(roots.with_cyclists)
        return {f"sdd-{scene}-{video}": [sdd_recording(roots.sdd, scene, video, classes)] for scene, video in sdd_videos(roots.sdd)}
    assert roots.nuscenes is not None
    dataroot, version = split_tables_path(roots.nuscenes)
    by_city: dict[str, list[LabelledRows]] = {}
    for scene in read_nuscenes(dataroot, version, vru_categories(roots.with_cyclists)):
        by_city.setdefault(f"nuscenes-{scene.location}", []).append(scene.recording)
    return by_city


@dataclass(frozen=True)
class ClientSplits:
    train: list[SceneWindow]
    val: list[SceneWindow]
    test: list[SceneWindow]


def client_splits(name: str, recordings: list[LabelledRows]) -> ClientSplits:
    """A client's windows, its agents dealt 3:1:1 into train, validation and test; each part must hold a window."""
    parts = [deal_tracks(recording, SPLIT_SHARES) for recording in recordings]
    train, val, test = ([window for part in parts for window in part[index].windows()] for index in range(3))
    source = f"client {name}"
    return ClientSplits(require_windows(train, "train", source), require_windows(val, "validation", source),
                        require_windows(test, "test", source))


@dataclass(frozen=True)
class CrossDatasetExperiment:
    """Clients of ``train_datasets`` train; the clients of ``test_datasets`` are scored."""

    name: str
    roots: DatasetRoots
    train_datasets: tuple[str, ...]
    test_datasets: tuple[str, ...]

    def clients(self, dataset: str) -> dict[str, ClientSplits]:
        return {name: client_splits(name, recordings) for name, recordings in _recordings(self.roots, dataset).items()}

    def load(self, window_stride: int, training: bool) -> FoldData:
        """Every client's windows: its agents must be dealt to find the test ones, so ``training`` saves nothing."""
        splits = {dataset: self.clients(dataset) for dataset in dict.fromkeys(self.train_datasets + self.test_datasets)}
        training = {name: client for dataset in self.train_datasets for name, client in splits[dataset].items()}
        return FoldData(
            {name: client.train[::window_stride] for name, client in training.items()},
            {name: client.val[::window_stride] for name, client in training.items()},
            {name: client.test for dataset in self.test_datasets for name, client in splits[dataset].items()},
        )


@dataclass(frozen=True)
class CrossDatasetPlan:
    roots: DatasetRoots
    training: TrainingPlan
    run: RunSettings

    @property
    def experiments(self) -> tuple[CrossDatasetExperiment, ...]:
        datasets = self.roots.datasets
        return (CrossDatasetExperiment(IN_DOMAIN, self.roots, datasets, datasets),
                CrossDatasetExperiment(CROSS_DOMAIN, self.roots, ("eth_ucy",), datasets[1:]))


def _group_title(dataset: str) -> str:
    return f"{DATASET_TITLES[dataset]} (mean)"


def run_cross_dataset(plan: CrossDatasetPlan, command: str) -> dict[str, Stats]:
    """Both experiments with every seed; writes results(.json|.md), results_best_of_{k}.json, curves, selection."""
    started = time.perf_counter()
    by_seed = run_units(plan.training, plan.experiments, plan.run)
    deterministic: dict[str, Stats] = {}
    best_of_k: dict[str, Stats] = {}
    rows_of: dict[str, list[str]] = {}
    for experiment in plan.experiments:
        per_seed = merged_seed_results(by_seed, [experiment.name])
        tested = dict.fromkeys(test for results in per_seed.values() for table in results.deterministic.values() for test in table)
        clients = {dataset: [c for c in tested if _dataset_of(c) == dataset] for dataset in experiment.test_datasets}
        groups = {_group_title(dataset): names for dataset, names in clients.items()}
        rows = [row for dataset in experiment.test_datasets for row in (*clients[dataset], _group_title(dataset))]
        rows_of[experiment.name] = rows
        deterministic[experiment.name] = _in_order(
            seed_statistics({s: with_groups(r.deterministic, groups) for s, r in per_seed.items()}), rows)
        best_of_k[experiment.name] = _in_order(seed_statistics({s: with_groups(r.best_of_k, groups) for s, r in per_seed.items()}), rows)
    merged = merged_seed_results(by_seed, [experiment.name for experiment in plan.experiments])
    record, selected = write_run_files(plan, plan.training, plan.run, command, started, deterministic, best_of_k, merged)
    out = plan.run.out_dir
    titles = {IN_DOMAIN: "In-domain: every client trains, each client's test agents scored",
              CROSS_DOMAIN: "Cross-domain: ETH/UCY clients train, the other datasets' clients scored"}
    markdown = ["# Cross-dataset benchmark (a client per ETH/UCY scene, SDD video, nuScenes city)\n"]
    for experiment in plan.experiments:
        rows = rows_of[experiment.name]
        markdown.append(markdown_table(deterministic[experiment.name], rows, f"{titles[experiment.name]}: deterministic ADE/FDE (m)",
                                       record))
        if best_of_k[experiment.name]:
            markdown.append(markdown_table(best_of_k[experiment.name], rows,
                                           f"{titles[experiment.name]}: best-of-{plan.training.best_of} ADE/FDE (m), per pedestrian",
                                           record))
    if selected:
        markdown.append(selection_table(selected, [e.name for e in plan.experiments], plan.training.select_on_validation, record))
    (out / "results.md").write_text("\n".join(markdown))
    return deterministic


def _in_order(stats: Stats, rows: list[str]) -> Stats:
    """Each dataset's clients, then its mean: the order of the markdown tables."""
    return {method: {row: per_row[row] for row in rows if row in per_row} for method, per_row in stats.items()}


def _dataset_of(client: str) -> str:
    if client.startswith("sdd-"):
        return "sdd"
    if client.startswith("nuscenes-"):
        return "nuscenes"
    return "eth_ucy"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--eth-ucy", type=Path, required=True, help="ETH/UCY root in the Social GAN layout")
    parser.add_argument("--sdd", type=Path, required=True, help="SDD root: the folder holding estimated_scales.yaml")
    parser.add_argument("--nuscenes", type=Path, default=None,
                        help="nuScenes tables folder <dataroot>/<version> (e.g. .../v1.0-mini); needs the nuscenes extra")
    parser.add_argument("--with-cyclists", action="store_true",
                        help="SDD and nuScenes cyclists too (Biker, ridden bicycles); default: pedestrians only, as ETH/UCY")
    add_training_arguments(parser, DEFAULT_METHODS)


def run(args: argparse.Namespace) -> int:
    torch.set_num_threads(max(1, args.threads))
    training, run_settings = training_from_args(args)
    roots = DatasetRoots(args.eth_ucy, args.sdd, args.nuscenes, args.with_cyclists)
    results = run_cross_dataset(CrossDatasetPlan(roots, training, run_settings), command_line(args))
    sys.stdout.write((run_settings.out_dir / "results.md").read_text())
    finite = all(math.isfinite(float(stat["ade"]["mean"]))  # type: ignore[arg-type]
                 for stats in results.values() for per_row in stats.values() for stat in per_row.values())
    return 0 if finite else 1
