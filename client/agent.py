"""The vehicle agent: register, long-poll for tasks, train or evaluate locally, report back.

Only model updates and aggregate metrics leave the vehicle; its trajectories never do.
"""

from __future__ import annotations

import json
import logging
import random
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import grpc
import torch

from fedvru.client.config import ClientConfig
from fedvru.client.connection import FederationConnection, ServerRefused, Stopped
from fedvru.common.codec import decode_state, encode_state, state_sha256
from fedvru.common.datasets import DatasetProvider
from fedvru.common.files import atomic_write
from fedvru.common.models import TrajectoryModel, build_model
from fedvru.common.training import LocalTrainingConfig, compute_update, evaluate
from fedvru.common.windows import SceneWindow
from fedvru.proto import federation_pb2, tensor_pb2

log = logging.getLogger(__name__)

CLIENT_ID_FILE = "client_id"
# Codes with which the server says an upload will never be taken; the work is dropped.
FINAL_UPLOAD_CODES = frozenset(
    {grpc.StatusCode.FAILED_PRECONDITION, grpc.StatusCode.ALREADY_EXISTS, grpc.StatusCode.NOT_FOUND}
)


@dataclass(frozen=True)
class GlobalModel:
    version: int
    sha256: str
    model_name: str
    model_hparams_json: str
    state: dict[str, torch.Tensor]

    def instantiate(self) -> TrajectoryModel:
        model = build_model(self.model_name, json.loads(self.model_hparams_json))
        model.load_state_dict(self.state)
        return model


def decode_model_payload(payload: bytes, expected_version: int, expected_sha256: str) -> GlobalModel:
    """Parse a downloaded ModelState and check that it is the version the task names."""
    message = tensor_pb2.ModelState.FromString(payload)
    state = decode_state(message.tensors)
    digest = state_sha256(state)
    if message.version != expected_version or digest != expected_sha256:
        raise ValueError(
            f"downloaded model v{message.version} sha256 {digest[:12]} is not the task's v{expected_version} "
            f"sha256 {expected_sha256[:12]}"
        )
    return GlobalModel(message.version, digest, message.model_name, message.model_hparams_json, state)


class VehicleAgent:
    """Runs one vehicle's side of the federation until it finishes or ``stop`` is set."""

    def __init__(
        self,
        config: ClientConfig,
        provider: DatasetProvider,
        connection: FederationConnection,
        stop: threading.Event,
        rng: random.Random | None = None,
    ) -> None:
        self.config = config
        self._provider = provider
        self._connection = connection
        self._stop = stop
        self._rng = rng if rng is not None else random.Random()
        self._train_windows: list[SceneWindow] = provider.train_windows()
        self._test_windows: list[SceneWindow] = provider.test_windows()
        self._global: GlobalModel | None = None
        self._finished_tasks: set[str] = set()
        self.client_id = ""
        self.rounds_trained = 0

    # -- identity -------------------------------------------------------------------

    def _id_path(self) -> Path:
        return self.config.state_dir / CLIENT_ID_FILE

    def _register(self) -> None:
        stored = self._id_path().read_text().strip() if self._id_path().exists() else ""
        response = self._connection.register(
            federation_pb2.RegisterRequest(
                client_id=stored,
                num_train_examples=sum(w.num_agents for w in self._train_windows),
                num_test_examples=sum(w.num_agents for w in self._test_windows),
                domain=self._provider.domain,
                supported_encodings=[e for e in tensor_pb2.Encoding.values() if e != tensor_pb2.ENCODING_UNSPECIFIED],
            )
        )
        if response.client_id != stored:
            self.config.state_dir.mkdir(parents=True, exist_ok=True)
            atomic_write(self._id_path(), response.client_id.encode())
        self.client_id = response.client_id
        self._heartbeat_interval_s = max(0.1, response.heartbeat_interval_ms / 1000.0)
        log.info("registered as %s with %s", self.client_id, self._connection.address)

    def _heartbeats(self) -> None:
        while not self._stop.wait(self._heartbeat_interval_s):
            self._connection.heartbeat(self.client_id)

    # -- main loop ------------------------------------------------------------------

    def run(self) -> None:
        try:
            self._register()
            threading.Thread(target=self._heartbeats, name="fedvru-heartbeat", daemon=True).start()
            while not self._stop.is_set():
                try:
                    response = self._connection.pull_task(self.client_id, self.config.long_poll_s)
                except ServerRefused as refusal:
                    if refusal.code != grpc.StatusCode.NOT_FOUND:
                        raise
                    log.warning("server does not know this vehicle (%s); registering again", refusal.details)
                    self._register()
                    continue
                if response.federation_finished:
                    log.info("federation finished after %d rounds trained here", self.rounds_trained)
                    return
                if response.HasField("task"):
                    self._handle(response.task)
                else:
                    self._stop.wait(response.retry_after_ms / 1000.0)
        except Stopped:
            log.info("stopped")

    def _handle(self, task: federation_pb2.Task) -> None:
        received_at = time.monotonic()
        if task.task_id in self._finished_tasks:
            self._stop.wait(task.deadline_in_ms / 1000.0)
            return
        if task.kind == federation_pb2.TASK_KIND_FIT and self._rng.random() < self.config.dropout_probability:
            log.info("dropping task %s of round %d (simulated dropout)", task.task_id, task.round)
            self._finished_tasks.add(task.task_id)
            return
        model = self._global_model(task.model_version, task.model_sha256)
        if task.kind == federation_pb2.TASK_KIND_FIT:
            self._fit(task, model, received_at)
        elif task.kind == federation_pb2.TASK_KIND_EVALUATE:
            self._evaluate(task, model)
        else:
            log.warning("ignoring task %s of unknown kind %d", task.task_id, task.kind)
            self._finished_tasks.add(task.task_id)

    def _global_model(self, version: int, sha256: str) -> GlobalModel:
        if self._global is None or self._global.version != version:
            payload = self._connection.download_model(self.client_id, version)
            self._global = decode_model_payload(payload, version, sha256)
        return self._global

    def _fit(self, task: federation_pb2.Task, global_model: GlobalModel, received_at: float) -> None:
        settings = task.config
        budget_s = task.deadline_in_ms / 1000.0 * self.config.time_budget_fraction - (time.monotonic() - received_at)
        send_delta = settings.update_kind != tensor_pb2.UPDATE_KIND_FULL
        local = compute_update(
            global_model.instantiate(),
            self._train_windows,
            LocalTrainingConfig(
                epochs=max(1, settings.local_epochs),
                batch_size=max(1, settings.batch_size),
                learning_rate=settings.learning_rate,
                proximal_mu=settings.proximal_mu,
                time_budget_s=max(0.0, budget_s),
                seed=self.config.train_seed * 100_003 + task.round,
                slowdown=self.config.slowdown,
            ),
            send_delta=send_delta,
        )
        result = local.result
        if result.local_steps == 0:
            log.warning("round %d: the time budget of %.1f s allowed no training step; nothing sent", task.round, budget_s)
            self._finished_tasks.add(task.task_id)
            return
        update = tensor_pb2.ModelUpdate(
            round=task.round,
            task_id=task.task_id,
            base_model_version=task.model_version,
            kind=tensor_pb2.UPDATE_KIND_DELTA if send_delta else tensor_pb2.UPDATE_KIND_FULL,
            tensors=encode_state(local.tensors, settings.update_encoding, topk_fraction=settings.topk_fraction or 0.01),
            num_examples=result.num_examples,
            local_steps=result.local_steps,
            metrics={
                "train_loss": result.mean_loss,
                "epochs_completed": result.epochs_completed,
                "train_duration_s": result.duration_s,
                "budget_exhausted": float(result.budget_exhausted),
            },
        )
        try:
            self._connection.upload_update(self.client_id, task.task_id, update.SerializeToString())
            self.rounds_trained += 1
            log.info(
                "round %d: sent %d steps (%.2f epochs, loss %.4f%s)",
                task.round, result.local_steps, result.epochs_completed, result.mean_loss,
                ", partial" if result.budget_exhausted else "",
            )
        except ServerRefused as refusal:
            if refusal.code not in FINAL_UPLOAD_CODES:
                raise
            log.warning("round %d: update not taken: %s", task.round, refusal.details)
        self._finished_tasks.add(task.task_id)

    def _evaluate(self, task: federation_pb2.Task, global_model: GlobalModel) -> None:
        result = evaluate(global_model.instantiate(), self._test_windows)
        report = federation_pb2.EvaluationReport(
            client_id=self.client_id,
            task_id=task.task_id,
            round=task.round,
            num_examples=result.num_examples,
            ade_m=result.ade_m,
            fde_m=result.fde_m,
            loss=result.loss,
        )
        try:
            self._connection.report_evaluation(report)
        except ServerRefused as refusal:
            if refusal.code not in FINAL_UPLOAD_CODES:
                raise
            log.warning("round %d: evaluation not taken: %s", task.round, refusal.details)
        self._finished_tasks.add(task.task_id)
