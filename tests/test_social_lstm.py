"""Social-LSTM, O-LSTM, Vanilla LSTM and constant velocity: pooling, likelihood, training, sampling."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from scipy.stats import multivariate_normal

from fedvru.common.models.registry import TrajectoryBatch, TrajectoryModel, build_model, collate_windows, model_names
from fedvru.common.models.social_lstm import (
    BivariateGaussian,
    GaussianLstm,
    GridPooling,
    best_of_k_errors,
    neighbour_pairs,
    rotate_and_mirror,
)
from fedvru.common.training.local import LocalTrainingConfig, evaluate, train_local
from fedvru.common.data.windows import OBS_LEN, PRED_LEN
from conftest import walker_windows

LSTM_MODELS = ("slstm", "olstm", "vlstm")
GRID_SIZE, NEIGHBORHOOD_M = 4, 2.0  # cells of 0.5 m: the border offsets below are exact in float32


def fresh(name: str, seed: int = 0, **hparams: object) -> TrajectoryModel:
    torch.manual_seed(seed)
    return build_model(name, hparams)


def reference_grid(
    positions_m: np.ndarray, window_index: np.ndarray, hidden: np.ndarray | None, grid_size: int, neighborhood_m: float
) -> np.ndarray:
    """Slow loops over agents and neighbours: sums of hidden states (or counts if None) per cell."""
    num_agents = positions_m.shape[0]
    width = 1 if hidden is None else hidden.shape[1]
    grid = np.zeros((num_agents, grid_size, grid_size, width), np.float64)
    half_m, cell_m = np.float32(neighborhood_m / 2), np.float32(neighborhood_m / grid_size)
    for agent in range(num_agents):
        for neighbour in range(num_agents):
            if neighbour == agent or window_index[neighbour] != window_index[agent]:
                continue
            offset_m = positions_m[neighbour] - positions_m[agent]
            cx, cy = (math.floor(float((offset_m[axis] + half_m) / cell_m)) for axis in (0, 1))
            if 0 <= cx < grid_size and 0 <= cy < grid_size:
                grid[agent, cx, cy] += 1.0 if hidden is None else hidden[neighbour]
    return grid.reshape(num_agents, -1)


def scene(seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Random crowds in several windows, plus hand-placed neighbours on and beyond the grid's borders."""
    rng = np.random.default_rng(seed)
    counts = [1, 6, 3, 1, 9]  # single-agent windows included
    window_index = np.repeat(np.arange(len(counts)), counts)
    positions_m = rng.uniform(-1.5, 1.5, (window_index.size, 2)).astype(np.float32)
    edge_m = np.array(
        # agent at the origin; neighbours on the lower border (inside), the upper border (outside),
        # inner cell borders, the same spot, and far away
        [[0, 0], [-1, -1], [1, 0], [0, 1], [0.5, -0.5], [-0.5, 0.5], [0, 0], [0.25, 0.75], [7, -3], [-1, 0.99]],
        np.float32,
    ) + np.float32(3.25)  # a dyadic shift keeps every border offset exact
    window_index = np.concatenate([window_index, np.full(len(edge_m), len(counts))])
    return np.concatenate([positions_m, edge_m]), window_index


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_social_pooling_equals_loops_over_agents_and_neighbours(seed: int) -> None:
    positions_m, window_index = scene(seed)
    hidden = np.random.default_rng(seed + 10).normal(size=(positions_m.shape[0], 5)).astype(np.float32)
    model = fresh("slstm", grid_size=GRID_SIZE, neighborhood_m=NEIGHBORHOOD_M, hidden_dim=5)
    assert isinstance(model, GaussianLstm) and isinstance(model.pooling, GridPooling)
    pairs = neighbour_pairs(torch.from_numpy(window_index))
    pooled = model.pooling.pool(torch.from_numpy(hidden), pairs, torch.from_numpy(positions_m))
    expected = reference_grid(positions_m, window_index, hidden, GRID_SIZE, NEIGHBORHOOD_M)
    np.testing.assert_allclose(pooled.numpy(), expected, rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_occupancy_pooling_equals_loops_over_agents_and_neighbours(seed: int) -> None:
    positions_m, window_index = scene(seed)
    model = fresh("olstm", grid_size=GRID_SIZE, neighborhood_m=NEIGHBORHOOD_M)
    assert isinstance(model, GaussianLstm) and isinstance(model.pooling, GridPooling)
    pairs = neighbour_pairs(torch.from_numpy(window_index))
    hidden = torch.zeros(positions_m.shape[0], 128)
    occupancy = model.pooling.pool(hidden, pairs, torch.from_numpy(positions_m))
    expected = reference_grid(positions_m, window_index, None, GRID_SIZE, NEIGHBORHOOD_M)
    np.testing.assert_array_equal(occupancy.numpy(), expected)


def test_grid_borders_are_half_open() -> None:
    positions_m, window_index = scene(0)
    model = fresh("olstm", grid_size=GRID_SIZE, neighborhood_m=NEIGHBORHOOD_M)
    assert isinstance(model, GaussianLstm) and isinstance(model.pooling, GridPooling)
    pairs = neighbour_pairs(torch.from_numpy(window_index))
    occupancy = model.pooling.pool(torch.zeros(len(positions_m), 1), pairs, torch.from_numpy(positions_m))
    at_origin = occupancy[-10].reshape(GRID_SIZE, GRID_SIZE)
    # (-1,-1) -> cell (0,0); (0.5,-0.5) -> (3,1); (-0.5,0.5) -> (1,3); (0,0) -> (2,2); (0.25,0.75) -> (2,3)
    # (-1, 0.99) -> (0,3); (1,0), (0,1) on the upper borders and (7,-3) are outside
    expected = torch.zeros(GRID_SIZE, GRID_SIZE)
    for cx, cy in [(0, 0), (3, 1), (1, 3), (2, 2), (2, 3), (0, 3)]:
        expected[cx, cy] = 1
    assert torch.equal(at_origin, expected)
    single_agent_rows = torch.from_numpy(np.flatnonzero(np.bincount(window_index)[window_index] == 1))
    assert single_agent_rows.numel() == 2 and not occupancy[single_agent_rows].any()


@pytest.mark.parametrize("name", ["slstm", "olstm"])
def test_only_neighbours_inside_the_grid_change_a_forecast(name: str) -> None:
    model = fresh(name)
    walkers = walker_windows(1, seed=8, max_agents=1)[0]
    track_m = torch.from_numpy(walkers.positions_m[0])

    def forecast(*tracks_m: torch.Tensor) -> torch.Tensor:
        """The first track's forecast in a window of ``tracks_m``."""
        positions_m = torch.stack(tracks_m)
        window_index = torch.zeros(len(tracks_m), dtype=torch.int64)
        return model.predict(TrajectoryBatch(positions_m[:, :OBS_LEN], positions_m[:, OBS_LEN:], window_index))[0]

    def with_companion(offset_m: float) -> torch.Tensor:
        return forecast(track_m, track_m + torch.tensor([0.0, offset_m]))

    alone = forecast(track_m)
    torch.testing.assert_close(with_companion(1.1 * NEIGHBORHOOD_M / 2), alone, rtol=0, atol=1e-5)
    assert not torch.allclose(with_companion(0.9 * NEIGHBORHOOD_M / 2), alone, rtol=0, atol=1e-3)


def test_neighbour_pairs_are_distinct_agents_of_one_window() -> None:
    pairs = neighbour_pairs(torch.tensor([0, 0, 1, 2, 2, 2]))
    expected = {(a, b) for group in ([0, 1], [2], [3, 4, 5]) for a in group for b in group if a != b}
    assert set(map(tuple, pairs.T.tolist())) == expected and pairs.shape[1] == len(expected)


def test_log_prob_equals_scipy_bivariate_normal() -> None:
    rng = np.random.default_rng(0)
    mean = rng.normal(size=(50, 2))
    log_sigma = rng.uniform(-3, 2, (50, 2))
    logit = rng.uniform(-3, 3, 50)
    value = mean + rng.normal(size=(50, 2)) * np.exp(log_sigma) * 2
    gaussian = BivariateGaussian(*(torch.tensor(array) for array in (mean, log_sigma, logit)))
    log_prob = gaussian.log_prob(torch.tensor(value)).numpy()
    for index in range(50):
        sx, sy = np.exp(log_sigma[index])
        rho = np.tanh(logit[index])
        cov = [[sx * sx, rho * sx * sy], [rho * sx * sy, sy * sy]]
        expected = multivariate_normal(mean[index], cov).logpdf(value[index])
        assert log_prob[index] == pytest.approx(expected, rel=1e-9, abs=1e-9)


def test_nll_and_its_gradient_stay_finite_for_extreme_head_outputs() -> None:
    extremes = torch.tensor(
        [
            [0.0, 0.0, -80.0, -80.0, 0.0],  # sigma -> 0
            [0.0, 0.0, 0.0, 0.0, 60.0],  # rho -> +1
            [0.0, 0.0, -40.0, 30.0, -60.0],  # both, rho -> -1
            [1e4, -1e4, 90.0, 90.0, 1e3],
        ],
        requires_grad=True,
    )
    targets = torch.tensor([[1.0, -1.0], [3.0, -3.0], [0.5, 0.5], [0.0, 0.0]])
    nll = -BivariateGaussian.from_raw(extremes).log_prob(targets)
    nll.sum().backward()
    assert torch.isfinite(nll).all() and extremes.grad is not None and torch.isfinite(extremes.grad).all()
    # exact log(1 - rho^2) where float32 rho rounds to 1
    unclamped = BivariateGaussian(torch.zeros(2), torch.zeros(2), torch.tensor(20.0))
    assert torch.isfinite(unclamped.log_prob(torch.tensor([1.0, 1.0])))


def test_samples_follow_the_gaussian() -> None:
    count = 20_000
    mean, log_sigma = torch.tensor([1.0, -2.0]).expand(count, 2), torch.tensor([-1.0, 0.5]).expand(count, 2)
    gaussian = BivariateGaussian(mean, log_sigma, torch.full((count,), 0.8))
    draws = gaussian.sample(torch.Generator().manual_seed(0)).double().numpy()
    sx, sy, rho = math.exp(-1.0), math.exp(0.5), math.tanh(0.8)
    np.testing.assert_allclose(draws.mean(0), [1.0, -2.0], atol=0.03)
    np.testing.assert_allclose(np.cov(draws.T), [[sx * sx, rho * sx * sy], [rho * sx * sy, sy * sy]], rtol=0.05)


def test_constant_velocity_equals_hand_computation_and_cannot_be_trained() -> None:
    model = build_model("cv")
    windows = walker_windows(5, seed=3)
    batch = collate_windows(windows)
    observed = batch.observed_m.numpy()
    expected = np.stack([observed[:, 7] + k * (observed[:, 7] - observed[:, 6]) for k in range(1, PRED_LEN + 1)], 1)
    np.testing.assert_allclose(model.predict(batch).numpy(), expected, rtol=1e-6, atol=1e-5)
    assert not list(model.parameters())
    expected_ade_m = np.linalg.norm(expected - batch.future_m.numpy(), axis=-1).mean()
    assert evaluate(model, windows).ade_m == pytest.approx(expected_ade_m, rel=1e-5)
    with pytest.raises(ValueError, match="empty parameter list"):
        train_local(model, windows, LocalTrainingConfig())


def test_registry_builds_all_variants_from_json_hparams() -> None:
    assert {"slstm", "olstm", "vlstm", "cv"} <= set(model_names())
    model = build_model("slstm", json.loads(json.dumps({"embedding_dim": 8, "hidden_dim": 16, "grid_size": 2})))
    assert isinstance(model, GaussianLstm) and isinstance(model.pooling, GridPooling)
    assert model.cell.hidden_size == 16 and model.pooling.num_cells == 4
    sizes = {name: sum(p.numel() for p in build_model(name).parameters()) for name in LSTM_MODELS}
    # the social tensor's embedding (16 cells x 128 -> 64) is what Social-LSTM adds
    assert sizes["slstm"] - sizes["olstm"] == 16 * 128 * 64 - 16 * 64
    assert sizes["vlstm"] < sizes["olstm"] < sizes["slstm"] < 300_000


@pytest.mark.parametrize("name", LSTM_MODELS)
def test_forecasts_are_absolute_translation_invariant_and_ignore_the_future(name: str) -> None:
    model = fresh(name)
    batch = collate_windows(walker_windows(4, seed=1))
    prediction_m = model.predict(batch)
    assert prediction_m.shape == (batch.num_agents, PRED_LEN, 2) and not prediction_m.requires_grad
    offset_m = torch.tensor([40.0, -25.0])
    shifted = TrajectoryBatch(batch.observed_m + offset_m, torch.zeros_like(batch.future_m), batch.window_index)
    torch.testing.assert_close(model.predict(shifted), prediction_m + offset_m, atol=1e-4, rtol=0)


@pytest.mark.parametrize("name", LSTM_MODELS)
def test_loss_drops_when_trained_through_train_local(name: str) -> None:
    model = fresh(name)
    train_windows, test_windows = walker_windows(96, seed=0), walker_windows(32, seed=1)
    before = evaluate(model, test_windows)
    result = train_local(model, train_windows, LocalTrainingConfig(epochs=3, learning_rate=3e-3, seed=0))
    after = evaluate(model, test_windows)
    assert result.local_steps == 18 and math.isfinite(result.mean_loss)
    assert after.loss < before.loss - 1.0  # nats per agent-step
    assert after.ade_m < before.ade_m


def test_training_is_deterministic_and_leaves_the_global_rng_alone() -> None:
    windows = walker_windows(32, seed=2)
    config = LocalTrainingConfig(epochs=1, batch_size=8, seed=5)
    first, second = fresh("slstm", seed=4), fresh("slstm", seed=4)
    rng_state = torch.random.get_rng_state()
    results = [train_local(model, windows, config).mean_loss for model in (first, second)]
    assert torch.equal(torch.random.get_rng_state(), rng_state)
    assert results[0] == results[1]
    for (key, a), b in zip(first.state_dict().items(), second.state_dict().values(), strict=True):
        assert torch.equal(a, b), key
    unaugmented = fresh("slstm", seed=4, augment=False)
    assert train_local(unaugmented, windows, config).mean_loss != results[0]


def test_augmentation_is_one_rigid_transform_per_window() -> None:
    batch = collate_windows(walker_windows(6, seed=4))
    positions_m = torch.cat([batch.observed_m, batch.future_m], 1).double()
    augmented = rotate_and_mirror(positions_m, batch.window_index, torch.Generator().manual_seed(1))
    again = rotate_and_mirror(positions_m, batch.window_index, torch.Generator().manual_seed(1))
    assert torch.equal(augmented, again) and not torch.allclose(augmented, positions_m)
    torch.testing.assert_close(augmented.norm(dim=-1), positions_m.norm(dim=-1))
    for window in range(6):
        rows = batch.window_index == window
        before, after = positions_m[rows].reshape(-1, 2), augmented[rows].reshape(-1, 2)
        torch.testing.assert_close((after[:, None] - after).norm(dim=-1), (before[:, None] - before).norm(dim=-1))


def test_best_of_twenty_beats_the_deterministic_forecast_and_is_reproducible() -> None:
    model = fresh("slstm")
    train_local(model, walker_windows(96, seed=0), LocalTrainingConfig(epochs=2, learning_rate=3e-3))
    test_windows = walker_windows(24, seed=1)
    deterministic = evaluate(model, test_windows)
    best = best_of_k_errors(model, test_windows, k=20, seed=7)
    assert best.num_examples == deterministic.num_examples and best.num_samples == 20
    assert best.per_pedestrian_min_ade_m < deterministic.ade_m
    assert best.per_pedestrian_min_fde_m < deterministic.fde_m
    assert best == best_of_k_errors(model, test_windows, k=20, seed=7)
    assert best != best_of_k_errors(model, test_windows, k=20, seed=8)


def test_samples_are_scene_rollouts_of_the_right_shape() -> None:
    model = fresh("slstm")
    batch = collate_windows(walker_windows(3, seed=5))
    samples_m = model.sample(batch, 4, torch.Generator().manual_seed(0))
    assert samples_m.shape == (4, batch.num_agents, PRED_LEN, 2) and not samples_m.requires_grad
    assert not torch.equal(samples_m[0], samples_m[1])
    assert torch.equal(samples_m, model.sample(batch, 4, torch.Generator().manual_seed(0)))


def test_deterministic_models_repeat_their_prediction_as_samples() -> None:
    windows = walker_windows(8, seed=6)
    best = best_of_k_errors(build_model("cv"), windows, k=20)
    deterministic = evaluate(build_model("cv"), windows)
    assert best.per_pedestrian_min_ade_m == pytest.approx(deterministic.ade_m)
    assert best.per_pedestrian_min_fde_m == pytest.approx(deterministic.fde_m)


def test_teacher_forced_loss_reads_the_future() -> None:
    model = fresh("vlstm", augment=False)
    batch = collate_windows(walker_windows(2, seed=7))
    moved = batch.future_m.clone()
    moved[:, -1] += 5.0
    with torch.no_grad():
        assert model.loss(TrajectoryBatch(batch.observed_m, moved, batch.window_index)) > model.loss(batch)
