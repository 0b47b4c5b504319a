"""Metrics, batching, the model registry and the LSTM encoder–decoder."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from fedvru.common.training.metrics import displacement_errors
from fedvru.common.models.registry import (
    TrajectoryModel,
    build_model,
    collate_windows,
    model_names,
    register_model,
)
from fedvru.common.training.local import LocalTrainingConfig, evaluate, train_local
from fedvru.common.data.windows import OBS_LEN, PRED_LEN, SEQ_LEN, SceneWindow
from conftest import walker_windows


def test_displacement_errors_match_hand_computation() -> None:
    true = torch.zeros(2, 3, 2)
    predicted = true.clone()
    predicted[0] += torch.tensor([3.0, 4.0])  # 5 m off at every step
    predicted[1, :, 1] = torch.tensor([0.0, 1.0, 2.0])  # errors 0, 1, 2 m
    ade_m, fde_m = displacement_errors(predicted, true)
    torch.testing.assert_close(ade_m, torch.tensor([5.0, 1.0]))
    torch.testing.assert_close(fde_m, torch.tensor([5.0, 2.0]))


def test_displacement_errors_reject_shape_mismatch() -> None:
    with pytest.raises(ValueError, match=r"\(2, 12, 2\).*\(2, 11, 2\)"):
        displacement_errors(torch.zeros(2, 12, 2), torch.zeros(2, 11, 2))


def test_collate_stacks_agents_and_records_their_window() -> None:
    windows = walker_windows(3, seed=0)
    batch = collate_windows(windows)
    counts = [window.num_agents for window in windows]
    assert batch.observed_m.shape == (sum(counts), OBS_LEN, 2)
    assert batch.future_m.shape == (sum(counts), PRED_LEN, 2)
    assert batch.observed_m.dtype == torch.float32
    assert batch.window_index.dtype == torch.int64
    assert batch.window_index.tolist() == [i for i, count in enumerate(counts) for _ in range(count)]
    last = windows[-1].positions_m
    np.testing.assert_array_equal(batch.observed_m[-last.shape[0] :].numpy(), last[:, :OBS_LEN])
    np.testing.assert_array_equal(batch.future_m[-last.shape[0] :].numpy(), last[:, OBS_LEN:])


def test_collate_rejects_empty_and_malformed_windows() -> None:
    with pytest.raises(ValueError, match="empty"):
        collate_windows([])
    short = SceneWindow("s", 0.0, np.zeros(1, np.int64), np.zeros((1, SEQ_LEN - 1, 2), np.float32))
    with pytest.raises(ValueError, match="expected"):
        collate_windows([short])


def test_registry_errors_name_the_offender() -> None:
    assert "lstm-ed" in model_names()
    with pytest.raises(ValueError, match="'nope'.*lstm-ed"):
        build_model("nope")
    with pytest.raises(ValueError, match="'hidden_size'.*hidden_dim"):
        build_model("lstm-ed", {"hidden_size": 8})
    with pytest.raises(ValueError, match="'hidden_dim'.*int.*str"):
        build_model("lstm-ed", {"hidden_dim": "8"})
    with pytest.raises(ValueError, match="already registered"):
        register_model("lstm-ed")(TrajectoryModel)


def test_register_requires_keyword_only_json_defaults() -> None:
    class Positional(TrajectoryModel):
        def __init__(self, width: int = 3) -> None:
            super().__init__()

    class NoDefault(TrajectoryModel):
        def __init__(self, *, width: int) -> None:
            super().__init__()

    for cls in (Positional, NoDefault):
        with pytest.raises(TypeError, match="'width'"):
            register_model("test-invalid")(cls)
    assert "test-invalid" not in model_names()


def test_hparams_survive_json_and_set_the_architecture() -> None:
    model = build_model("lstm-ed", json.loads(json.dumps({"embedding_dim": 16, "hidden_dim": 24})))
    assert model.encoder.hidden_size == 24
    assert model.embedding[0].out_features == 16


def test_lstm_ed_is_small_and_seeded_init_is_deterministic() -> None:
    torch.manual_seed(3)
    first = build_model("lstm-ed")
    torch.manual_seed(3)
    second = build_model("lstm-ed")
    assert sum(param.numel() for param in first.parameters()) < 60_000
    for (name, a), b in zip(first.state_dict().items(), second.state_dict().values(), strict=True):
        assert torch.equal(a, b), name


def test_predict_is_deterministic_absolute_and_translation_invariant() -> None:
    torch.manual_seed(0)
    model = build_model("lstm-ed")
    model.train()
    batch = collate_windows(walker_windows(4, seed=1))
    prediction_m = model.predict(batch)
    assert prediction_m.shape == (batch.num_agents, PRED_LEN, 2)
    assert not prediction_m.requires_grad
    assert model.training
    assert torch.equal(prediction_m, model.predict(batch))
    offset_m = torch.tensor([100.0, -50.0])
    shifted = type(batch)(batch.observed_m + offset_m, batch.future_m + offset_m, batch.window_index)
    torch.testing.assert_close(model.predict(shifted), prediction_m + offset_m, atol=1e-4, rtol=0)


def test_lstm_ed_learns_constant_velocity_walkers() -> None:
    torch.manual_seed(0)
    model = build_model("lstm-ed")
    train_windows, test_windows = walker_windows(256, seed=0), walker_windows(64, seed=1)
    before = evaluate(model, test_windows)
    for epoch in range(6):
        train_local(model, train_windows, LocalTrainingConfig(seed=epoch))
    after = evaluate(model, test_windows)
    test_batch = collate_windows(test_windows)
    zero_velocity_ade_m, _ = displacement_errors(
        test_batch.observed_m[:, -1:].expand_as(test_batch.future_m), test_batch.future_m
    )
    assert after.loss < 0.1 * before.loss
    assert after.ade_m < 0.25 * float(zero_velocity_ade_m.mean())
