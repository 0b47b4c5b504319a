"""The residual Social-LSTM ``slstm-residual-cv``: constant velocity at init, heading frame, ADE loss, sampling."""

from __future__ import annotations

import json
import math
import statistics

import pytest
import torch

from fedvru.common.training.metrics import displacement_errors
from fedvru.common.models.registry import TrajectoryBatch, TrajectoryModel, build_model, collate_windows
from fedvru.common.models.social_lstm import (
    SocialPooling,
    add_observation_noise,
    best_of_k_errors,
    from_heading_frame,
    heading_rotations,
    neighbour_pairs,
    scale_and_reverse,
    to_heading_frame,
)
from fedvru.common.training.local import LocalTrainingConfig, evaluate, train_local
from fedvru.common.data.windows import OBS_LEN, PRED_LEN
from conftest import walker_windows

NAME = "slstm-residual-cv"
SMALL = {"embedding_dim": 8, "hidden_dim": 16}


def fresh(seed: int = 0, **hparams: object) -> TrajectoryModel:
    torch.manual_seed(seed)
    return build_model(NAME, {**SMALL, **hparams})


def trained(seed: int = 0, epochs: int = 3, **hparams: object) -> TrajectoryModel:
    model = fresh(seed, **hparams)
    train_local(model, walker_windows(96, seed=0), LocalTrainingConfig(epochs=epochs, learning_rate=3e-3, seed=seed))
    return model


def rotated_m(positions_m: torch.Tensor, angle_rad: float) -> torch.Tensor:
    """``(..., 2)`` positions turned by ``angle_rad`` about the world origin."""
    cos, sin = math.cos(angle_rad), math.sin(angle_rad)
    return positions_m @ torch.tensor([[cos, -sin], [sin, cos]]).T


@pytest.mark.parametrize("hparams", [{}, SMALL, {"grid_size": 2, "neighborhood_m": 4.0, "augment": False}])
def test_an_untrained_model_is_constant_velocity(hparams: dict[str, object]) -> None:
    torch.manual_seed(3)
    model = build_model(NAME, hparams)
    batch = collate_windows(walker_windows(6, seed=3))
    torch.testing.assert_close(model.predict(batch), build_model("cv").predict(batch), rtol=0, atol=1e-5)


def test_heading_frame_round_trips_and_puts_the_last_step_on_plus_x() -> None:
    observed_m = torch.randn(7, OBS_LEN, 2, generator=torch.Generator().manual_seed(0))
    observed_m[-1, -1] = observed_m[-1, -2] + 0.001  # standing still: below HEADING_MIN_STEP_M
    rotation = heading_rotations(observed_m)
    torch.testing.assert_close(rotation @ rotation.transpose(1, 2), torch.eye(2).expand(7, 2, 2))
    torch.testing.assert_close(torch.linalg.det(rotation), torch.ones(7))
    torch.testing.assert_close(rotation[-1], torch.eye(2))
    vectors_m = torch.randn(7, 5, 2)
    torch.testing.assert_close(from_heading_frame(to_heading_frame(vectors_m, rotation), rotation), vectors_m)
    last_step_m = observed_m[:-1, -1] - observed_m[:-1, -2]
    local_m = to_heading_frame(last_step_m, rotation[:-1])
    torch.testing.assert_close(local_m[:, 0], last_step_m.norm(dim=-1))
    torch.testing.assert_close(local_m[:, 1], torch.zeros(6), rtol=0, atol=1e-6)


def test_the_social_grid_turns_with_the_agent() -> None:
    """A neighbour 0.6 m ahead on the left lands in the same heading-frame cell whatever the heading."""
    pooling = SocialPooling(grid_size=4, neighborhood_m=2.0, hidden_dim=3, embedding_dim=4)
    pairs = neighbour_pairs(torch.zeros(2, dtype=torch.int64))
    cells = set()
    for angle_rad in (0.0, 1.0, 2.5, -2.0):
        heading = torch.tensor([math.cos(angle_rad), math.sin(angle_rad)])
        left = torch.tensor([-heading[1], heading[0]])
        positions_m = torch.stack([torch.zeros(2), 0.6 * heading + 0.2 * left])
        observed_m = torch.stack([positions_m - 0.4 * heading, positions_m], 1)
        target, neighbour = pooling.assign(pairs, positions_m, heading_rotations(observed_m))
        cells.add(tuple(target[neighbour == 1].tolist()))
    # agent 0 sees its neighbour at (0.6, 0.2): cell (floor(1.6 / 0.5), floor(1.2 / 0.5)) = (3, 2)
    assert cells == {(3 * 4 + 2,)}


def test_forecasts_are_rotation_and_translation_equivariant_and_ignore_the_future() -> None:
    model = trained()
    batch = collate_windows(walker_windows(4, seed=1))
    prediction_m = model.predict(batch)
    assert prediction_m.shape == (batch.num_agents, PRED_LEN, 2) and not prediction_m.requires_grad
    assert not torch.allclose(prediction_m, build_model("cv").predict(batch), rtol=0, atol=1e-3)
    offset_m = torch.tensor([40.0, -25.0])
    shifted = TrajectoryBatch(batch.observed_m + offset_m, torch.zeros_like(batch.future_m), batch.window_index)
    torch.testing.assert_close(model.predict(shifted), prediction_m + offset_m, atol=1e-4, rtol=0)
    turned = TrajectoryBatch(rotated_m(batch.observed_m, 2.0), rotated_m(batch.future_m, 2.0), batch.window_index)
    torch.testing.assert_close(model.predict(turned), rotated_m(prediction_m, 2.0), atol=1e-4, rtol=0)


def test_the_loss_is_the_ade_of_the_deterministic_forecast_without_nll_or_augmentation() -> None:
    model = trained(nll_weight=0.0, augment=False)
    batch = collate_windows(walker_windows(5, seed=2))
    ade_m, _ = displacement_errors(model.predict(batch), batch.future_m)
    with torch.no_grad():
        torch.testing.assert_close(model.loss(batch), ade_m.mean())


def test_training_drops_the_loss_and_beats_constant_velocity_on_noisy_walkers() -> None:
    """From noisy tracks the last step is a poor velocity: a trained residual must do better than CV."""
    model = fresh()
    test_windows = walker_windows(32, seed=1)
    before = evaluate(model, test_windows)
    result = train_local(model, walker_windows(96, seed=0), LocalTrainingConfig(epochs=6, learning_rate=1e-2))
    after = evaluate(model, test_windows)
    assert result.local_steps == 36 and math.isfinite(result.mean_loss)
    assert before.ade_m == pytest.approx(evaluate(build_model("cv"), test_windows).ade_m, abs=1e-5)
    assert after.loss < before.loss and after.ade_m < 0.9 * before.ade_m and after.fde_m < before.fde_m


def test_training_is_deterministic_and_leaves_the_global_rng_alone() -> None:
    windows = walker_windows(32, seed=2)
    config = LocalTrainingConfig(epochs=1, batch_size=8, seed=5)
    first, second = fresh(seed=4), fresh(seed=4)
    rng_state = torch.random.get_rng_state()
    results = [train_local(model, windows, config).mean_loss for model in (first, second)]
    assert torch.equal(torch.random.get_rng_state(), rng_state)
    assert results[0] == results[1]
    for (key, a), b in zip(first.state_dict().items(), second.state_dict().values(), strict=True):
        assert torch.equal(a, b), key


def test_hparams_round_trip_through_json_and_the_registry() -> None:
    hparams = json.loads(json.dumps({"embedding_dim": 8, "hidden_dim": 24, "grid_size": 2, "neighborhood_m": 3,
                                     "nll_weight": 0.5, "augment": False, "seed": 7}))
    model = build_model(NAME, hparams)
    assert model.cell.hidden_size == 24 and model.pooling.num_cells == 4 and model.pooling.neighborhood_m == 3.0
    assert model.nll_weight == 0.5 and not model.augment
    rebuilt = build_model(NAME, hparams)
    assert [p.shape for p in rebuilt.parameters()] == [p.shape for p in model.parameters()]
    with pytest.raises(ValueError, match="nll_weight"):
        build_model(NAME, {"nll_weight": "0.1"})
    with pytest.raises(ValueError, match="nll_weight"):
        build_model(NAME, {"nll_weight": -1.0})


def test_samples_are_reproducible_rollouts_around_the_mean_and_best_of_twenty_beats_it() -> None:
    model = trained()
    batch = collate_windows(walker_windows(3, seed=5))
    samples_m = model.sample(batch, 4, torch.Generator().manual_seed(0))
    assert samples_m.shape == (4, batch.num_agents, PRED_LEN, 2) and not samples_m.requires_grad
    assert not torch.equal(samples_m[0], samples_m[1])
    assert torch.equal(samples_m, model.sample(batch, 4, torch.Generator().manual_seed(0)))
    spread_m = (samples_m - model.predict(batch)).norm(dim=-1).mean()
    assert 0.01 < float(spread_m) < 2.0
    test_windows = walker_windows(24, seed=1)
    deterministic = evaluate(model, test_windows)
    best = best_of_k_errors(model, test_windows, k=20, seed=7)
    assert best.per_pedestrian_min_ade_m < deterministic.ade_m
    assert best.per_pedestrian_min_fde_m < deterministic.fde_m
    assert best == best_of_k_errors(model, test_windows, k=20, seed=7)


def test_scale_jitter_scales_each_window_alike_and_time_reversal_plays_half_of_them_backwards() -> None:
    batch = collate_windows(walker_windows(8, seed=4))
    positions_m = torch.cat([batch.observed_m, batch.future_m], 1).double()
    steps_m = positions_m.diff(dim=1).norm(dim=-1)
    scaled = scale_and_reverse(positions_m, batch.window_index, torch.Generator().manual_seed(1), scale_jitter=0.2,
                               time_reversal=False)
    reversed_m = scale_and_reverse(positions_m, batch.window_index, torch.Generator().manual_seed(1), scale_jitter=0.0,
                                   time_reversal=True)
    flipped = set()
    for window in range(8):
        rows = batch.window_index == window
        ratio = scaled[rows].diff(dim=1).norm(dim=-1) / steps_m[rows]
        assert 0.8 <= float(ratio.min()) and float(ratio.max()) <= 1.2
        torch.testing.assert_close(ratio, torch.full_like(ratio, float(ratio[0, 0])))  # one factor per window
        if torch.equal(reversed_m[rows], positions_m[rows].flip(1)):
            flipped.add(window)
        else:
            assert torch.equal(reversed_m[rows], positions_m[rows])
    assert 0 < len(flipped) < 8
    untouched = scale_and_reverse(positions_m, batch.window_index, torch.Generator(), scale_jitter=0.0, time_reversal=False)
    assert torch.equal(untouched, positions_m)


def test_scale_jitter_and_time_reversal_change_training_only_when_set() -> None:
    windows = walker_windows(32, seed=2)
    config = LocalTrainingConfig(epochs=1, batch_size=8, seed=5)
    plain = train_local(fresh(seed=4), windows, config).mean_loss
    assert train_local(fresh(seed=4, scale_jitter=0.0, time_reversal=False), windows, config).mean_loss == plain
    for hparams in (
        {"scale_jitter": 0.3}, {"time_reversal": True}, {"augment": False, "time_reversal": True},
        {"observation_noise_m": 0.05},
    ):
        model = fresh(seed=4, **hparams)
        assert train_local(model, windows, config).mean_loss != plain, hparams
        batch = collate_windows(windows[:4])
        model.eval()
        with torch.no_grad():  # evaluation never augments
            torch.testing.assert_close(model.loss(batch), model.loss(batch))
    with pytest.raises(ValueError, match="scale_jitter"):
        build_model(NAME, {"scale_jitter": 1.0})
    with pytest.raises(ValueError, match="observation_noise_m"):
        build_model(NAME, {"observation_noise_m": -0.1})


def test_observation_noise_has_one_std_per_window_up_to_its_maximum() -> None:
    windows = walker_windows(40, seed=6)
    batch = collate_windows(windows)
    observed_m = batch.observed_m.double().repeat(1, 1, 500)  # 500 draws per position, to measure each std
    noisy_m = add_observation_noise(observed_m, batch.window_index, torch.Generator().manual_seed(3), max_std_m=0.1)
    noise_m = noisy_m - observed_m
    stds = []
    for window in range(len(windows)):
        rows = noise_m[batch.window_index == window]
        per_agent = rows.std(dim=(1, 2))
        torch.testing.assert_close(per_agent, per_agent.mean().expand_as(per_agent), rtol=0.05, atol=2e-4)  # one std
        stds.append(float(per_agent.mean()))
    assert 0 <= min(stds) < 0.03 and 0.07 < max(stds) <= 0.1 * 1.05  # spread over [0, max]
    assert abs(statistics.mean(stds) - 0.05) < 0.015
