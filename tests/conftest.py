"""Shared fixtures: in-process servers on loopback and small helpers speaking the raw protocol."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
from collections.abc import Callable, Iterator
from pathlib import Path

import grpc
import numpy as np
import pytest
import torch

from fedvru.common.codec import decode_state, encode_state
from fedvru.common.data.windows import FRAME_RATE_HZ, SEQ_LEN, SceneWindow
from fedvru.proto import federation_pb2, federation_pb2_grpc, tensor_pb2
from fedvru.server.app import RunningServer, start_server
from fedvru.server.config import ServerConfig

REPO_ROOT = Path(__file__).resolve().parent.parent

# Small, fast defaults for tests; each test overrides what it is about. Plaintext and open to
# anybody on loopback, explicitly; tests/test_security.py covers TLS and authentication.
TEST_SERVER_SETTINGS: dict[str, object] = {
    "insecure": True,
    "listen_address": "127.0.0.1:0",
    "metrics_port": 0,
    "num_rounds": 0,
    "min_available_clients": 1,
    "min_fit_clients": 1,
    "min_fit_results": 1,
    "round_timeout_s": 10.0,
    "eval_every": 0,
    "heartbeat_interval_s": 5.0,
    "max_long_poll_s": 2.0,
    "model_hparams_json": '{"hidden_dim": 16, "embedding_dim": 8}',
}


@pytest.fixture(autouse=True)
def single_intra_op_thread() -> Iterator[None]:
    """Tests must survive a busy 2-core machine, where competing OpenMP thread pools slow steps 100-fold."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def walker_windows(num_windows: int, seed: int, max_agents: int = 5, noise_m: float = 0.05) -> list[SceneWindow]:
    """Windows of noisy constant-velocity walkers (0.5–2 m/s, any heading), 1..max_agents per window."""
    rng = np.random.default_rng(seed)
    times_s = np.arange(SEQ_LEN)[None, :, None] / FRAME_RATE_HZ
    windows = []
    for index in range(num_windows):
        num_agents = int(rng.integers(1, max_agents + 1))
        heading_rad = rng.uniform(0, 2 * np.pi, num_agents)
        velocity_mps = rng.uniform(0.5, 2.0, (num_agents, 1)) * np.stack([np.cos(heading_rad), np.sin(heading_rad)], -1)
        start_m = rng.uniform(-20, 20, (num_agents, 1, 2))
        positions_m = start_m + velocity_mps[:, None, :] * times_s + rng.normal(0, noise_m, (num_agents, SEQ_LEN, 2))
        windows.append(
            SceneWindow(
                scene="walkers",
                start_frame=float(index * 10),
                agent_ids=np.arange(num_agents, dtype=np.int64),
                positions_m=positions_m.astype(np.float32),
            )
        )
    return windows


def datasets_root() -> Path:
    return Path(os.environ.get("FEDVRU_DATASETS", REPO_ROOT.parent / "shared" / "datasets"))


def models_root() -> Path:
    return Path(os.environ.get("FEDVRU_MODELS", REPO_ROOT.parent / "shared" / "models"))


@pytest.fixture
def make_server(tmp_path: Path) -> Iterator[Callable[..., RunningServer]]:
    """Start in-process servers (state in tmp_path/state unless given); all stopped afterwards."""
    servers: list[RunningServer] = []

    def factory(**overrides: object) -> RunningServer:
        settings = {**TEST_SERVER_SETTINGS, "state_dir": tmp_path / "state", **overrides}
        server = start_server(ServerConfig(**settings))
        servers.append(server)
        return server

    yield factory
    for server in servers:
        server.stop(0)


class RawClient:
    """A test client speaking the protocol directly, so tests can send anything."""

    def __init__(self, port: int, credentials: grpc.ChannelCredentials | None = None) -> None:
        address = f"127.0.0.1:{port}"
        self.channel = grpc.insecure_channel(address) if credentials is None else grpc.secure_channel(address, credentials)
        self.stub = federation_pb2_grpc.FederationStub(self.channel)
        self.client_id = ""

    def register(self, num_train: int = 100, num_test: int = 50, client_id: str = "") -> str:
        response = self.stub.Register(
            federation_pb2.RegisterRequest(
                client_id=client_id, num_train_examples=num_train, num_test_examples=num_test, domain="test"
            ),
            timeout=5,
        )
        self.client_id = response.client_id
        return self.client_id

    def pull(self, max_wait_s: float = 5.0) -> federation_pb2.PullTaskResponse:
        return self.stub.PullTask(
            federation_pb2.PullTaskRequest(client_id=self.client_id, max_wait_ms=int(max_wait_s * 1000)), timeout=30
        )

    def pull_task(self, max_wait_s: float = 10.0) -> federation_pb2.Task:
        response = self.pull(max_wait_s)
        assert response.HasField("task"), "expected a task"
        return response.task

    def download(self, version: int) -> dict[str, torch.Tensor]:
        chunks = self.stub.DownloadModel(
            federation_pb2.DownloadModelRequest(client_id=self.client_id, version=version), timeout=10
        )
        payload = b"".join(chunk.data for chunk in chunks)
        return decode_state(tensor_pb2.ModelState.FromString(payload).tensors)

    def upload_bytes(self, task_id: str, payload: bytes, chunk_bytes: int = 1 << 16) -> federation_pb2.UploadResponse:
        def chunks() -> Iterator[federation_pb2.UpdateChunk]:
            yield federation_pb2.UpdateChunk(
                header=federation_pb2.UpdateHeader(client_id=self.client_id, task_id=task_id, total_bytes=len(payload))
            )
            for start in range(0, len(payload), chunk_bytes):
                yield federation_pb2.UpdateChunk(data=payload[start : start + chunk_bytes])

        return self.stub.UploadUpdate(chunks(), timeout=10)

    def upload_delta(
        self,
        task: federation_pb2.Task,
        delta: dict[str, torch.Tensor],
        num_examples: int = 10,
        encoding: int = tensor_pb2.ENCODING_RAW,
        **fields: object,
    ) -> federation_pb2.UploadResponse:
        update = update_message(task, delta, num_examples, encoding, **fields)
        return self.upload_bytes(task.task_id, update.SerializeToString())

    def close(self) -> None:
        self.channel.close()


def update_message(
    task: federation_pb2.Task,
    delta: dict[str, torch.Tensor],
    num_examples: int = 10,
    encoding: int = tensor_pb2.ENCODING_RAW,
    **fields: object,
) -> tensor_pb2.ModelUpdate:
    values = {
        "round": task.round,
        "task_id": task.task_id,
        "base_model_version": task.model_version,
        "kind": tensor_pb2.UPDATE_KIND_DELTA,
        "tensors": encode_state(delta, encoding),
        "num_examples": num_examples,
        "local_steps": 1,
        **fields,
    }
    return tensor_pb2.ModelUpdate(**values)


@pytest.fixture
def raw_client() -> Iterator[Callable[..., RawClient]]:
    """RawClient(port) is plaintext; pass channel credentials for a TLS server."""
    clients: list[RawClient] = []

    def factory(port: int, credentials: grpc.ChannelCredentials | None = None) -> RawClient:
        client = RawClient(port, credentials)
        clients.append(client)
        return client

    yield factory
    for client in clients:
        client.close()


def metric(server: RunningServer, name: str, **labels: str) -> float:
    value = server.telemetry.registry.get_sample_value(name, labels or None)
    return 0.0 if value is None else value


def fedvru_process(
    args: list[str], log_path: Path, preexec_fn: Callable[[], object] | None = None, **env: str
) -> subprocess.Popen:
    """Start ``python -m fedvru.<role>`` as a real separate process, logging to a file."""
    handle = log_path.open("w")
    process = subprocess.Popen(
        [sys.executable, "-m", *args], stdout=handle, stderr=subprocess.STDOUT, env={**os.environ, **env},
        preexec_fn=preexec_fn,
    )
    handle.close()
    return process


@pytest.fixture
def unused_tcp_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return int(probe.getsockname()[1])
