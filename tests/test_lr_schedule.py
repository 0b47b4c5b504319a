"""The client learning rate over rounds, and the client settings the round config carries."""

from __future__ import annotations

import math

import pytest

from fedvru.common.config import ConfigError
from fedvru.proto import federation_pb2
from fedvru.server.app import fit_settings, lr_schedule
from fedvru.server.config import ServerConfig
from fedvru.server.messages import round_config_message
from fedvru.server.strategy import ClientFitSettings, LearningRateSchedule, build_strategy

SETTINGS = ClientFitSettings(
    proximal_mu=0.1, local_epochs=1, batch_size=8, learning_rate=1e-2, update_encoding="raw", topk_fraction=0.01,
    update_kind="delta",
)


def test_constant_keeps_the_rate_bit_for_bit() -> None:
    assert all(LearningRateSchedule().learning_rate(1e-3, r) == 1e-3 for r in range(1, 50))


def test_cosine_decays_from_the_rate_to_its_minimum_fraction_over_the_rounds() -> None:
    schedule = LearningRateSchedule("cosine", num_rounds=5, min_fraction=0.1)
    # fraction 0.1 + 0.9·(1 + cos(π·(r − 1)/4))/2: 1, 0.1 + 0.9·(1 + √½)/2 = 0.868198, 0.55, 0.231802, 0.1
    expected = [1e-2, 1e-2 * (0.1 + 0.45 * (1 + math.sqrt(0.5))), 5.5e-3, 1e-2 * (0.1 + 0.45 * (1 - math.sqrt(0.5))), 1e-3]
    assert [schedule.learning_rate(1e-2, r) for r in range(1, 6)] == pytest.approx(expected, rel=1e-12)
    assert schedule.learning_rate(1e-2, 2) == pytest.approx(8.681980515339464e-3, rel=1e-12)
    assert schedule.learning_rate(1e-2, 9) == pytest.approx(1e-3, rel=1e-12)  # past the last round: the minimum
    assert LearningRateSchedule("cosine", num_rounds=1).learning_rate(1e-2, 1) == 1e-2


def test_step_multiplies_by_gamma_every_step_rounds() -> None:
    schedule = LearningRateSchedule("step", step_rounds=3, step_gamma=0.5)
    assert [schedule.learning_rate(8e-3, r) for r in range(1, 9)] == [8e-3] * 3 + [4e-3] * 3 + [2e-3] * 2


def test_configure_fit_sends_the_rounds_rate_and_leaves_the_settings_alone() -> None:
    schedule = LearningRateSchedule("cosine", num_rounds=5, min_fraction=0.1)
    fedprox = build_strategy("fedprox", SETTINGS, lr_schedule=schedule)
    assert fedprox.configure_fit(3).learning_rate == pytest.approx(5.5e-3, rel=1e-12)
    assert fedprox.configure_fit(3).proximal_mu == 0.1
    assert build_strategy("krum", SETTINGS, lr_schedule=schedule).configure_fit(5).learning_rate == pytest.approx(1e-3)
    assert SETTINGS.learning_rate == 1e-2
    assert round_config_message(fedprox.configure_fit(5)).learning_rate == pytest.approx(1e-3, rel=1e-12)


def test_the_round_config_carries_the_client_optimizer_and_its_state_policy() -> None:
    config = ServerConfig(insecure=True, client_optimizer="rmsprop", client_optimizer_state="keep", update_encoding="topk")
    message = round_config_message(build_strategy("fedavg", fit_settings(config), lr_schedule=lr_schedule(config)).configure_fit(1))
    assert message.client_optimizer == federation_pb2.CLIENT_OPTIMIZER_RMSPROP
    assert message.keep_client_optimizer_state and message.topk_error_feedback
    default = round_config_message(fit_settings(ServerConfig(insecure=True)))
    assert default.client_optimizer == federation_pb2.CLIENT_OPTIMIZER_ADAM and not default.keep_client_optimizer_state


@pytest.mark.parametrize(
    ("overrides", "field"),
    [
        ({"lr_schedule": "cosine", "num_rounds": 0}, "num_rounds"),
        ({"lr_min_fraction": 0.0}, "lr_min_fraction"),
        ({"lr_min_fraction": 1.5}, "lr_min_fraction"),
        ({"lr_step_rounds": 0}, "lr_step_rounds"),
        ({"lr_step_gamma": 0.0}, "lr_step_gamma"),
        ({"lr_step_gamma": 2.0}, "lr_step_gamma"),
    ],
)
def test_out_of_range_schedule_settings_are_refused(overrides: dict[str, object], field: str) -> None:
    with pytest.raises(ConfigError, match=field):
        ServerConfig(insecure=True, **overrides)
