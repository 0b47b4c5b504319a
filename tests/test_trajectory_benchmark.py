"""The leave-one-scene-out benchmark harness on the real ETH/UCY files (quick mode), and its seed statistics."""

from __future__ import annotations

import argparse
import dataclasses
import json
import shlex
import statistics
from pathlib import Path

import pytest

import fedvru.server.trajectory_benchmark as benchmark
from fedvru.common.cli import main
from fedvru.common.training.local import LocalTrainingConfig
from fedvru.server.trajectory_benchmark import TrainingPlan, seed_statistics, with_groups
from conftest import datasets_root, walker_windows

pytestmark = pytest.mark.timeout(300)

WALL_CLOCK_KEYS = {"duration_s", "phases"}


def without_wall_clock(value: object) -> object:
    """The learning figures of a benchmark output, without the timings that differ between any two runs."""
    if isinstance(value, dict):
        return {key: without_wall_clock(item) for key, item in value.items() if key not in WALL_CLOCK_KEYS}
    if isinstance(value, list):
        return [without_wall_clock(item) for item in value]
    return value


def _eth_ucy() -> Path:
    data = datasets_root() / "eth_ucy"
    if not (data / "zara1" / "train").is_dir():
        pytest.skip(f"ETH/UCY data not found under {data} (set FEDVRU_DATASETS)")
    return data


def _tables(markdown: str) -> list[str]:
    return markdown.split("### ")[1:]


def test_quick_benchmark_writes_tables_curves_and_plots(tmp_path: Path) -> None:
    out = tmp_path / "bench"
    code = main(["benchmark", "trajectories", "--data", str(_eth_ucy()), "--out", str(out), "--quick", "--scenes", "zara1",
                 "--methods", "cv,slstm-central,slstm-fedprox", "--threads", "1"])
    assert code == 0
    results = json.loads((out / "results.json").read_text())
    assert set(results) == {"cv", "slstm-central", "slstm-fedprox"}
    cv = results["cv"]["zara1"]
    assert cv["ade"]["mean"] == pytest.approx(0.43, abs=0.01)  # the known constant-velocity figure
    assert cv["ade"]["per_seed"] == {"0": cv["ade"]["mean"]} and cv["ade"]["std"] is None  # --quick: one seed
    assert results["cv"]["avg"] == results["cv"]["zara1"]
    assert not (out / "results_best_of_20.json").exists()
    best = json.loads((out / "results_best_of_3.json").read_text())  # --quick's k is 3, and the file says so
    assert set(best) == {"slstm-central", "slstm-fedprox"}
    curves = json.loads((out / "curves.json").read_text())
    assert [h["round"] for h in curves["slstm-fedprox"]["zara1"]["0"]] == [1, 2]  # --quick: 2 rounds, as its help says
    kept_round = min(curves["slstm-fedprox"]["zara1"]["0"], key=lambda h: h["ade"])["round"]
    assert json.loads((out / "selected.json").read_text()) == {"slstm-central": {"zara1": {"0": [1]}},
                                                               "slstm-fedprox": {"zara1": {"0": [kept_round]}}}
    markdown = (out / "results.md").read_text()
    tables = _tables(markdown)
    assert [table.splitlines()[0] for table in tables] == [
        "Deterministic ADE/FDE (m)", "Best-of-3 ADE/FDE (m), per pedestrian",
        "Epoch / round kept (best validation ADE); seeds separated by ';'"]
    wall_time_s = json.loads((out / "run.json").read_text())["wall_time_s"]
    for table in tables:
        assert "Command: `fedvru " in table and f"Wall time: {wall_time_s / 60:.1f} min" in table
    assert "| zara1 |" in markdown
    assert (out / "plots" / "samples_zara1.png").stat().st_size > 10_000
    assert (out / "plots" / "federated_curves.png").stat().st_size > 10_000


def test_cv_alone_runs_no_training_and_no_federation(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    def forbidden(*args: object, **kwargs: object) -> None:
        raise AssertionError("--methods cv must neither train nor federate")

    monkeypatch.setattr(benchmark, "run_in_memory", forbidden)
    monkeypatch.setattr(benchmark, "train_local", forbidden)
    out = tmp_path / "cv"
    assert main(["benchmark", "trajectories", "--data", str(_eth_ucy()), "--out", str(out), "--methods", "cv",
                 "--scenes", "zara1,hotel", "--threads", "1"]) == 0
    results = json.loads((out / "results.json").read_text())
    assert list(results) == ["cv"]
    assert results["cv"]["hotel"]["ade"]["mean"] == pytest.approx(0.32, abs=0.01)
    assert list(results["cv"]["zara1"]["ade"]["per_seed"]) == ["0", "1", "2"]  # the default 3 seeds
    assert json.loads((out / "curves.json").read_text()) == {}
    assert json.loads((out / "results_best_of_20.json").read_text()) == {}


def test_seeds_give_mean_and_sample_std_per_figure_and_group() -> None:
    per_seed = {
        seed: with_groups({"m": {"a": {"ade": ade, "fde": 2 * ade}, "b": {"ade": 1.0, "fde": 3.0}}}, {"avg": ["a", "b"]})
        for seed, ade in ((0, 0.2), (1, 0.4), (2, 0.9))
    }
    stats = seed_statistics(per_seed)
    assert stats["m"]["a"]["ade"] == {"mean": pytest.approx(0.5), "std": pytest.approx(statistics.stdev([0.2, 0.4, 0.9])),
                                      "per_seed": {"0": 0.2, "1": 0.4, "2": 0.9}}
    averages = [0.6, 0.7, 0.95]  # per seed, the mean over the scenes; then mean and std over seeds
    assert stats["m"]["avg"]["ade"]["per_seed"] == {str(s): pytest.approx(v) for s, v in enumerate(averages)}
    assert stats["m"]["avg"]["ade"]["std"] == pytest.approx(statistics.stdev(averages))
    assert stats["m"]["b"]["fde"]["std"] == 0.0
    assert seed_statistics({7: per_seed[0]})["m"]["a"]["ade"]["std"] is None


def test_two_seeds_differ_and_are_summarised(tmp_path: Path) -> None:
    out = tmp_path / "seeds"
    assert main(["benchmark", "trajectories", "--data", str(_eth_ucy()), "--out", str(out), "--quick", "--scenes", "zara1",
                 "--methods", "slstm-central", "--seeds", "2", "--seed", "5", "--best-of", "1", "--threads", "1"]) == 0
    ade = json.loads((out / "results.json").read_text())["slstm-central"]["zara1"]["ade"]
    assert set(ade["per_seed"]) == {"5", "6"} and ade["per_seed"]["5"] != ade["per_seed"]["6"]
    assert ade["mean"] == pytest.approx(statistics.fmean(ade["per_seed"].values()))
    assert ade["std"] == pytest.approx(statistics.stdev(ade["per_seed"].values()))
    assert " ± " in (out / "results.md").read_text()
    assert not list(out.glob("results_best_of_*.json"))  # --best-of 1: no best-of table


def test_model_reaches_every_slstm_method_and_the_sweep_only_when_asked(monkeypatch: pytest.MonkeyPatch) -> None:
    assert TrainingPlan(methods=("cv", "slstm-fedavg")).labels == ("cv", "slstm-fedavg")
    plan = TrainingPlan(methods=("slstm-fedavg", "slstm-fedprox"), proximal_mu=0.5, mu_sweep=(0.1,), model="vlstm")
    assert plan.labels == ("slstm-fedavg", "slstm-fedprox", "slstm-fedprox-mu0.1")
    assert plan.federated_overrides("slstm-fedprox") == {"strategy": "fedprox", "proximal_mu": 0.5}
    assert plan.federated_overrides("slstm-fedprox-mu0.1") == {"strategy": "fedprox", "proximal_mu": 0.1}
    assert plan.federated_overrides("slstm-central") is None
    assert plan.federated_overrides("slstm-fedyogi") == {"strategy": "fedavg", "proximal_mu": 0.5, "server_optimizer": "yogi",
                                                         "server_learning_rate": 0.01}
    assert plan.federated_overrides("slstm-fednova") == {"strategy": "fednova", "proximal_mu": 0.5}
    built: list[str] = []
    configs: list[object] = []
    monkeypatch.setattr(benchmark, "_fresh_model",
                        lambda name, hparams, seed: built.append(name) or benchmark.build_model("cv"))
    monkeypatch.setattr(benchmark, "train_local", lambda *args, **kwargs: None)

    def no_federation(config: object, *args: object, **kwargs: object) -> None:
        configs.append(config)
        raise RuntimeError("stop here")

    monkeypatch.setattr(benchmark, "run_in_memory", no_federation)
    fold = benchmark.FoldData({"a": walker_windows(4, 0)}, {"a": walker_windows(2, 1)}, {"t": walker_windows(2, 2)})
    local = TrainingPlan(methods=("vlstm", "slstm-central", "slstm-local"), model="slstm-residual-cv", best_of=1,
                         select_on_validation=False)
    benchmark.run_methods(local, fold, "unit", seed=0)
    assert built == ["vlstm", "slstm-residual-cv", "slstm-residual-cv"]
    with pytest.raises(RuntimeError, match="stop here"):
        benchmark.run_methods(TrainingPlan(methods=("slstm-fedavg",), model="slstm-residual-cv"), fold, "unit", seed=0)
    assert [(c.model, c.strategy) for c in configs] == [("slstm-residual-cv", "fedavg")]  # type: ignore[attr-defined]


def test_parallel_folds_give_the_serial_numbers(tmp_path: Path) -> None:
    common = ["benchmark", "trajectories", "--data", str(_eth_ucy()), "--quick", "--scenes", "zara1,hotel",
              "--methods", "cv,slstm-fedavg", "--best-of", "1", "--threads", "1"]  # best-of-k sampling is the slow part
    assert main([*common, "--out", str(tmp_path / "serial")]) == 0
    assert main([*common, "--out", str(tmp_path / "parallel"), "--workers", "2"]) == 0
    for name in ("results.json", "curves.json", "selected.json"):
        serial = without_wall_clock(json.loads((tmp_path / "serial" / name).read_text()))
        parallel = without_wall_clock(json.loads((tmp_path / "parallel" / name).read_text()))
        assert parallel == serial, name
        assert list(parallel["slstm-fedavg"]) == ["zara1", "hotel"] + (["avg"] if name.startswith("results") else [])


def test_dp_and_encoding_flags_reach_every_federated_method_and_the_curve_reports_epsilon() -> None:
    """``--dp-noise-multiplier`` and friends make each federated method DP-FedAvg, with ε in its history; the update
    encoding travels with them."""
    parser = argparse.ArgumentParser()
    benchmark.add_training_arguments(parser, benchmark.DEFAULT_METHODS)
    args = parser.parse_args(["--out", "x", "--methods", "slstm-fedavg", "--dp-noise-multiplier", "0.8", "--dp-clip-norm", "0.3",
                              "--update-encoding", "fp16"])
    plan, _ = benchmark.training_from_args(args)
    assert plan.federation["dp_noise_multiplier"] == 0.8 and plan.federation["dp_clip_norm"] == 0.3
    assert plan.federation["update_encoding"] == "fp16"
    assert "min_fit_results" not in plan.federation  # the quorum stays the whole fleet of scenes
    clients = {name: walker_windows(6, seed) for seed, name in enumerate(("a", "b", "c"))}
    fold = benchmark.FoldData(clients, {name: walker_windows(2, 9) for name in clients}, {"t": walker_windows(2, 2)})
    dp_plan = dataclasses.replace(plan, model="vlstm", rounds=2, epochs=1)
    _, history, _ = benchmark._federated(dp_plan, fold, dp_plan.federated_overrides("slstm-fedavg"), seed=0)
    epsilons = [entry["epsilon"] for entry in history]
    parameters = sum(p.numel() for p in benchmark.build_model("vlstm").state_dict().values())
    assert all(entry["bytes_up"] < 0.6 * 3 * 4 * parameters for entry in history)  # three fp16 updates, not float32
    assert all(epsilon is not None and epsilon > 0 for epsilon in epsilons) and epsilons[0] < epsilons[1]


SMALL_RESIDUAL = {"embedding_dim": 8, "hidden_dim": 16}


def _parsed(*flags: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    benchmark.add_training_arguments(parser, benchmark.DEFAULT_METHODS)
    return parser.parse_args(["--out", "x", *flags])


def test_model_hparams_and_the_learning_rate_schedule_reach_central_and_federated_training(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """``--model-hparams-json`` builds the slstm-* methods' model (not the fixed baselines'), and ``--lr-schedule``
    anneals the client rate over federated rounds and over centralised epochs alike."""
    args = _parsed("--methods", "vlstm,slstm-central,slstm-fedavg", "--model", "slstm-residual-cv",
                   "--model-hparams-json", json.dumps(SMALL_RESIDUAL), "--lr-schedule", "cosine",
                   "--lr-min-fraction", "0.5", "--epochs", "3", "--rounds", "2", "--learning-rate", "0.004")
    plan, _ = benchmark.training_from_args(args)
    assert plan.model_hparams == SMALL_RESIDUAL and plan.hparams_of("vlstm") == {}
    assert plan.learning_rates(3) == pytest.approx((0.004, 0.003, 0.002))
    assert plan.model_label == 'slstm-residual-cv {"embedding_dim": 8, "hidden_dim": 16}'
    assert TrainingPlan().learning_rates(2) == (3e-3, 3e-3)  # the default: constant
    command = benchmark.command_line(argparse.Namespace(suite="trajectories", **vars(args)))
    words = shlex.split(command)  # the command repeats the run: the JSON survives the shell
    assert json.loads(words[words.index("--model-hparams-json") + 1]) == SMALL_RESIDUAL
    configs: list[LocalTrainingConfig] = []
    real_train_local = benchmark.train_local
    monkeypatch.setattr(benchmark, "train_local", lambda model, windows, config, **kwargs: configs.append(config)
                        or real_train_local(model, windows, config, **kwargs))
    servers: list[object] = []
    real_run_in_memory = benchmark.run_in_memory
    monkeypatch.setattr(benchmark, "run_in_memory", lambda config, *a, **k: servers.append(config)
                        or real_run_in_memory(config, *a, **k))
    clients = {name: walker_windows(6, seed) for seed, name in enumerate(("a", "b"))}
    fold = benchmark.FoldData(clients, {name: walker_windows(2, 9) for name in clients}, {"t": walker_windows(2, 2)})
    central, _ = benchmark._train_central(plan, plan.model, fold.pooled_train, fold.pooled_val, seed=0)
    baseline, _ = benchmark._train_central(plan, "vlstm", fold.pooled_train, fold.pooled_val, seed=0)
    federated, history, _ = benchmark._federated(plan, fold, plan.federated_overrides("slstm-fedavg"), seed=0)
    assert central.cell.hidden_size == federated.cell.hidden_size == 16 and baseline.cell.hidden_size == 128
    assert configs[0].epoch_learning_rates == pytest.approx((0.004, 0.003, 0.002))
    server = servers[0]
    assert server.model_hparams == SMALL_RESIDUAL and server.lr_schedule == "cosine"  # type: ignore[attr-defined]
    assert server.lr_min_fraction == 0.5 and len(history) == 2  # type: ignore[attr-defined]


@pytest.mark.parametrize("text", ['{"hidden": 16}', '{"hidden_dim": "16"}', "[16]", "{"])
def test_bad_model_hparams_are_refused_before_training(text: str) -> None:
    with pytest.raises(ValueError, match="hidden|JSON"):
        benchmark.training_from_args(_parsed("--model", "slstm-residual-cv", "--model-hparams-json", text))
