"""The vehicle agent: register, long-poll for tasks, train or evaluate locally, report back.

Each round takes the provider's windows as they are then, so a vehicle that keeps perceiving
trains on what it has seen so far; when their number changes the vehicle registers again with
the new counts (the server weighs an update by them and refuses more than were registered).
Only model updates and aggregate metrics leave the vehicle; its trajectories never do, nor do its
local optimiser's buffers or its top-k residual, which stay in its memory between rounds.
"""

from __future__ import annotations

import json
import logging
import random
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import torch

from fedvru.client.config import ClientConfig
from fedvru.client.connection import FederationConnection, RefusalScope, ServerRefused, Stopped
from fedvru.client.error_feedback import TopkErrorFeedback
from fedvru.common.codec import decode_state, encode_state, state_sha256
from fedvru.common.data.datasets import DatasetProvider
from fedvru.common.files import atomic_write
from fedvru.common.models.registry import TrajectoryModel, build_model
from fedvru.common.training.privacy import private_update
from fedvru.common.retry_policy import heartbeat_due_in_s
from fedvru.common.training.local import ClientOptimizerName, LocalTrainingConfig, OptimizerMemory, compute_update, evaluate
from fedvru.common.data.windows import SceneWindow
from fedvru.proto import federation_pb2, tensor_pb2

log = logging.getLogger(__name__)

CLIENT_ID_FILE = "client_id"
CLIENT_OPTIMIZER_OF_PROTO: dict[int, ClientOptimizerName] = {
    federation_pb2.CLIENT_OPTIMIZER_UNSPECIFIED: "adam",  # a server from before the field: Adam, as vehicles then ran
    federation_pb2.CLIENT_OPTIMIZER_ADAM: "adam",
    federation_pb2.CLIENT_OPTIMIZER_SGD: "sgd",
    federation_pb2.CLIENT_OPTIMIZER_RMSPROP: "rmsprop",
}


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
    """Parse a received ModelState and check that it is the version the task names."""
    message = tensor_pb2.ModelState.FromString(payload)
    state = decode_state(message.tensors)
    digest = state_sha256(state)
    if message.version != expected_version or digest != expected_sha256:
        raise ValueError(
            f"received model v{message.version} sha256 {digest[:12]} is not the task's v{expected_version} "
            f"sha256 {expected_sha256[:12]}"
        )
    return GlobalModel(message.version, digest, message.model_name, message.model_hparams_json, state)


class VehicleAgent:
    """Runs one vehicle's side of the federation until it finishes or ``stop`` is set.

    The server's normal refusals (a round closed, a model version moved on, a late or duplicate
    result) drop the task they are about; only a refusal of the vehicle itself ends ``run``.
    """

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
        # what the next task works on: the provider's windows now, taken again at every registration and task
        self._train_windows: list[SceneWindow] = provider.train_windows()
        self._test_windows: list[SceneWindow] = provider.test_windows()
        self._registered_counts: tuple[int, int] | None = None
        self._global: GlobalModel | None = None
        self._optimizer_memory = OptimizerMemory()  # used when the server says keep_client_optimizer_state
        self._error_feedback = TopkErrorFeedback()
        self._finished_tasks: set[str] = set()
        self._heartbeat_interval_s = 0.0
        self._heartbeats_stop = threading.Event()
        # Set when a call was refused because the server does not know this client id.
        self._forgotten = threading.Event()
        self.client_id = ""
        self.rounds_trained = 0

    # -- identity -------------------------------------------------------------------

    def _id_path(self) -> Path:
        return self.config.state_dir / CLIENT_ID_FILE

    def _take_windows(self) -> tuple[int, int]:
        """The provider's windows now, and their train and test example counts."""
        self._train_windows, self._test_windows = self._provider.train_windows(), self._provider.test_windows()
        return sum(w.num_agents for w in self._train_windows), sum(w.num_agents for w in self._test_windows)

    def register(self) -> None:
        stored = self._id_path().read_text().strip() if self._id_path().exists() else ""
        counts = self._take_windows()
        response = self._connection.register(
            federation_pb2.RegisterRequest(
                client_id=stored,
                num_train_examples=counts[0],
                num_test_examples=counts[1],
                domain=self._provider.domain,
                supported_encodings=[e for e in tensor_pb2.Encoding.values() if e != tensor_pb2.ENCODING_UNSPECIFIED],
            )
        )
        if response.client_id != stored:
            self.config.state_dir.mkdir(parents=True, exist_ok=True)
            atomic_write(self._id_path(), response.client_id.encode())
        self.client_id = response.client_id
        self._registered_counts = counts
        self._heartbeat_interval_s = max(0.1, response.heartbeat_interval_ms / 1000.0)
        log.info("registered as %s with %s", self.client_id, self._connection.address)

    def _heartbeats(self) -> None:
        """Beat after each interval of quiet until ``run`` ends (so only while training, in practice); a refusal
        naming an unknown client id makes the main loop register again."""
        while True:
            if self._heartbeats_stop.wait(heartbeat_due_in_s(self._heartbeat_interval_s, self._connection.quiet_for_s())):
                return
            if heartbeat_due_in_s(self._heartbeat_interval_s, self._connection.quiet_for_s()) > 0:
                continue  # heard from, or pulling, meanwhile
            try:
                self._connection.heartbeat(self.client_id)
            except ServerRefused as refusal:
                log.debug("heartbeat refused: %s", refusal)
                if refusal.scope is RefusalScope.CLIENT_ID:
                    self._forgotten.set()

    # -- main loop ------------------------------------------------------------------

    def run(self) -> None:
        """Take part until the federation finishes or ``stop`` is set.

        Raises ServerRefused when the server refuses the vehicle itself or its registration.
        The heartbeat thread is stopped and joined (after its beat in flight, if any) before this
        returns, so no thread is inside a gRPC call when the caller closes the channel, and none
        outlives the agent: a thread that dropped the agent's last reference while the interpreter
        finalised freed its tensors there, and torch's deleter, taking the GIL, aborted the process
        (exit 134).
        """
        heartbeats = threading.Thread(target=self._heartbeats, name="fedvru-heartbeat")
        try:
            self.register()
            heartbeats.start()
            while not self._stop.is_set():
                if self.take_part():
                    log.info("federation finished after %d rounds trained here", self.rounds_trained)
                    return
        except Stopped:
            log.info("stopped")
        finally:
            self._heartbeats_stop.set()
            if heartbeats.is_alive():
                heartbeats.join()

    def take_part(self) -> bool:
        """Pull one task and do it (registering again first if the server forgot this client id or the vehicle's
        data changed); True once the federation has finished."""
        if self._forgotten.is_set():
            self._forgotten.clear()
            log.warning("the server does not know client id %s; registering again", self.client_id)
            self.register()
        elif (counts := self._take_windows()) != self._registered_counts:
            log.info("the vehicle's data changed to %d train / %d test examples; registering them", *counts)
            self.register()
        task: federation_pb2.Task | None = None
        try:
            response = self._connection.pull_task(self.client_id, self.config.long_poll_s)
            if response.federation_finished:
                return True
            if not response.HasField("task"):
                self._stop.wait(response.retry_after_ms / 1000.0)
                return False
            task = response.task
            self._handle(task)
        except ServerRefused as refusal:
            self._carry_on(refusal, task)
        return False

    def _carry_on(self, refusal: ServerRefused, task: federation_pb2.Task | None) -> None:
        """Drop the task a refusal was about, and register again if the server forgot this client id.

        A refusal of the vehicle itself (its credentials) is raised: no retry can help it.
        """
        if refusal.scope is RefusalScope.VEHICLE:
            raise refusal
        if task is not None:
            self._finished_tasks.add(task.task_id)
            log.warning("round %d: dropped task %s, refused by the server: %s", task.round, task.task_id, refusal)
        elif refusal.scope is RefusalScope.TASK:
            # a refused pull: pull again no sooner than the long poll would have ended, not in a tight loop
            log.warning("the server refused a task pull: %s", refusal)
            self._stop.wait(self.config.long_poll_s)
        if refusal.scope is RefusalScope.CLIENT_ID:
            self._forgotten.set()

    def _handle(self, task: federation_pb2.Task) -> None:
        received_at = time.monotonic()
        if task.task_id in self._finished_tasks:
            self._stop.wait(task.deadline_in_ms / 1000.0)
            return
        if task.kind == federation_pb2.TASK_KIND_FIT and self._rng.random() < self.config.dropout_probability:
            log.info("dropping task %s of round %d (simulated dropout)", task.task_id, task.round)
            self._finished_tasks.add(task.task_id)
            return
        model = self._global_model(task)
        if task.kind == federation_pb2.TASK_KIND_FIT:
            self._fit(task, model, received_at)
        elif task.kind == federation_pb2.TASK_KIND_EVALUATE:
            self._evaluate(task, model)
        else:
            log.warning("ignoring task %s of unknown kind %d", task.task_id, task.kind)
            self._finished_tasks.add(task.task_id)

    def _global_model(self, task: federation_pb2.Task) -> GlobalModel:
        """The task's model: inline in the task when it fits in one chunk, else downloaded."""
        if self._global is None or self._global.version != task.model_version:
            payload = task.model_payload or self._connection.download_model(self.client_id, task.model_version)
            self._global = decode_model_payload(payload, task.model_version, task.model_sha256)
        return self._global

    def _fit(self, task: federation_pb2.Task, global_model: GlobalModel, received_at: float) -> None:
        settings = task.config
        budget_s = task.deadline_in_ms / 1000.0 * self.config.time_budget_fraction - (time.monotonic() - received_at)
        send_delta = settings.update_kind != tensor_pb2.UPDATE_KIND_FULL
        optimizer = CLIENT_OPTIMIZER_OF_PROTO.get(settings.client_optimizer)
        if optimizer is None:
            log.warning("round %d: dropped task %s: unknown client optimizer %d", task.round, task.task_id, settings.client_optimizer)
            self._finished_tasks.add(task.task_id)
            return
        if not self._train_windows:
            log.info("round %d: no training window seen yet; nothing sent", task.round)
            self._finished_tasks.add(task.task_id)
            return
        if not settings.keep_client_optimizer_state:
            self._optimizer_memory = OptimizerMemory()
        local = compute_update(
            global_model.instantiate(),
            self._train_windows,
            LocalTrainingConfig(
                epochs=max(1, settings.local_epochs),
                batch_size=max(1, settings.batch_size),
                learning_rate=settings.learning_rate,
                proximal_mu=settings.proximal_mu,
                proximal_mode="decoupled" if settings.proximal_decoupled else "coupled",
                time_budget_s=max(0.0, budget_s),
                seed=self.config.train_seed * 100_003 + task.round,
                slowdown=self.config.slowdown,
                optimizer=optimizer,
            ),
            send_delta=send_delta,
            optimizer_memory=self._optimizer_memory if settings.keep_client_optimizer_state else None,
        )
        result = local.result
        if result.local_steps == 0:
            log.warning("round %d: the time budget of %.1f s allowed no training step; nothing sent", task.round, budget_s)
            self._finished_tasks.add(task.task_id)
            return
        topk_fraction = settings.topk_fraction or 0.01
        # DP: clipped (and in distributed mode noised) here, before anything leaves the vehicle
        sent = local.tensors
        if settings.dp_clip_norm > 0:
            sent = private_update(local.tensors, settings.dp_clip_norm, settings.dp_noise_stddev)
        if settings.topk_error_feedback and send_delta and settings.update_encoding == tensor_pb2.ENCODING_TOPK_SPARSE:
            tensors = self._error_feedback.encode(sent, task.model_version, topk_fraction, settings.topk_dense_max_values)
        else:
            self._error_feedback.reset()
            tensors = encode_state(
                sent, settings.update_encoding, topk_fraction=topk_fraction, topk_dense_max_values=settings.topk_dense_max_values
            )
        update = tensor_pb2.ModelUpdate(
            round=task.round,
            task_id=task.task_id,
            base_model_version=task.model_version,
            kind=tensor_pb2.UPDATE_KIND_DELTA if send_delta else tensor_pb2.UPDATE_KIND_FULL,
            tensors=tensors,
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
        except ServerRefused:
            self._error_feedback.refused()
            raise
        self.rounds_trained += 1
        log.info(
            "round %d: sent %d steps (%.2f epochs, loss %.4f%s)",
            task.round, result.local_steps, result.epochs_completed, result.mean_loss,
            ", partial" if result.budget_exhausted else "",
        )
        self._finished_tasks.add(task.task_id)

    def _evaluate(self, task: federation_pb2.Task, global_model: GlobalModel) -> None:
        if not self._test_windows:
            log.info("round %d: no test window seen yet; no evaluation sent", task.round)
            self._finished_tasks.add(task.task_id)
            return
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
        self._connection.report_evaluation(report)
        self._finished_tasks.add(task.task_id)
