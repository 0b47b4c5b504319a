"""Aggregation and sampling: pure functions, checked against hand computations."""

from __future__ import annotations

import pytest
import torch

from fedvru.server.selection import sample_clients, target_count
from fedvru.server.strategy import ClientFitSettings, WeightedMean, FedAvg, FedProx, build_strategy

SETTINGS = ClientFitSettings(
    proximal_mu=0.1, local_epochs=1, batch_size=8, learning_rate=1e-3, update_encoding="raw", topk_fraction=0.01,
    update_kind="delta",
)


def _state(*values: float) -> dict[str, torch.Tensor]:
    return {"w": torch.tensor(list(values), dtype=torch.float32), "b": torch.tensor([values[0] * 2.0])}


def test_weighted_mean_of_deltas_equals_hand_computation() -> None:
    global_state = _state(1.0, 2.0)
    accumulator = WeightedMean(global_state)
    accumulator.add(_state(1.0, 0.0), num_examples=30)
    accumulator.add(_state(-1.0, 4.0), num_examples=10)
    new = FedAvg(SETTINGS).aggregate_fit(global_state, accumulator)
    # (30·1 + 10·−1)/40 = 0.5 ; (30·0 + 10·4)/40 = 1.0 ; b: (30·2 + 10·−2)/40 = 1.0
    assert torch.allclose(new["w"], torch.tensor([1.5, 3.0]))
    assert torch.allclose(new["b"], torch.tensor([3.0]))
    assert new["w"].dtype == torch.float32
    assert accumulator.total_examples == 40 and accumulator.num_updates == 2


def test_server_learning_rate_scales_the_mean_delta() -> None:
    global_state = _state(0.0, 0.0)
    accumulator = WeightedMean(global_state)
    accumulator.add(_state(2.0, -4.0), num_examples=5)
    new = FedAvg(SETTINGS, server_learning_rate=0.5).aggregate_fit(global_state, accumulator)
    assert torch.allclose(new["w"], torch.tensor([1.0, -2.0]))


def test_server_momentum_accumulates_and_round_trips_through_state() -> None:
    strategy = FedAvg(SETTINGS, server_momentum=0.5)
    state = _state(0.0, 0.0)
    for _ in range(2):
        accumulator = WeightedMean(state)
        accumulator.add(_state(1.0, 1.0), num_examples=1)
        state = strategy.aggregate_fit(state, accumulator)
    # v1 = 1, v2 = 0.5·1 + 1 = 1.5 -> w = 2.5
    assert torch.allclose(state["w"], torch.tensor([2.5, 2.5]))
    restored = FedAvg(SETTINGS, server_momentum=0.5)
    restored.load_state_dict(strategy.state_dict())
    accumulator = WeightedMean(state)
    accumulator.add(_state(0.0, 0.0), num_examples=1)
    assert torch.allclose(restored.aggregate_fit(state, accumulator)["w"], strategy.aggregate_fit(state, accumulator)["w"])


def test_fedprox_aggregates_like_fedavg_and_only_sends_mu() -> None:
    global_state = _state(1.0, -1.0)
    accumulator = WeightedMean(global_state)
    accumulator.add(_state(0.3, 0.7), num_examples=7)
    accumulator.add(_state(-0.1, 0.2), num_examples=3)
    fedavg = FedAvg(SETTINGS).aggregate_fit(global_state, accumulator)
    fedprox = FedProx(SETTINGS).aggregate_fit(global_state, accumulator)
    assert all(torch.equal(fedavg[name], fedprox[name]) for name in fedavg)
    assert FedProx(SETTINGS).configure_fit(1).proximal_mu == 0.1
    assert FedAvg(SETTINGS).configure_fit(1).proximal_mu == 0.0
    assert SETTINGS.proximal_mu == 0.1  # the caller's settings are not mutated


def test_accumulator_refuses_bad_input() -> None:
    accumulator = WeightedMean(_state(0.0, 0.0))
    with pytest.raises(ValueError, match="positive"):
        accumulator.add(_state(1.0, 1.0), num_examples=0)
    with pytest.raises(ValueError, match="do not match"):
        accumulator.add({"w": torch.zeros(2)}, num_examples=1)
    with pytest.raises(ValueError, match="no update"):
        accumulator.result()
    with pytest.raises(ValueError, match="unknown strategy"):
        build_strategy("scaffold", SETTINGS)


@pytest.mark.parametrize(
    ("available", "fraction", "minimum", "expected"),
    [(10, 0.3, 2, 3), (10, 0.05, 2, 2), (10, 1.0, 2, 10), (3, 0.5, 5, 3), (7, 0.5, 1, 4)],
)
def test_target_count_is_max_of_minimum_and_fraction(available: int, fraction: float, minimum: int, expected: int) -> None:
    assert target_count(available, fraction, minimum) == expected


def test_sampling_is_seeded_and_honours_fraction_minimum_and_over_selection() -> None:
    ids = [f"vehicle-{i}" for i in range(20)]
    kwargs = dict(fraction=0.25, minimum=2, over_selection=1.0, seed=7, round_number=3, attempt=1, phase="fit")
    first = sample_clients(ids, **kwargs)
    assert len(first.client_ids) == 5 and first.results_wanted == 5
    assert sample_clients(list(reversed(ids)), **kwargs) == first  # order of arrival does not matter
    assert sample_clients(ids, **{**kwargs, "seed": 8}) != first
    assert sample_clients(ids, **{**kwargs, "round_number": 4}) != first
    over = sample_clients(ids, **{**kwargs, "over_selection": 1.3})
    assert len(over.client_ids) == 7 and over.results_wanted == 5
    draws = {sample_clients(ids, **{**kwargs, "round_number": r}).client_ids for r in range(50)}
    assert len(draws) > 40  # different rounds draw different subsets
    counts = {cid: sum(cid in d for d in draws) for cid in ids}
    assert min(counts.values()) > 0  # everyone gets picked at some point


def test_the_round_config_carries_fedprox_s_proximal_mode_and_the_dense_top_k_limit() -> None:
    from dataclasses import replace

    from fedvru.server.messages import round_config_message

    settings = replace(SETTINGS, proximal_mode="decoupled", topk_dense_max_values=640)
    message = round_config_message(FedProx(settings).configure_fit(1))
    assert message.proximal_decoupled and message.proximal_mu == 0.1 and message.topk_dense_max_values == 640
    assert not round_config_message(FedProx(SETTINGS).configure_fit(1)).proximal_decoupled
