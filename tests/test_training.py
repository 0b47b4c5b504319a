"""FedProx local training, its time budget, and evaluation."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
import torch
from torch import nn

from fedvru.common.training.metrics import displacement_errors
from fedvru.common.models.registry import TrajectoryModel, build_model, collate_windows
from fedvru.common.training.local import (
    LocalTrainingConfig,
    evaluate,
    proximal_term,
    snapshot_parameters,
    train_local,
)
from conftest import walker_windows

WINDOWS = walker_windows(96, seed=0)


def fresh_model(seed: int = 0) -> TrajectoryModel:
    torch.manual_seed(seed)
    return build_model("lstm-ed")


def distance_to(model: nn.Module, params: dict[str, torch.Tensor]) -> float:
    return float(proximal_term(model, params).detach().sqrt())


def assert_same_weights(a: nn.Module, b: nn.Module) -> None:
    for (name, x), y in zip(a.state_dict().items(), b.state_dict().values(), strict=True):
        assert torch.equal(x, y), name


def test_proximal_term_is_the_squared_norm_over_trainable_params() -> None:
    model = nn.Linear(2, 1)
    with torch.no_grad():
        model.weight.copy_(torch.tensor([[1.0, 2.0]]))
        model.bias.fill_(3.0)
    frozen = nn.Parameter(torch.tensor([100.0]), requires_grad=False)
    model.register_parameter("frozen", frozen)
    global_params = {"weight": torch.tensor([[0.0, 0.0]]), "bias": torch.tensor([1.0])}
    # (1² + 2²) + 2² = 9; the un-squared norm would give 3.
    assert float(proximal_term(model, global_params).detach()) == pytest.approx(9.0)


def test_fedprox_gradient_is_mu_times_the_drift() -> None:
    model = fresh_model()
    global_params = {name: param + 0.1 * torch.randn_like(param) for name, param in snapshot_parameters(model).items()}
    mu = 0.25  # a power of two keeps the comparison exact
    (mu / 2 * proximal_term(model, global_params)).backward()
    for name, param in model.named_parameters():
        assert torch.equal(param.grad, mu * (param.detach() - global_params[name])), name


def test_proximal_term_sends_no_gradient_into_the_global_copy() -> None:
    model = nn.Linear(2, 1)
    global_params = {name: (param.detach() + 1).requires_grad_() for name, param in model.named_parameters()}
    proximal_term(model, global_params).backward()
    assert all(tensor.grad is None for tensor in global_params.values())
    assert all(param.grad is not None for param in model.parameters())


def test_snapshot_is_a_detached_copy() -> None:
    model = fresh_model()
    snapshot = snapshot_parameters(model)
    assert all(not tensor.requires_grad for tensor in snapshot.values())
    before = {name: tensor.clone() for name, tensor in snapshot.items()}
    optimizer = torch.optim.SGD(model.parameters(), lr=0.1)
    model.loss(collate_windows(WINDOWS[:8])).backward()
    optimizer.step()
    assert distance_to(model, snapshot) > 0
    assert all(torch.equal(snapshot[name], before[name]) for name in snapshot)


def _reference_training(model: TrajectoryModel, config: LocalTrainingConfig, optimizer: torch.optim.Optimizer,
                        before_step: object = None) -> None:
    """The loop train_local runs, with ``before_step(global_params)`` before each optimiser step."""
    global_params = snapshot_parameters(model)
    rng = np.random.default_rng(config.seed)
    for _ in range(config.epochs):
        order = rng.permutation(len(WINDOWS))
        for start in range(0, len(order), config.batch_size):
            optimizer.zero_grad()
            model.loss(collate_windows([WINDOWS[i] for i in order[start : start + config.batch_size]])).backward()
            if config.grad_clip_norm is not None:
                nn.utils.clip_grad_norm_(model.parameters(), config.grad_clip_norm)
            if callable(before_step):
                before_step(global_params)
            optimizer.step()


def test_mu_zero_is_plain_adam_training() -> None:
    config = LocalTrainingConfig(epochs=2, batch_size=16, learning_rate=1e-3, seed=5, grad_clip_norm=1.0)
    model = fresh_model()
    reference = fresh_model()
    train_local(model, WINDOWS, config)
    _reference_training(reference, config, torch.optim.Adam(reference.parameters(), lr=config.learning_rate))
    assert_same_weights(model, reference)


def test_large_mu_keeps_weights_near_the_global_model() -> None:
    drift = {}
    for mu in (0.0, 10.0):
        model = fresh_model()
        global_params = snapshot_parameters(model)
        train_local(model, WINDOWS, LocalTrainingConfig(epochs=2, learning_rate=3e-3, proximal_mu=mu))
        drift[mu] = distance_to(model, global_params)
    assert drift[10.0] < 0.5 * drift[0.0]


def test_decoupled_proximal_pull_comes_before_each_adam_step_on_the_loss_alone() -> None:
    mu = 0.5
    config = LocalTrainingConfig(epochs=1, batch_size=16, learning_rate=1e-2, proximal_mu=mu, proximal_mode="decoupled",
                                 grad_clip_norm=None, seed=3)
    model, reference = fresh_model(), fresh_model()
    train_local(model, WINDOWS, config)

    def pull(global_params: dict[str, torch.Tensor]) -> None:
        with torch.no_grad():
            for name, param in reference.named_parameters():
                param -= config.learning_rate * mu * (param - global_params[name])

    _reference_training(reference, config, torch.optim.Adam(reference.parameters(), lr=config.learning_rate), pull)
    for (name, x), y in zip(model.state_dict().items(), reference.state_dict().values(), strict=True):
        assert torch.allclose(x, y, atol=1e-6), name


def test_under_sgd_the_decoupled_pull_is_the_paper_s_proximal_step() -> None:
    trained = []
    for mode in ("coupled", "decoupled"):
        model = fresh_model()
        train_local(model, WINDOWS, LocalTrainingConfig(epochs=2, learning_rate=0.01, proximal_mu=2.0, proximal_mode=mode,
                                                        optimizer="sgd", grad_clip_norm=None))
        trained.append(model)
    for (name, x), y in zip(trained[0].state_dict().items(), trained[1].state_dict().values(), strict=True):
        assert torch.allclose(x, y, atol=1e-5), name


def test_under_adam_a_small_coupled_mu_holds_weights_the_decoupled_one_lets_go() -> None:
    drift = {}
    for mode, mu in (("fedavg", 0.0), ("coupled", 0.01), ("decoupled", 0.01)):
        model = fresh_model()
        global_params = snapshot_parameters(model)
        train_local(model, WINDOWS, LocalTrainingConfig(epochs=3, learning_rate=3e-3, proximal_mu=mu,
                                                        proximal_mode="coupled" if mode == "fedavg" else mode))
        drift[mode] = distance_to(model, global_params)
    assert drift["decoupled"] == pytest.approx(drift["fedavg"], rel=0.01)
    assert drift["coupled"] < 0.95 * drift["fedavg"]  # 0.92 here: Adam takes the pull at a full step


def test_proximal_mode_must_be_known() -> None:
    with pytest.raises(ValueError, match="proximal_mode"):
        LocalTrainingConfig(proximal_mode="sideways")  # type: ignore[arg-type]


def test_same_seed_same_weights_other_seed_other_weights() -> None:
    models = [fresh_model() for _ in range(3)]
    for model, seed in zip(models, (1, 1, 2), strict=True):
        train_local(model, WINDOWS, LocalTrainingConfig(seed=seed, proximal_mu=0.1))
    assert_same_weights(models[0], models[1])
    assert not torch.equal(models[0].head.weight, models[2].head.weight)


def test_result_reports_examples_steps_and_epochs() -> None:
    result = train_local(fresh_model(), WINDOWS, LocalTrainingConfig(epochs=2, batch_size=10))
    assert result.num_examples == sum(window.num_agents for window in WINDOWS)
    assert result.local_steps == 2 * math.ceil(len(WINDOWS) / 10)
    assert result.epochs_completed == 2.0
    assert math.isfinite(result.mean_loss) and result.mean_loss > 0
    assert not result.budget_exhausted


def test_epoch_callback_sees_each_finished_epoch_with_its_weights() -> None:
    model = fresh_model()
    seen: list[tuple[int, float]] = []
    train_local(model, WINDOWS, LocalTrainingConfig(epochs=3, batch_size=10),
                on_epoch_end=lambda epoch: seen.append((epoch, evaluate(model, WINDOWS[:8]).ade_m)))
    assert [epoch for epoch, _ in seen] == [1, 2, 3]
    assert seen[-1][1] == evaluate(model, WINDOWS[:8]).ade_m  # called after the epoch's last step
    again = fresh_model()
    train_local(again, WINDOWS, LocalTrainingConfig(epochs=3, batch_size=10))
    assert_same_weights(model, again)  # observing does not change the training


def test_time_budget_keeps_partial_work() -> None:
    model = fresh_model()
    global_params = snapshot_parameters(model)
    full_epoch_steps = math.ceil(len(WINDOWS) / 2)
    # 48 steps of ~4 ms, slowed to ~12 ms each: a 0.25 s budget fits only part of the epoch.
    config = LocalTrainingConfig(batch_size=2, time_budget_s=0.25, slowdown=3.0)
    result = train_local(model, WINDOWS, config)
    assert result.budget_exhausted
    assert 0 < result.local_steps < full_epoch_steps
    assert result.epochs_completed == result.local_steps / full_epoch_steps
    assert result.duration_s < config.time_budget_s + 0.1
    assert distance_to(model, global_params) > 0


@pytest.mark.parametrize("budget_s", [0.0, 1e-4])
def test_budget_too_short_for_one_step_leaves_the_model_untouched(budget_s: float) -> None:
    model = fresh_model()
    untouched = fresh_model()
    result = train_local(model, WINDOWS, LocalTrainingConfig(time_budget_s=budget_s))
    assert result.local_steps == 0
    assert result.budget_exhausted
    assert math.isnan(result.mean_loss)
    assert_same_weights(model, untouched)


def test_slowdown_sleeps_in_proportion_to_the_step_time(monkeypatch: pytest.MonkeyPatch) -> None:
    sleeps_s: list[float] = []
    real_sleep = time.sleep

    def recording_sleep(duration_s: float) -> None:
        sleeps_s.append(duration_s)
        real_sleep(duration_s)

    monkeypatch.setattr(time, "sleep", recording_sleep)
    result = train_local(fresh_model(), WINDOWS, LocalTrainingConfig(batch_size=32, slowdown=4.0))
    # Each step sleeps 3x its compute time, so sleeping fills ~3/4 of the run, however loaded the CPU.
    assert len(sleeps_s) == result.local_steps
    assert 0.7 < sum(sleeps_s) / result.duration_s < 0.76


def test_epoch_learning_rates_set_each_epochs_rate() -> None:
    """One rate per epoch replaces learning_rate: equal rates train exactly as it, a vanishing second rate freezes the model."""
    def after_each_epoch(config: LocalTrainingConfig) -> list[dict[str, torch.Tensor]]:
        model = fresh_model()
        states: list[dict[str, torch.Tensor]] = []
        train_local(model, WINDOWS, config, on_epoch_end=lambda _: states.append(
            {name: tensor.clone() for name, tensor in model.state_dict().items()}))
        return states

    plain = after_each_epoch(LocalTrainingConfig(epochs=2, learning_rate=0.05, optimizer="sgd"))
    same = after_each_epoch(LocalTrainingConfig(epochs=2, learning_rate=1.0, optimizer="sgd", epoch_learning_rates=(0.05, 0.05)))
    frozen = after_each_epoch(LocalTrainingConfig(epochs=2, learning_rate=0.05, optimizer="sgd",
                                                  epoch_learning_rates=(0.05, 1e-12)))
    for name in plain[1]:
        assert torch.equal(same[1][name], plain[1][name]), name
        assert torch.equal(frozen[0][name], plain[0][name]), name
        torch.testing.assert_close(frozen[1][name], frozen[0][name], rtol=0, atol=1e-9)
    assert any(not torch.allclose(plain[1][name], plain[0][name]) for name in plain[1])
    with pytest.raises(ValueError, match="one rate > 0 per epoch"):
        LocalTrainingConfig(epochs=2, epoch_learning_rates=(0.1,))
    with pytest.raises(ValueError, match="one rate > 0 per epoch"):
        LocalTrainingConfig(epochs=2, epoch_learning_rates=(0.1, 0.0))


def test_empty_inputs_and_invalid_configs_are_rejected() -> None:
    with pytest.raises(ValueError, match="at least one"):
        train_local(fresh_model(), [], LocalTrainingConfig())
    with pytest.raises(ValueError, match="at least one"):
        evaluate(fresh_model(), [])
    with pytest.raises(ValueError, match="slowdown"):
        LocalTrainingConfig(slowdown=0.5)


def test_evaluate_is_agent_weighted_deterministic_and_gradient_free() -> None:
    model = fresh_model()
    model.train()
    windows = WINDOWS[:20]
    by_one, by_all = evaluate(model, windows, batch_size=1), evaluate(model, windows)
    batch = collate_windows(windows)
    ade_m, fde_m = displacement_errors(model.predict(batch), batch.future_m)
    assert by_all.num_examples == by_one.num_examples == batch.num_agents
    assert by_all.ade_m == pytest.approx(float(ade_m.mean()), rel=1e-5)
    assert by_all.fde_m == pytest.approx(float(fde_m.mean()), rel=1e-5)
    assert by_one.ade_m == pytest.approx(by_all.ade_m, rel=1e-5)
    assert by_one.loss == pytest.approx(by_all.loss, rel=1e-5)
    assert evaluate(model, windows) == by_all
    assert model.training
    assert all(param.grad is None for param in model.parameters())
