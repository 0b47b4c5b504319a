"""Robust aggregation rules: hand computations, one hostile update, and a round over real gRPC."""

from __future__ import annotations

import argparse
import inspect
import logging
import time
import typing
from pathlib import Path

import pytest
import torch

from fedvru.common.cli import build_parser
from fedvru.common.config import ConfigError, config_from_args
from fedvru.server.config import ServerConfig
from fedvru.server.devcerts import DevPki
from fedvru.server.robust import ROBUST_RULES, CoordinateMedian, CoordinateTrimmedMean, KrumSelection
from fedvru.server.simulation import add_arguments, plan_from_args, server_command
from fedvru.server.strategy import STRATEGIES, AggregationError, Aggregator, ClientFitSettings, FedAvg, State, build_strategy
from conftest import metric

SETTINGS = ClientFitSettings(
    proximal_mu=0.1, local_epochs=1, batch_size=8, learning_rate=1e-3, update_encoding="raw", topk_fraction=0.01,
    update_kind="delta",
)
STRATEGY_NAMES = typing.get_args(typing.get_type_hints(ServerConfig)["strategy"])
REFERENCE = {"w": torch.zeros(2), "b": torch.zeros(1)}


def _delta(w0: float, w1: float, b: float) -> State:
    return {"w": torch.tensor([w0, w1], dtype=torch.float32), "b": torch.tensor([b], dtype=torch.float32)}


def _fed(aggregator: Aggregator, deltas: list[State]) -> Aggregator:
    for delta in deltas:
        aggregator.add(delta, num_examples=10)
    return aggregator


def _aggregate(aggregator: Aggregator, *deltas: State) -> State:
    return _fed(aggregator, list(deltas)).result()


def _assert_state(actual: State, expected: State) -> None:
    for name, tensor in expected.items():
        assert torch.allclose(actual[name], tensor, atol=1e-6), (name, actual[name], tensor)


def test_median_of_odd_and_even_counts_with_ties() -> None:
    # odd K = 3: w0 {3, 1, 2} -> 2; w1 {-1, 5, 0} -> 0; b {7, 7, -4} -> 7 (a tie at the median)
    odd = _aggregate(CoordinateMedian(REFERENCE), _delta(3, -1, 7), _delta(1, 5, 7), _delta(2, 0, -4))
    _assert_state(odd, _delta(2, 0, 7))
    # even K = 4, the mean of the two middle values: w0 {4, 1, 3, 2} -> 2.5; w1 {0, 0, 0, 9} -> 0; b {1, 2, 2, 10} -> 2
    even = _aggregate(
        CoordinateMedian(REFERENCE), _delta(4, 0, 1), _delta(1, 0, 2), _delta(3, 0, 2), _delta(2, 9, 10)
    )
    _assert_state(even, _delta(2.5, 0, 2))
    _assert_state(_aggregate(CoordinateMedian(REFERENCE), _delta(1, 2, 3)), _delta(1, 2, 3))


def test_median_ignores_the_example_counts() -> None:
    median = CoordinateMedian(REFERENCE)
    median.add(_delta(1, 1, 1), num_examples=1)
    median.add(_delta(2, 2, 2), num_examples=1)
    median.add(_delta(9, 9, 9), num_examples=1_000_000)  # a weighted median would be 9
    _assert_state(median.result(), _delta(2, 2, 2))
    assert median.total_examples == 1_000_002  # still counted, for the round's statistics


def test_trimmed_mean_rounds_beta_k_up_and_stops_at_the_median() -> None:
    squares = [float(i * i) for i in range(1, 11)]  # 1, 4, …, 100: dropping one more or less changes the mean
    # β = 0.15, K = 10: β·K = 1.5 -> 2 per end; {9, 16, 25, 36, 49, 64} -> 199/6 (rounding down would keep 4 … 81)
    trimmed = _aggregate(CoordinateTrimmedMean(REFERENCE, 0.15), *[_delta(s, -s, 0) for s in squares])
    _assert_state(trimmed, _delta(199 / 6, -199 / 6, 0))
    # β = 0.28, K = 25: 0.28·25 is 7.000000000000001 in floats, and trims 7, not 8: {8², …, 18²} -> 1969/11 = 179
    more_squares = [_delta(i * i, 0, 0) for i in range(25, 0, -1)]
    _assert_state(_aggregate(CoordinateTrimmedMean(REFERENCE, 0.28), *more_squares), _delta(179, 0, 0))
    # β = 0.4, K = 4: ⌈1.6⌉ = 2 per end would leave nothing; capped at 1, it is the median
    four = [_delta(4, 0, 1), _delta(1, 0, 2), _delta(3, 0, 2), _delta(2, 9, 10)]
    _assert_state(_aggregate(CoordinateTrimmedMean(REFERENCE, 0.4), *four), _aggregate(CoordinateMedian(REFERENCE), *four))
    # β = 0: the unweighted mean, whatever the counts
    plain = CoordinateTrimmedMean(REFERENCE, 0.0)
    plain.add(_delta(1, 0, 0), num_examples=1)
    plain.add(_delta(3, 0, 0), num_examples=99)
    _assert_state(plain.result(), _delta(2, 0, 0))
    _assert_state(_aggregate(CoordinateTrimmedMean(REFERENCE, 0.1), _delta(5, 6, 7)), _delta(5, 6, 7))


# Five points (w0, b) with w1 = 0; squared distances: AB 1, AC 4, AD 2, AE 200, BC 5, BD 1, BE 181,
# CD 2, CE 164, DE 162. f = 1: each score sums the K − f − 2 = 2 nearest: A 3, B 2, C 6, D 3, E 326.
KRUM_POINTS = {"A": _delta(0, 0, 0), "B": _delta(1, 0, 0), "C": _delta(0, 0, 2), "D": _delta(1, 0, 1), "E": _delta(10, 0, 10)}


@pytest.mark.parametrize(
    ("order", "select", "expected"),
    [
        ("ABCDE", 1, _delta(1, 0, 0)),  # Krum: B
        ("ABCDE", 2, _delta(0.5, 0, 0)),  # B, then A and D tie at 3: the earlier arrival, A
        ("DBCAE", 2, _delta(1, 0, 0.5)),  # the same tie with D arriving before A: B and D
        ("ABCDE", 3, _delta(2 / 3, 0, 1 / 3)),  # B, A, D
        ("EDCBA", 4, _delta(0.5, 0, 0.75)),  # all but E: A, B, C, D
    ],
)
def test_krum_and_multi_krum_against_hand_scores(order: str, select: int, expected: State) -> None:
    krum = KrumSelection(REFERENCE, byzantine=1, select=select)
    _assert_state(_aggregate(krum, *[KRUM_POINTS[point] for point in order]), expected)


def test_krum_with_too_few_updates_raises_aggregation_error() -> None:
    with pytest.raises(AggregationError, match=r"f=1 hostile and m=1 selected needs at least 5 updates .*got 4"):
        _aggregate(KrumSelection(REFERENCE, byzantine=1, select=1), *[KRUM_POINTS[p] for p in "ABCD"])
    with pytest.raises(AggregationError, match="at least 6 updates"):  # f + m = 6 > 2f + 3 = 5
        _aggregate(KrumSelection(REFERENCE, byzantine=1, select=5), *KRUM_POINTS.values())
    strategy = build_strategy("krum", SETTINGS)
    aggregator = strategy.aggregator(REFERENCE)
    aggregator.add(_delta(1, 1, 1), 10)
    with pytest.raises(AggregationError, match="at least 5"):  # through the server step, as the service calls it
        strategy.aggregate_fit(REFERENCE, aggregator)


def test_stored_deltas_refuse_a_wrong_shape_at_add() -> None:
    with pytest.raises(ValueError, match=r"delta tensor w has shape \(3,\), the model's is \(2,\)"):
        CoordinateMedian(REFERENCE).add({"w": torch.zeros(3), "b": torch.zeros(1)}, 1)


def _honest_and_hostile() -> tuple[list[State], State]:
    generator = torch.Generator().manual_seed(0)
    honest = [{name: 0.01 + 0.002 * torch.randn(t.shape, generator=generator) for name, t in REFERENCE.items()} for _ in range(4)]
    return honest, {name: 1e6 * tensor for name, tensor in honest[0].items()}


@pytest.mark.parametrize(
    ("name", "robust_settings"),
    [("median", {}), ("trimmed-mean", {"trim_fraction": 0.1}), ("krum", {}), ("krum", {"krum_select": 3})],
)
def test_one_hostile_update_moves_a_robust_rule_within_the_honest_range(name: str, robust_settings: dict[str, float]) -> None:
    honest, hostile = _honest_and_hostile()
    for strategy in (build_strategy(name, SETTINGS, **robust_settings), FedAvg(SETTINGS)):
        aggregator = strategy.aggregator(REFERENCE)
        for delta in honest:
            aggregator.add(delta, num_examples=10)
        aggregator.add(hostile, num_examples=1000)  # and claims a hundred times the examples
        new = strategy.aggregate_fit(REFERENCE, aggregator)
        for tensor_name, value in new.items():
            stacked = torch.stack([delta[tensor_name] for delta in honest])
            within = bool(((value >= stacked.min(0).values - 1e-7) & (value <= stacked.max(0).values + 1e-7)).all())
            assert within == (strategy.name == name), (strategy.name, tensor_name, value)


@pytest.mark.parametrize("name", sorted(ROBUST_RULES))
def test_order_of_arrival_does_not_change_the_aggregate(name: str) -> None:
    # a restarted server replays the journal, so add order must not matter (Krum: no tied scores here)
    honest, hostile = _honest_and_hostile()
    deltas = [*honest, hostile]
    strategy = build_strategy(name, SETTINGS, trim_fraction=0.2)
    forward = _aggregate(strategy.aggregator(REFERENCE), *deltas)
    _assert_state(_aggregate(strategy.aggregator(REFERENCE), *reversed(deltas)), forward)


@pytest.mark.parametrize("name", sorted(ROBUST_RULES))
def test_server_momentum_and_learning_rate_round_trip_through_strategy_state(name: str) -> None:
    honest, hostile = _honest_and_hostile()
    strategy = build_strategy(name, SETTINGS, 0.5, 0.9)
    state = REFERENCE
    for _ in range(2):
        state = strategy.aggregate_fit(state, _fed(strategy.aggregator(state), [*honest, hostile]))
    expected_step = _aggregate(strategy.aggregator(REFERENCE), *honest, hostile)
    # v1 = a, v2 = 0.9·a + a; w2 = 0.5·(v1 + v2) = 0.5 · 2.9 · a
    _assert_state(state, {n: 0.5 * 2.9 * t for n, t in expected_step.items()})
    restored = build_strategy(name, SETTINGS, 0.5, 0.9)
    restored.load_state_dict(strategy.state_dict())
    _assert_state(
        restored.aggregate_fit(state, _fed(restored.aggregator(state), honest[:1] * 5)),
        strategy.aggregate_fit(state, _fed(strategy.aggregator(state), honest[:1] * 5)),
    )


@pytest.mark.parametrize("name", STRATEGY_NAMES)
def test_build_strategy_builds_every_configurable_name(name: str) -> None:
    strategy = build_strategy(name, SETTINGS, 0.5, 0.2, 3, trim_fraction=0.2, krum_byzantine=2, krum_select=3)
    assert strategy.name == name
    assert (strategy.server_learning_rate, strategy.server_momentum, strategy.eval_every) == (0.5, 0.2, 3)
    if name in ROBUST_RULES:
        assert strategy.configure_fit(1).proximal_mu == 0.0  # FedAvg's client settings
        assert (strategy.robust.trim_fraction, strategy.robust.krum_byzantine, strategy.robust.krum_select) == (0.2, 2, 3)
    assert set(STRATEGY_NAMES) == {*STRATEGIES, *ROBUST_RULES}


def test_settings_agree_between_config_build_strategy_and_simulate(tmp_path: Path) -> None:
    defaults = inspect.signature(build_strategy).parameters
    for setting in ("trim_fraction", "krum_byzantine", "krum_select"):
        assert defaults[setting].default == ServerConfig.__dataclass_fields__[setting].default
    simulate_parser = argparse.ArgumentParser()
    add_arguments(simulate_parser)
    (strategy_flag,) = [action for action in simulate_parser._actions if action.dest == "strategy"]
    assert tuple(strategy_flag.choices) == STRATEGY_NAMES
    argv = ["simulate", "--out", str(tmp_path), "--strategy", "krum", "--trim-fraction", "0.2", "--krum-byzantine", "2"]
    plan = plan_from_args(build_parser("simulate").parse_args([*argv, "--krum-select", "3"]))
    pki = DevPki(tmp_path / "ca", tmp_path / "cert", tmp_path / "key", tmp_path / "tokens", ())
    command = server_command(plan, "127.0.0.1:50051", 0, pki)
    assert command[1:3] == ["-m", "fedvru.server"]
    config = config_from_args(ServerConfig, build_parser("server").parse_args(["server", *command[3:]]), "server")
    assert (config.strategy, config.trim_fraction, config.krum_byzantine, config.krum_select) == ("krum", 0.2, 2, 3)


@pytest.mark.parametrize(
    "settings",
    [{"trim_fraction": 0.5}, {"trim_fraction": -0.1}, {"krum_byzantine": -1}, {"krum_select": 0}],
)
def test_out_of_range_rule_settings_are_refused(settings: dict[str, float]) -> None:
    with pytest.raises(ConfigError, match=next(iter(settings))):
        ServerConfig(insecure=True, **settings)
    with pytest.raises(ValueError, match=next(iter(settings))):
        build_strategy("median", SETTINGS, **settings)


# Over real gRPC. The per-update norm bound (max_update_l2_norm, 1000 by default) would refuse the
# hostile update on its own; it is lifted here so that the aggregation rule is the defence under test.
HOSTILE_VALUE = 1e4  # every value of the hostile delta: 1e6 × the honest ones' 0.01
HOSTILE_EXAMPLES = 1000  # registered and claimed, against the honest vehicles' 10
HONEST_EXAMPLES = 10


def _round_with_one_hostile_vehicle(make_server, raw_client, strategy: str, honest_values: list[float]):
    """Honest vehicles send a delta of ``value`` in every coordinate, the last vehicle the hostile one."""
    count = len(honest_values) + 1
    server = make_server(
        strategy=strategy, min_available_clients=count, min_fit_clients=count, min_fit_results=count,
        max_update_l2_norm=1e12, round_timeout_s=30.0,
    )
    vehicles = [raw_client(server.port) for _ in range(count)]
    sent = [(value, HONEST_EXAMPLES) for value in honest_values] + [(HOSTILE_VALUE, HOSTILE_EXAMPLES)]
    for vehicle, (_, examples) in zip(vehicles, sent):
        vehicle.register(num_train=examples)
    tasks = [vehicle.pull_task() for vehicle in vehicles]
    base = vehicles[0].download(tasks[0].model_version)
    for vehicle, task, (value, examples) in zip(vehicles, tasks, sent):
        delta = {name: torch.full_like(tensor, value) for name, tensor in base.items()}
        assert vehicle.upload_delta(task, delta, num_examples=examples).accepted
    return server, vehicles[0], base


def _wait_for(condition, timeout_s: float = 20.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        assert time.monotonic() < deadline, "condition not reached in time"
        time.sleep(0.05)


@pytest.mark.timeout(120)
@pytest.mark.parametrize(
    ("strategy", "honest_values", "expected_step"),
    [
        ("median", [0.010, 0.011, 0.013], 0.012),  # the mean of the middle two of {0.010, 0.011, 0.013, 1e4}
        ("trimmed-mean", [0.010, 0.011, 0.013], 0.012),  # default β = 0.1 of K = 4: ⌈0.4⌉ = 1 dropped per end
        ("krum", [0.010, 0.011, 0.013, 0.016], 0.011),  # default f = 1 needs K >= 5; 0.011's two nearest are closest
        ("fedavg", [0.010, 0.011, 0.013], (10 * 0.034 + 1000 * HOSTILE_VALUE) / 1030),  # the contrast: dragged away
    ],
)
def test_a_round_with_one_hostile_vehicle_commits_what_the_rule_says(
    make_server, raw_client, strategy: str, honest_values: list[float], expected_step: float
) -> None:
    server, vehicle, base = _round_with_one_hostile_vehicle(make_server, raw_client, strategy, honest_values)
    _wait_for(lambda: server.service.model_version == 1)
    new = vehicle.download(1)
    for name, tensor in base.items():
        assert torch.allclose(new[name], tensor + expected_step, rtol=1e-5, atol=1e-6), name


@pytest.mark.timeout(120)
def test_a_krum_round_with_too_few_updates_fails_and_is_retried(make_server, raw_client, caplog) -> None:
    caplog.set_level(logging.WARNING, logger="fedvru.server.service")
    server, vehicle, _ = _round_with_one_hostile_vehicle(make_server, raw_client, "krum", [0.010, 0.011, 0.013])
    _wait_for(lambda: metric(server, "fedvru_rounds_failed_total") == 1)
    assert "krum cannot aggregate 4 updates" in caplog.text and "needs at least 5 updates" in caplog.text
    assert server.service.model_version == 0
    retry = vehicle.pull_task()
    assert retry.round == 1 and retry.model_version == 0  # the round is asked for again, on the same model
