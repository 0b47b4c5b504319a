"""In-process federation: the benchmark path, built from the gRPC service's own pieces."""

from __future__ import annotations

import torch

import pytest

from fedvru.common.training import evaluate
from fedvru.server.inprocess import InProcessPlan, SimulatedClient, best_round, run_inprocess_federation
from fedvru.server.strategy import ClientFitSettings, build_strategy
from conftest import walker_windows

HPARAMS = {"hidden_dim": 16, "embedding_dim": 8}


def _clients() -> list[SimulatedClient]:
    return [
        SimulatedClient(f"c{i}", walker_windows(24, seed=i), walker_windows(8, seed=100 + i)) for i in range(3)
    ]


def _settings(mu: float, encoding: str = "raw") -> ClientFitSettings:
    return ClientFitSettings(
        proximal_mu=mu, local_epochs=1, batch_size=8, learning_rate=5e-3, update_encoding=encoding, topk_fraction=0.1,
        update_kind="delta",
    )


def test_federation_learns_and_is_deterministic() -> None:
    plan = InProcessPlan(rounds=4, fraction_fit=1.0, seed=3)
    model, history = run_inprocess_federation("lstm-ed", HPARAMS, _clients(), build_strategy("fedprox", _settings(0.01)), plan)
    assert [h["round"] for h in history] == [1, 2, 3, 4]
    assert history[-1]["ade"] < history[0]["ade"]
    again, _ = run_inprocess_federation("lstm-ed", HPARAMS, _clients(), build_strategy("fedprox", _settings(0.01)), plan)
    for name, tensor in model.state_dict().items():
        assert torch.equal(tensor, again.state_dict()[name])


def test_fedprox_with_mu_zero_is_fedavg() -> None:
    plan = InProcessPlan(rounds=2, seed=1)
    fedavg, h1 = run_inprocess_federation("lstm-ed", HPARAMS, _clients(), build_strategy("fedavg", _settings(0.5)), plan)
    fedprox, h2 = run_inprocess_federation("lstm-ed", HPARAMS, _clients(), build_strategy("fedprox", _settings(0.0)), plan)
    assert h1 == h2
    for name, tensor in fedavg.state_dict().items():
        assert torch.equal(tensor, fedprox.state_dict()[name])


def test_partial_participation_and_lossy_encoding() -> None:
    plan = InProcessPlan(rounds=2, fraction_fit=0.34, min_fit_clients=1, seed=0)
    _, history = run_inprocess_federation("lstm-ed", HPARAMS, _clients(), build_strategy("fedavg", _settings(0.0, "int8")), plan)
    assert [h["selected"] for h in history] == [2, 2]  # ceil(0.34 × 3)
    assert all(h["ade"] is not None and h["ade"] > 0 for h in history)


def test_select_best_returns_the_round_with_the_lowest_federated_ade() -> None:
    clients = _clients()
    plan = InProcessPlan(rounds=4, seed=3, select_best=True)
    model, history = run_inprocess_federation("lstm-ed", HPARAMS, clients, build_strategy("fedavg", _settings(0.0, "raw")),
                                              plan)
    kept = best_round(history)
    assert history[kept - 1]["ade"] == min(h["ade"] for h in history)
    results = [evaluate(model, c.test_windows) for c in clients]
    ade = sum(r.ade_m * r.num_examples for r in results) / sum(r.num_examples for r in results)
    assert ade == pytest.approx(history[kept - 1]["ade"], rel=1e-12)


def test_best_round_skips_rounds_without_evaluation() -> None:
    assert best_round([{"round": 1, "ade": None}, {"round": 2, "ade": 0.5}, {"round": 3, "ade": 0.4}]) == 3
    assert best_round([{"round": 1, "ade": 0.4}, {"round": 2, "ade": 0.4}]) == 1
    with pytest.raises(ValueError, match="no round"):
        best_round([{"round": 1, "ade": None}])
    with pytest.raises(ValueError, match="select_best needs"):
        run_inprocess_federation("lstm-ed", HPARAMS, _clients(), build_strategy("fedavg", _settings(0.0)),
                                 InProcessPlan(rounds=1, eval_every=0, select_best=True))
