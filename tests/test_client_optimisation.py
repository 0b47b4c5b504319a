"""Client optimisers over several local epochs, their state between rounds, and the steps a vehicle reports."""

from __future__ import annotations

import json
import math
import threading
from pathlib import Path

import pytest
import torch

from fedvru.client.agent import VehicleAgent
from fedvru.client.config import ClientConfig
from fedvru.common.codec import decode_state, encode_state, state_sha256
from fedvru.common.data.datasets import GivenWindows
from fedvru.common.models.registry import build_model
from fedvru.common.training.local import LocalTrainingConfig, OptimizerMemory, train_local
from fedvru.proto import federation_pb2, tensor_pb2
from conftest import walker_windows

WINDOWS = walker_windows(24, seed=0)
HPARAMS = {"hidden_dim": 16, "embedding_dim": 8}


def _model(seed: int = 0):
    torch.manual_seed(seed)
    return build_model("lstm-ed", HPARAMS)


@pytest.mark.parametrize("optimizer", ["adam", "sgd", "rmsprop"])
def test_every_client_optimizer_runs_several_local_epochs(optimizer: str) -> None:
    model = _model()
    before = {name: t.clone() for name, t in model.state_dict().items()}
    result = train_local(model, WINDOWS, LocalTrainingConfig(epochs=3, batch_size=8, learning_rate=1e-2, optimizer=optimizer))
    assert result.local_steps == 3 * math.ceil(len(WINDOWS) / 8) and result.epochs_completed == 3.0
    assert math.isfinite(result.mean_loss)
    assert any(not torch.equal(before[name], t) for name, t in model.state_dict().items())


def test_client_optimizers_differ_and_adam_is_the_default() -> None:
    trained = {}
    for optimizer in ("adam", "sgd", "rmsprop", None):
        model = _model()
        config = LocalTrainingConfig(batch_size=8) if optimizer is None else LocalTrainingConfig(batch_size=8, optimizer=optimizer)
        train_local(model, WINDOWS, config)
        trained[optimizer] = state_sha256(model.state_dict())
    assert trained[None] == trained["adam"] and len({trained["adam"], trained["sgd"], trained["rmsprop"]}) == 3


def test_kept_adam_state_continues_across_rounds_at_each_rounds_rate() -> None:
    memory = OptimizerMemory()
    steps = math.ceil(len(WINDOWS) / 8)
    train_local(_model(), WINDOWS, LocalTrainingConfig(batch_size=8, learning_rate=1e-2), optimizer_memory=memory)
    assert memory.optimizer == "adam" and int(memory.state["state"][0]["step"]) == steps
    first_moment = memory.state["state"][0]["exp_avg"].clone()
    kept = _model(1)
    train_local(kept, WINDOWS, LocalTrainingConfig(batch_size=8, learning_rate=5e-3, seed=1), optimizer_memory=memory)
    assert int(memory.state["state"][0]["step"]) == 2 * steps  # Adam's bias correction continues, not restarts
    assert memory.state["param_groups"][0]["lr"] == 5e-3  # the second round's (scheduled) rate, not the saved one
    fresh = _model(1)
    train_local(fresh, WINDOWS, LocalTrainingConfig(batch_size=8, learning_rate=5e-3, seed=1))
    assert state_sha256(kept.state_dict()) != state_sha256(fresh.state_dict())  # the kept moments changed the steps
    assert not torch.equal(memory.state["state"][0]["exp_avg"], first_moment)


def test_another_optimizers_buffers_are_not_reused_and_an_undone_step_keeps_them() -> None:
    memory = OptimizerMemory()
    train_local(_model(), WINDOWS, LocalTrainingConfig(batch_size=8), optimizer_memory=memory)
    adam_state = {index: {k: v.clone() for k, v in s.items()} for index, s in memory.state["state"].items()}
    train_local(_model(), WINDOWS, LocalTrainingConfig(batch_size=8, time_budget_s=0.0), optimizer_memory=memory)  # no step
    assert all(torch.equal(memory.state["state"][i][k], v) for i, s in adam_state.items() for k, v in s.items())
    train_local(_model(), WINDOWS, LocalTrainingConfig(batch_size=8, optimizer="rmsprop"), optimizer_memory=memory)
    assert memory.optimizer == "rmsprop" and "exp_avg" not in memory.state["state"][0]
    assert int(memory.state["state"][0]["step"]) == math.ceil(len(WINDOWS) / 8)  # started afresh


class _RecordingConnection:
    """Serves one model state under any version and records the updates a vehicle uploads."""

    address = "recording"

    def __init__(self, state: dict[str, torch.Tensor]) -> None:
        self.state = state
        self.sha256 = state_sha256(state)
        self.updates: list[tensor_pb2.ModelUpdate] = []

    def download_model(self, client_id: str, version: int) -> bytes:
        return tensor_pb2.ModelState(
            version=version, sha256=self.sha256, model_name="lstm-ed", model_hparams_json=json.dumps(HPARAMS),
            tensors=encode_state(self.state, tensor_pb2.ENCODING_RAW),
        ).SerializeToString()

    def upload_update(self, client_id: str, task_id: str, payload: bytes) -> None:
        self.updates.append(tensor_pb2.ModelUpdate.FromString(payload))


def _fit_task(
    task_id: str, connection: _RecordingConnection, deadline_ms: int, version: int = 1, **config: object
) -> federation_pb2.Task:
    settings: dict[str, object] = dict(
        local_epochs=2, batch_size=4, learning_rate=1e-3, update_kind=tensor_pb2.UPDATE_KIND_DELTA,
        update_encoding=tensor_pb2.ENCODING_RAW,
    )
    return federation_pb2.Task(
        task_id=task_id, kind=federation_pb2.TASK_KIND_FIT, round=1, model_version=version, model_sha256=connection.sha256,
        deadline_in_ms=deadline_ms, config=federation_pb2.RoundConfig(**{**settings, **config}),
    )


def test_a_vehicle_reports_the_steps_it_ran_also_when_its_budget_stops_it(tmp_path: Path) -> None:
    windows = walker_windows(200, seed=3)
    connection = _RecordingConnection(_model().state_dict())
    provider = GivenWindows("walkers", tuple(windows), tuple(windows[:4]))
    full_steps = 2 * math.ceil(len(windows) / 4)
    fast = VehicleAgent(ClientConfig(insecure=True, state_dir=tmp_path / "fast"), provider, connection, threading.Event())
    fast._handle(_fit_task("full", connection, deadline_ms=600_000))
    slow_config = ClientConfig(insecure=True, state_dir=tmp_path / "slow", slowdown=20.0)
    slow = VehicleAgent(slow_config, provider, connection, threading.Event())
    slow._handle(_fit_task("partial", connection, deadline_ms=3_000))
    full, partial = connection.updates
    assert full.local_steps == full_steps and full.metrics["budget_exhausted"] == 0.0
    assert 0 < partial.local_steps < full_steps and partial.metrics["budget_exhausted"] == 1.0
    assert partial.local_steps == round(partial.metrics["epochs_completed"] * full_steps / 2)


def test_a_vehicle_sends_top_k_deltas_carrying_its_residual(tmp_path: Path) -> None:
    connection = _RecordingConnection(_model().state_dict())
    provider = GivenWindows("walkers", tuple(WINDOWS), tuple(WINDOWS[:4]))
    topk = dict(update_encoding=tensor_pb2.ENCODING_TOPK_SPARSE, topk_fraction=0.05)
    sent: dict[bool, list[dict[str, torch.Tensor]]] = {}
    for feedback in (True, False):
        agent = VehicleAgent(ClientConfig(insecure=True, state_dir=tmp_path / str(feedback)), provider, connection, threading.Event())
        for attempt, version in enumerate((1, 1, 2)):  # version 1 twice: a retried round; then the next model
            agent._handle(_fit_task(f"{feedback}-{attempt}", connection, 600_000, version, topk_error_feedback=feedback, **topk))
        sent[feedback] = [decode_state(update.tensors) for update in connection.updates[-3:]]

    def same(first: dict[str, torch.Tensor], second: dict[str, torch.Tensor]) -> bool:
        return all(torch.equal(first[name], second[name]) for name in first)

    # every attempt trains the same delta; the first carries no residual, nor does the retry of version 1 (its
    # failed attempt started from none); version 2 carries what top-k left out on version 1
    assert same(sent[True][0], sent[False][0]) and same(sent[True][1], sent[False][1])
    assert not same(sent[True][2], sent[False][2])
    for name, tensor in sent[True][2].items():
        assert int((tensor != 0).sum()) <= max(1, math.ceil(0.05 * tensor.numel())), name


def test_a_vehicle_sends_tensors_up_to_the_task_s_dense_limit_whole(tmp_path: Path) -> None:
    connection = _RecordingConnection(_model().state_dict())
    provider = GivenWindows("walkers", tuple(WINDOWS), tuple(WINDOWS[:4]))
    sizes = {name: tensor.numel() for name, tensor in _model().state_dict().items()}
    limit = sorted(sizes.values())[len(sizes) // 2]  # about half the tensors go whole
    agent = VehicleAgent(ClientConfig(insecure=True, state_dir=tmp_path), provider, connection, threading.Event())
    agent._handle(_fit_task("dense", connection, 600_000, update_encoding=tensor_pb2.ENCODING_TOPK_SPARSE,
                            topk_fraction=0.05, topk_dense_max_values=limit))
    encodings = {message.name: message.encoding for message in connection.updates[-1].tensors}
    assert {name for name, encoding in encodings.items() if encoding == tensor_pb2.ENCODING_RAW} == {
        name for name, size in sizes.items() if size <= limit}
    assert tensor_pb2.ENCODING_TOPK_SPARSE in encodings.values()


@pytest.mark.parametrize("decoupled", [False, True])
def test_a_vehicle_trains_with_the_proximal_mode_its_task_names(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, decoupled: bool
) -> None:
    import fedvru.client.agent as agent_module

    configs: list[LocalTrainingConfig] = []
    real_compute_update = agent_module.compute_update

    def recording_compute_update(model, windows, config, **kwargs):  # type: ignore[no-untyped-def]
        configs.append(config)
        return real_compute_update(model, windows, config, **kwargs)

    monkeypatch.setattr(agent_module, "compute_update", recording_compute_update)
    connection = _RecordingConnection(_model().state_dict())
    provider = GivenWindows("walkers", tuple(WINDOWS), tuple(WINDOWS[:4]))
    agent = VehicleAgent(ClientConfig(insecure=True, state_dir=tmp_path), provider, connection, threading.Event())
    agent._handle(_fit_task("prox", connection, 600_000, proximal_mu=0.5, proximal_decoupled=decoupled))
    assert [(c.proximal_mu, c.proximal_mode) for c in configs] == [(0.5, "decoupled" if decoupled else "coupled")]
    assert len(connection.updates) == 1
