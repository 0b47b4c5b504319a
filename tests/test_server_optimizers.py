"""Server optimisers (FedAdam, FedYogi, FedAdagrad, FedAvgM): hand computations, state across a restart."""

from __future__ import annotations

import inspect
import math
import typing
from pathlib import Path

import pytest
import torch

from fedvru.common.cli import build_parser
from fedvru.common.config import ConfigError, config_from_args
from fedvru.common.data.datasets import GivenWindows
from fedvru.server.config import ServerConfig
from fedvru.server.devcerts import DevPki
from fedvru.server.memory_fleet import VirtualVehicle, run_in_memory
from fedvru.server.simulation import plan_from_args, server_command, server_settings
from fedvru.server.server_optimizers import FedAdagrad, FedAdam, FedYogi, ServerSGD, build_server_optimizer
from fedvru.server.store import StateStore
from fedvru.server.strategy import ClientFitSettings, build_strategy
from conftest import walker_windows

SETTINGS = ClientFitSettings(
    proximal_mu=0.0, local_epochs=1, batch_size=8, learning_rate=1e-3, update_encoding="raw", topk_fraction=0.01,
    update_kind="delta",
)
STRATEGY_NAMES = typing.get_args(typing.get_type_hints(ServerConfig)["strategy"])
OPTIMIZER_NAMES = typing.get_args(typing.get_type_hints(ServerConfig)["server_optimizer"])
ETA, BETA1, BETA2, TAU = 0.5, 0.9, 0.99, 0.1
X0, DELTAS = 1.0, (0.2, -0.1)


def _scalar(value: float) -> dict[str, torch.Tensor]:
    return {"w": torch.tensor([value], dtype=torch.float64)}


def _run(optimizer, steps: tuple[float, ...] = DELTAS) -> float:
    x = _scalar(X0)
    for delta in steps:
        x = optimizer.step(x, _scalar(delta))
    return float(x["w"])


def _adaptive_by_hand(second_moment) -> float:
    """Reddi et al.'s Algorithm 2 with m₋₁ = 0, v₋₁ = τ², in Python floats."""
    x, m, v = X0, 0.0, TAU**2
    for delta in DELTAS:
        m = BETA1 * m + (1 - BETA1) * delta
        v = second_moment(v, delta * delta)
        x = x + ETA * m / (math.sqrt(v) + TAU)
    return x


def test_fedadam_fedyogi_fedadagrad_against_hand_computations() -> None:
    adam = _adaptive_by_hand(lambda v, g2: BETA2 * v + (1 - BETA2) * g2)
    yogi = _adaptive_by_hand(lambda v, g2: v - (1 - BETA2) * g2 * math.copysign(1.0, v - g2))
    adagrad = _adaptive_by_hand(lambda v, g2: v + g2)
    # first step by hand: m = 0.02; Adam v = 0.99·0.01 + 0.01·0.04 = 0.0103, x = 1 + 0.5·0.02 / (√0.0103 + 0.1)
    assert _run(FedAdam(ETA, BETA1, BETA2, TAU), DELTAS[:1]) == pytest.approx(1 + 0.5 * 0.02 / (math.sqrt(0.0103) + 0.1), rel=1e-12)
    # Yogi's first step: v₀ = τ² = 0.01 < Δ² = 0.04, so v grows by (1 − β₂)Δ²: 0.0104, as Adam's 0.0103 nearly does
    assert _run(FedYogi(ETA, BETA1, BETA2, TAU), DELTAS[:1]) == pytest.approx(1 + 0.5 * 0.02 / (math.sqrt(0.0104) + 0.1), rel=1e-12)
    assert _run(FedAdam(ETA, BETA1, BETA2, TAU)) == pytest.approx(adam, rel=1e-12)
    assert _run(FedYogi(ETA, BETA1, BETA2, TAU)) == pytest.approx(yogi, rel=1e-12)
    assert _run(FedAdagrad(ETA, BETA1, BETA2, TAU)) == pytest.approx(adagrad, rel=1e-12)
    assert len({adam, yogi, adagrad}) == 3  # the three rules differ on these numbers


def test_sgd_is_the_plain_and_the_momentum_step() -> None:
    assert _run(ServerSGD(ETA, 0.0)) == X0 + ETA * (0.2 - 0.1)
    # v1 = 0.2, v2 = 0.9·0.2 − 0.1 = 0.08: x = 1 + 0.5·0.2 + 0.5·0.08
    assert _run(ServerSGD(ETA, 0.9)) == pytest.approx(1 + 0.5 * 0.2 + 0.5 * 0.08, rel=1e-15)


def test_the_new_model_keeps_the_models_dtypes() -> None:
    global_state = {"w": torch.ones(3, dtype=torch.float16), "b": torch.zeros(2)}
    mean = {name: torch.full(t.shape, 0.5, dtype=torch.float32) for name, t in global_state.items()}
    for name in OPTIMIZER_NAMES:
        optimizer = build_server_optimizer(name, learning_rate=0.1, momentum=0.0, beta1=BETA1, beta2=BETA2, tau=TAU)
        new = optimizer.step(global_state, {n: t.clone() for n, t in mean.items()})
        assert {n: t.dtype for n, t in new.items()} == {"w": torch.float16, "b": torch.float32}, name


@pytest.mark.parametrize("name", ["adam", "yogi", "adagrad", "sgd"])
def test_optimizer_state_round_trips_and_continues_identically(name: str) -> None:
    kwargs = dict(learning_rate=0.3, momentum=0.5 if name == "sgd" else 0.0, beta1=BETA1, beta2=BETA2, tau=TAU)
    first = build_server_optimizer(name, **kwargs)
    x = _scalar(X0)
    for delta in DELTAS:
        x = first.step(x, _scalar(delta))
    restored = build_server_optimizer(name, **kwargs)
    restored.load_state_dict(first.state_dict())
    assert torch.equal(restored.step(x, _scalar(0.05))["w"], first.step(x, _scalar(0.05))["w"])
    fresh = build_server_optimizer(name, **kwargs)
    assert not torch.equal(fresh.step(x, _scalar(0.05))["w"], first.step(x, _scalar(0.05))["w"])  # the state matters


def test_another_optimizers_state_is_refused_with_the_setting_named() -> None:
    adam = FedAdam(ETA, BETA1, BETA2, TAU)
    adam.step(_scalar(X0), _scalar(0.1))
    with pytest.raises(ConfigError, match="server_optimizer"):
        ServerSGD(ETA, 0.9).load_state_dict(adam.state_dict())
    with pytest.raises(ConfigError, match="server_optimizer"):
        FedYogi(ETA, BETA1, BETA2, TAU).load_state_dict({"w": torch.zeros(1)})  # an sgd momentum buffer


@pytest.mark.parametrize(
    ("overrides", "field"),
    [
        ({"server_optimizer": "adam", "server_momentum": 0.9}, "server_momentum"),
        ({"server_beta1": 1.0}, "server_beta1"),
        ({"server_beta2": -0.1}, "server_beta2"),
        ({"server_tau": 0.0}, "server_tau"),
        ({"server_tau": math.inf}, "server_tau"),
    ],
)
def test_out_of_range_optimizer_settings_are_refused(overrides: dict[str, object], field: str) -> None:
    with pytest.raises(ConfigError, match=field):
        ServerConfig(insecure=True, **overrides)
    with pytest.raises(ValueError, match=field):
        build_strategy("fedavg", SETTINGS, **{"server_optimizer": "adam", **overrides})


def test_build_strategy_defaults_agree_with_server_config() -> None:
    defaults = inspect.signature(build_strategy).parameters
    for setting in ("server_optimizer", "server_beta1", "server_beta2", "server_tau", "server_learning_rate", "server_momentum"):
        assert defaults[setting].default == ServerConfig.__dataclass_fields__[setting].default, setting


def _fed(strategy, state: dict[str, torch.Tensor], scale: float):
    aggregator = strategy.aggregator(state)
    for index in range(5):  # Krum's f = 1 needs 2f + 3 updates
        delta = {name: torch.full(t.shape, scale * (1 + index / 10)) for name, t in state.items()}
        aggregator.add(delta, num_examples=10 + index, local_steps=3 + index)
    return aggregator


@pytest.mark.parametrize("optimizer", OPTIMIZER_NAMES)
@pytest.mark.parametrize("rule", STRATEGY_NAMES)
def test_every_aggregation_rule_composes_with_every_optimizer(rule: str, optimizer: str) -> None:
    strategy = build_strategy(rule, SETTINGS, 0.01, server_optimizer=optimizer)
    direct = build_server_optimizer(optimizer, learning_rate=0.01, momentum=0.0, beta1=0.9, beta2=0.99, tau=1e-3)
    state = {"w": torch.zeros(2), "b": torch.zeros(1)}
    for scale in (0.1, -0.05):
        expected = direct.step(state, _fed(strategy, state, scale).result())
        state = strategy.aggregate_fit(state, _fed(strategy, state, scale))
        assert all(torch.equal(state[name], expected[name]) for name in state), (rule, optimizer)
    assert strategy.state_dict().keys() == direct.state_dict().keys()


# Over the round driver: a server restarted between rounds continues with the same m and v.

HPARAMS_JSON = '{"hidden_dim": 16, "embedding_dim": 8}'


def _vehicles() -> list[VirtualVehicle]:
    return [
        VirtualVehicle(
            f"vehicle-{i}",
            GivenWindows(f"walkers-{i}", tuple(walker_windows(12, seed=i)), tuple(walker_windows(4, seed=100 + i))),
            train_seed=i,
        )
        for i in range(3)
    ]


def _config(num_rounds: int) -> ServerConfig:
    return ServerConfig(
        insecure=True, metrics_port=0, num_rounds=num_rounds, model_hparams_json=HPARAMS_JSON, strategy="fedavg",
        learning_rate=5e-3, batch_size=8, min_available_clients=3, min_fit_clients=3, min_fit_results=3,
        min_evaluate_clients=3, round_timeout_s=600.0, eval_timeout_s=600.0, eval_every=0, seed=4,
        server_optimizer="adam", server_learning_rate=0.01,
    )


@pytest.mark.timeout(300)
def test_a_restarted_server_continues_with_the_same_moments(tmp_path: Path) -> None:
    vehicles = _vehicles()
    straight = run_in_memory(_config(4), vehicles, state_dir=tmp_path / "straight")
    run_in_memory(_config(2), vehicles, state_dir=tmp_path / "interrupted")
    store = StateStore(tmp_path / "interrupted" / "server")
    moments = store.strategy_state(store.latest_model().version)
    store.close()
    assert {name.split("/")[0] for name in moments} == {"m", "v"} and all(t.abs().sum() > 0 for t in moments.values())
    resumed = run_in_memory(_config(4), vehicles, state_dir=tmp_path / "interrupted")  # a new server on the same store
    assert resumed.final_model.version == straight.final_model.version == 4
    assert resumed.final_model.sha256 == straight.final_model.sha256


def test_simulate_hands_its_optimisation_flags_to_the_server_either_way(tmp_path: Path) -> None:
    argv = [
        "simulate", "--out", str(tmp_path), "--strategy", "fednova", "--server-optimizer", "yogi", "--server-learning-rate",
        "0.02", "--server-tau", "0.01", "--lr-schedule", "cosine", "--client-optimizer", "rmsprop",
        "--client-optimizer-state", "keep", "--no-topk-error-feedback",
    ]
    plan = plan_from_args(build_parser("simulate").parse_args(argv))
    pki = DevPki(tmp_path / "ca", tmp_path / "cert", tmp_path / "key", tmp_path / "tokens", ())
    command = server_command(plan, "127.0.0.1:50051", 0, pki)
    over_grpc = config_from_args(ServerConfig, build_parser("server").parse_args(["server", *command[3:]]), "server")
    in_memory = ServerConfig(**{**server_settings(plan), "insecure": True})
    for config in (over_grpc, in_memory):
        assert (config.strategy, config.server_optimizer, config.server_learning_rate, config.server_tau) == ("fednova", "yogi", 0.02, 0.01)
        assert (config.lr_schedule, config.client_optimizer, config.client_optimizer_state) == ("cosine", "rmsprop", "keep")
        assert config.topk_error_feedback is False and config.server_beta2 == 0.99
