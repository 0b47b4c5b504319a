"""The client's side of the wire: stubs, chunked streams, and retries with backoff.

Every call that fails for a network reason (server down, restarting, unreachable) is retried
with exponential backoff and full jitter, so a fleet does not stampede a restarted server.
Refusals (a status that says the request itself is wrong) are raised as ``ServerRefused``.
"""

from __future__ import annotations

import logging
import random
import threading
from collections.abc import Callable, Iterator
from typing import TypeVar

import grpc

from fedvru.client.security import ChannelSecurity
from fedvru.common.codec import split_bytes
from fedvru.proto import federation_pb2, federation_pb2_grpc

log = logging.getLogger(__name__)

RETRYABLE_CODES = frozenset(
    {grpc.StatusCode.UNAVAILABLE, grpc.StatusCode.DEADLINE_EXCEEDED, grpc.StatusCode.CANCELLED, grpc.StatusCode.ABORTED}
)
GRPC_MESSAGE_LIMIT_BYTES = 16 << 20

R = TypeVar("R")


class ServerRefused(Exception):
    """The server answered with a non-retryable status; ``code`` and ``details`` say why."""

    def __init__(self, code: grpc.StatusCode, details: str) -> None:
        super().__init__(f"{code.name}: {details}")
        self.code = code
        self.details = details


class Stopped(Exception):
    """The agent was asked to stop while waiting to retry."""


class Backoff:
    """Exponential backoff with full jitter: sleep U(0, min(cap, base·2^attempt))."""

    def __init__(self, initial_s: float, max_s: float, rng: random.Random) -> None:
        self.initial_s = initial_s
        self.max_s = max_s
        self._rng = rng
        self.attempt = 0

    def next_delay_s(self) -> float:
        ceiling = min(self.max_s, self.initial_s * (2**self.attempt))
        self.attempt += 1
        return self._rng.uniform(0.0, ceiling)

    def reset(self) -> None:
        self.attempt = 0


class FederationConnection:
    """One channel to the server with retrying wrappers of every call."""

    def __init__(
        self,
        address: str,
        *,
        rpc_timeout_s: float,
        backoff: Backoff,
        stop: threading.Event,
        chunk_bytes: int,
        security: ChannelSecurity | None = None,
    ) -> None:
        """``security`` None is a plaintext channel, for servers explicitly started ``insecure`` on loopback."""
        options = [
            ("grpc.max_receive_message_length", GRPC_MESSAGE_LIMIT_BYTES),
            ("grpc.max_send_message_length", GRPC_MESSAGE_LIMIT_BYTES),
        ]
        if security is None:
            self._channel = grpc.insecure_channel(address, options=options)
        else:
            self._channel = grpc.secure_channel(address, security.credentials, options=options + security.channel_options())
        self._stub = federation_pb2_grpc.FederationStub(self._channel)
        self._rpc_timeout_s = rpc_timeout_s
        self._backoff = backoff
        self._stop = stop
        self._chunk_bytes = chunk_bytes
        self.address = address

    def close(self) -> None:
        self._channel.close()

    def _with_retries(self, what: str, call: Callable[[], R]) -> R:
        while True:
            if self._stop.is_set():
                raise Stopped()
            try:
                result = call()
            except grpc.RpcError as error:
                code = error.code()
                if code not in RETRYABLE_CODES:
                    raise ServerRefused(code, error.details() or "") from None
                delay_s = self._backoff.next_delay_s()
                log.info("%s failed (%s); retrying in %.1f s", what, code.name, delay_s)
                if self._stop.wait(delay_s):
                    raise Stopped() from None
                continue
            self._backoff.reset()
            return result

    def register(self, request: federation_pb2.RegisterRequest) -> federation_pb2.RegisterResponse:
        return self._with_retries("register", lambda: self._stub.Register(request, timeout=self._rpc_timeout_s))

    def heartbeat(self, client_id: str) -> None:
        """One attempt only: a missed beat is harmless and the next one comes soon."""
        try:
            self._stub.Heartbeat(federation_pb2.HeartbeatRequest(client_id=client_id), timeout=self._rpc_timeout_s)
        except grpc.RpcError as error:
            log.debug("heartbeat failed: %s", error.code().name)

    def leave(self, client_id: str) -> None:
        self._stub.Leave(federation_pb2.LeaveRequest(client_id=client_id), timeout=self._rpc_timeout_s)

    def pull_task(self, client_id: str, max_wait_s: float) -> federation_pb2.PullTaskResponse:
        request = federation_pb2.PullTaskRequest(client_id=client_id, max_wait_ms=int(max_wait_s * 1000))
        return self._with_retries(
            "pull", lambda: self._stub.PullTask(request, timeout=max_wait_s + self._rpc_timeout_s)
        )

    def download_model(self, client_id: str, version: int) -> bytes:
        request = federation_pb2.DownloadModelRequest(client_id=client_id, version=version)

        def download() -> bytes:
            parts: list[bytes] = []
            total = None
            for chunk in self._stub.DownloadModel(request, timeout=self._rpc_timeout_s):
                if chunk.offset != sum(len(p) for p in parts):
                    raise ServerRefused(grpc.StatusCode.DATA_LOSS, f"model chunk at offset {chunk.offset} out of order")
                total = chunk.total_bytes
                parts.append(chunk.data)
            payload = b"".join(parts)
            if total is None or len(payload) != total:
                raise ServerRefused(grpc.StatusCode.DATA_LOSS, f"model download ended at {len(payload)} of {total} bytes")
            return payload

        return self._with_retries(f"download of model v{version}", download)

    def upload_update(
        self, client_id: str, task_id: str, payload: bytes, on_sent: Callable[[], None] | None = None
    ) -> federation_pb2.UploadResponse:
        """Stream the update; ``on_sent`` is called when gRPC has taken the last chunk (before the ack)."""

        def chunks() -> Iterator[federation_pb2.UpdateChunk]:
            yield federation_pb2.UpdateChunk(
                header=federation_pb2.UpdateHeader(client_id=client_id, task_id=task_id, total_bytes=len(payload))
            )
            for part in split_bytes(payload, self._chunk_bytes):
                yield federation_pb2.UpdateChunk(data=part)
            if on_sent is not None:
                on_sent()

        return self._with_retries(
            f"upload of task {task_id}", lambda: self._stub.UploadUpdate(chunks(), timeout=self._rpc_timeout_s)
        )

    def report_evaluation(self, report: federation_pb2.EvaluationReport) -> None:
        self._with_retries(
            f"evaluation report of task {report.task_id}",
            lambda: self._stub.ReportEvaluation(report, timeout=self._rpc_timeout_s),
        )
