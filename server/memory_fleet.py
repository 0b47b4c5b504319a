"""A fleet in one process: the real vehicle code and the real round driver, with no network between.

Each virtual vehicle is a :class:`~fedvru.client.agent.VehicleAgent`, the code a real vehicle
runs, whose connection calls the :class:`~fedvru.server.service.FederationService` directly
instead of over gRPC; the server side is the same service, store, strategy and
:class:`~fedvru.server.driver.RoundDriver` as ``fedvru server``. So a simulation or a benchmark
measures what the server runs: sampling, over-selection, deadlines, quorum, retries, validation,
journaling and evaluation included.

A waiting virtual vehicle is a subscription, not a thread: when the driver publishes a task for
it, the vehicle is queued for one of a few worker threads, which is what lets thousands of
virtual vehicles take part on one machine. Nothing runs per vehicle but its own tasks: a
subscription counts as a held pull, alive without heartbeats (``FleetRegistry.hold``).
"""

from __future__ import annotations

import logging
import queue
import random
import tempfile
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TypeVar

from fedvru.client.agent import CLIENT_ID_FILE, VehicleAgent
from fedvru.client.config import ClientConfig
from fedvru.client.connection import ServerRefused
from fedvru.common.data.datasets import DatasetProvider
from fedvru.proto import federation_pb2
from fedvru.server.app import create_service, initial_model_state
from fedvru.server.config import ServerConfig
from fedvru.server.driver import RoundDriver
from fedvru.server.errors import RequestRejected
from fedvru.server.messages import pull_response
from fedvru.server.service import EvaluationReport, FederationService, ModelVersion
from fedvru.server.store import ClientRecord
from fedvru.server.telemetry import ServerTelemetry
from fedvru.server.transport import STATUS_OF_KIND

log = logging.getLogger(__name__)

R = TypeVar("R")


class DirectConnection:
    """A vehicle's calls straight into the service: the interface of FederationConnection, in process.

    Refusals come back as the same ``ServerRefused`` (status code, reason label) a gRPC vehicle
    gets, so the vehicle code takes the same decisions. A pull never waits: the fleet wakes a
    vehicle when there is something for it.
    """

    address = "in-memory"

    def __init__(self, service: FederationService) -> None:
        self._service = service

    @staticmethod
    def _call(function: Callable[..., R], *args: object) -> R:
        try:
            return function(*args)
        except RequestRejected as error:
            raise ServerRefused(STATUS_OF_KIND[error.kind], error.message, error.reason) from None

    def register(self, request: federation_pb2.RegisterRequest) -> federation_pb2.RegisterResponse:
        record = ClientRecord(
            request.client_id, request.num_train_examples, request.num_test_examples, request.domain,
            tuple(request.supported_encodings),
        )
        client_id = self._call(self._service.register, record)
        interval_ms = int(self._service.config.heartbeat_interval_s * 1000)
        return federation_pb2.RegisterResponse(client_id=client_id, heartbeat_interval_ms=interval_ms)

    def heartbeat(self, client_id: str) -> None:
        self._call(self._service.heartbeat, client_id)

    def pull_task(self, client_id: str, max_wait_s: float) -> federation_pb2.PullTaskResponse:
        result = self._call(self._service.poll_task, client_id)
        response = pull_response(result) if result is not None else federation_pb2.PullTaskResponse()
        return response  # an empty answer carries retry_after_ms 0: the vehicle goes back to waiting at once

    def download_model(self, client_id: str, version: int) -> bytes:
        return self._call(self._service.model_payload, client_id, version)

    def upload_update(self, client_id: str, task_id: str, payload: bytes) -> federation_pb2.UploadResponse:
        self._call(self._service.submit_update, client_id, task_id, payload)
        return federation_pb2.UploadResponse(accepted=True, detail=f"task {task_id} accepted")

    def report_evaluation(self, report: federation_pb2.EvaluationReport) -> None:
        self._call(
            self._service.report_evaluation,
            EvaluationReport(
                report.client_id, report.task_id, report.round, report.num_examples, report.ade_m, report.fde_m, report.loss
            ),
        )

    def close(self) -> None:
        """Nothing to release: there is no channel."""


@dataclass(frozen=True)
class VirtualVehicle:
    """One simulated vehicle: its id, its local data and how it behaves."""

    vehicle_id: str
    provider: DatasetProvider
    train_seed: int = 0
    slowdown: float = 1.0
    dropout_probability: float = 0.0


class InMemoryFleet:
    """Virtual vehicles served by a few worker threads, woken by the tasks the driver publishes."""

    def __init__(self, service: FederationService, vehicles: Sequence[VirtualVehicle], state_dir: Path, workers: int = 1) -> None:
        self._service = service
        self._stop = threading.Event()
        self._ready: queue.SimpleQueue[VehicleAgent | None] = queue.SimpleQueue()
        self._agents: list[VehicleAgent] = []
        connection = DirectConnection(service)
        for vehicle in vehicles:
            vehicle_dir = state_dir / vehicle.vehicle_id
            vehicle_dir.mkdir(parents=True, exist_ok=True)
            # stable ids: reproducible sampling (a plain write: a scratch file needs no fsyncs)
            (vehicle_dir / CLIENT_ID_FILE).write_text(vehicle.vehicle_id)
            config = ClientConfig(
                insecure=True, state_dir=vehicle_dir, train_seed=vehicle.train_seed, slowdown=vehicle.slowdown,
                dropout_probability=vehicle.dropout_probability,
            )
            rng = random.Random(f"fedvru-virtual-vehicle:{vehicle.vehicle_id}:{vehicle.train_seed}")
            self._agents.append(VehicleAgent(config, vehicle.provider, connection, self._stop, rng))
        self._workers = [
            threading.Thread(target=self._work, name=f"fedvru-virtual-{index}", daemon=True) for index in range(max(1, workers))
        ]

    def start(self) -> None:
        for agent in self._agents:
            agent.register()
            self._service.subscribe(agent.client_id, lambda agent=agent: self._ready.put(agent))
        for worker in self._workers:
            worker.start()

    def _work(self) -> None:
        while (agent := self._ready.get()) is not None:
            try:
                agent.take_part()
            except ServerRefused as refusal:  # a refusal of the vehicle itself: it leaves the fleet
                log.warning("virtual vehicle %s refused: %s", agent.client_id, refusal)

    def stop(self) -> None:
        self._stop.set()
        for _ in self._workers:
            self._ready.put(None)
        for thread in self._workers:
            thread.join()


@dataclass(frozen=True)
class InMemoryRun:
    history: list[dict[str, object]]
    final_model: ModelVersion


def run_in_memory(
    config: ServerConfig,
    vehicles: Sequence[VirtualVehicle],
    *,
    workers: int = 1,
    state_dir: Path | None = None,
    on_commit: Callable[[int, ModelVersion], None] | None = None,
) -> InMemoryRun:
    """Run a whole federation in this process: ``config``'s server, ``vehicles`` as its fleet.

    ``state_dir`` (default: a temporary folder) holds the server's store and the vehicles' ids;
    ``config.state_dir`` is ignored. ``on_commit(round, model)`` sees every committed model.
    """
    with tempfile.TemporaryDirectory(prefix="fedvru-in-memory-") as scratch:
        root = Path(state_dir) if state_dir is not None else Path(scratch)
        server_config = ServerConfig(**{**config.__dict__, "state_dir": root / "server", "insecure": True})
        service = create_service(server_config, ServerTelemetry(), initial_model_state(server_config))
        driver = RoundDriver(service, on_commit=on_commit)
        fleet = InMemoryFleet(service, vehicles, root / "vehicles", workers)
        fleet.start()
        try:
            driver.run(threading.Event())
        finally:
            fleet.stop()
            history = service.history()
            final = service.model
            service.store.close()
    return InMemoryRun(history, final)
