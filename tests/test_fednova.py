"""FedNova (Wang et al., NeurIPS 2020): the step-normalised mean by hand, its FedAvg limit, and the local_steps bound."""

from __future__ import annotations

import grpc
import pytest
import torch

from fedvru.server.errors import RequestRejected
from fedvru.server.strategy import ClientFitSettings, NormalisedMean, WeightedMean, build_strategy
from fedvru.server.validation import check_local_steps

SETTINGS = ClientFitSettings(
    proximal_mu=0.1, local_epochs=1, batch_size=8, learning_rate=1e-3, update_encoding="raw", topk_fraction=0.01,
    update_kind="delta",
)
REFERENCE = {"w": torch.zeros(2), "b": torch.zeros(1)}


def _delta(w0: float, w1: float, b: float) -> dict[str, torch.Tensor]:
    return {"w": torch.tensor([w0, w1]), "b": torch.tensor([b])}


def test_normalised_mean_against_a_hand_computation() -> None:
    fednova = NormalisedMean(REFERENCE)
    fednova.add(_delta(2.0, 4.0, 6.0), num_examples=30, local_steps=2)
    fednova.add(_delta(-4.0, 8.0, 0.0), num_examples=10, local_steps=4)
    # p = (0.75, 0.25); d₁ = Δ₁/2 = (1, 2, 3), d₂ = Δ₂/4 = (−1, 2, 0); Σ pᵢdᵢ = (0.5, 2, 2.25)
    # τ_eff = 0.75·2 + 0.25·4 = 2.5 → (1.25, 5, 5.625); FedAvg's Σ pᵢΔᵢ would be (0.5, 5, 4.5)
    result = fednova.result()
    assert torch.allclose(result["w"], torch.tensor([1.25, 5.0])) and torch.allclose(result["b"], torch.tensor([5.625]))
    fedavg = WeightedMean(REFERENCE)
    fedavg.add(_delta(2.0, 4.0, 6.0), num_examples=30)
    fedavg.add(_delta(-4.0, 8.0, 0.0), num_examples=10)
    assert torch.allclose(fedavg.result()["w"], torch.tensor([0.5, 5.0]))


@pytest.mark.parametrize("steps", [1, 3, 7])
def test_with_equal_local_steps_fednova_is_fedavg(steps: int) -> None:
    generator = torch.Generator().manual_seed(0)
    deltas = [{name: torch.randn(t.shape, generator=generator) for name, t in REFERENCE.items()} for _ in range(4)]
    fednova, fedavg = NormalisedMean(REFERENCE), WeightedMean(REFERENCE)
    for index, delta in enumerate(deltas):
        fednova.add(delta, num_examples=5 + 7 * index, local_steps=steps)
        fedavg.add(delta, num_examples=5 + 7 * index)
    nova, avg = fednova.result(), fedavg.result()
    if steps == 1:
        assert all(torch.equal(nova[name], avg[name]) for name in avg)  # n/1 = n: the same sums, bit for bit
    assert all(torch.allclose(nova[name], avg[name], rtol=1e-6, atol=1e-7) for name in avg)


def test_fednova_strategy_tells_clients_fedavgs_settings_and_is_order_independent() -> None:
    strategy = build_strategy("fednova", SETTINGS)
    assert strategy.configure_fit(1).proximal_mu == 0.0
    updates = [(_delta(1.0, -2.0, 0.5), 10, 3), (_delta(0.2, 0.4, -1.0), 40, 12), (_delta(-3.0, 1.0, 2.0), 5, 1)]
    forward, backward = strategy.aggregator(REFERENCE), strategy.aggregator(REFERENCE)
    for delta, examples, steps in updates:
        forward.add(delta, examples, steps)
    for delta, examples, steps in reversed(updates):
        backward.add(delta, examples, steps)
    assert all(torch.allclose(a, b) for a, b in zip(forward.result().values(), backward.result().values()))


def test_fednova_refuses_an_update_without_local_steps() -> None:
    with pytest.raises(ValueError, match="local_steps"):
        NormalisedMean(REFERENCE).add(_delta(1.0, 1.0, 1.0), num_examples=3)


@pytest.mark.parametrize(("steps", "accepted"), [(0, False), (-2, False), (1, True), (26, True), (27, False), (10**9, False)])
def test_local_steps_are_bounded_by_the_rounds_settings(steps: int, accepted: bool) -> None:
    # 2 epochs over at most 100 windows (a window holds at least one of the 100 agents) in batches of 8: 2·13 = 26 steps
    if accepted:
        check_local_steps(steps, num_examples=100, local_epochs=2, batch_size=8)
        return
    with pytest.raises(RequestRejected, match=rf"local_steps {steps} is outside 1\.\.26") as refused:
        check_local_steps(steps, num_examples=100, local_epochs=2, batch_size=8)
    assert refused.value.reason == "bad_local_steps"


def test_a_fednova_server_refuses_impossible_step_counts_and_normalises_the_rest(make_server, raw_client) -> None:
    server = make_server(strategy="fednova", min_available_clients=2, min_fit_clients=2, min_fit_results=2, batch_size=4)
    first, second = raw_client(server.port), raw_client(server.port)
    first.register(num_train=100)
    second.register(num_train=100)
    first_task, second_task = first.pull_task(), second.pull_task()
    model = first.download(first_task.model_version)
    ones = {name: torch.full_like(t, 0.01) for name, t in model.items()}
    for steps in (0, 4):  # 12 examples in batches of 4 allow 3 steps
        with pytest.raises(grpc.RpcError) as refused:
            first.upload_delta(first_task, ones, num_examples=12, local_steps=steps)
        assert refused.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "local_steps" in refused.value.details()
    first.upload_delta(first_task, ones, num_examples=12, local_steps=3)
    second.upload_delta(second_task, {name: 2 * t for name, t in ones.items()}, num_examples=4, local_steps=1)
    # p = (0.75, 0.25), d = (0.01/3, 0.02), τ_eff = 0.75·3 + 0.25·1 = 2.5 → 2.5·(0.0025 + 0.005) = 0.01875
    version = next(r.task.model_version for r in iter(first.pull, None) if r.HasField("task"))  # the next round's model
    new = first.download(version)
    for name, tensor in model.items():
        assert torch.allclose(new[name] - tensor, torch.full_like(tensor, 0.01875), atol=1e-6), name
