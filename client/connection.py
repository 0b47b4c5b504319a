"""The client's side of the wire: stubs, chunked streams, and retries with backoff.

Every call that fails for a network reason (server down, restarting, unreachable) is retried
with exponential backoff and full jitter, so a fleet does not stampede a restarted server.
Refusals (a status that says the request itself is wrong) are raised as ``ServerRefused``,
classified once, here, by what they are about: the task, the client id or the vehicle.
"""

from __future__ import annotations

import enum
import logging
import random
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any, TypeVar

import grpc

from fedvru.client.security import ChannelSecurity
from fedvru.common.codec import split_bytes
from fedvru.common.retry_policy import REASON_METADATA, grpc_reconnect_options
from fedvru.proto import federation_pb2, federation_pb2_grpc

log = logging.getLogger(__name__)

RETRYABLE_CODES = frozenset(
    {grpc.StatusCode.UNAVAILABLE, grpc.StatusCode.DEADLINE_EXCEEDED, grpc.StatusCode.CANCELLED, grpc.StatusCode.ABORTED}
)
GRPC_MESSAGE_LIMIT_BYTES = 16 << 20
# While the server stays unreachable, warn at its first failure and then at most this often.
UNREACHABLE_WARNING_INTERVAL_S = 30.0

R = TypeVar("R")


def _interruptible(method: Any, request: Any, timeout_s: float) -> Any:
    """A call with a single response, made through its future and cancelled if the caller is interrupted.

    A signal's KeyboardInterrupt raised inside gRPC's blocking call path can leave the call's
    state held, and ``Channel.close()`` then deadlocks (grpc/grpc#19973): a vehicle told to stop
    (SIGINT, SIGTERM) would never exit. Waiting on the future is interruptible, and the call is
    cancelled before the exception travels on. Failures raise the call itself, a ``grpc.RpcError``.
    """
    future = method.future(request, timeout=timeout_s)
    try:
        return future.result()
    except BaseException:
        future.cancel()
        raise


class RefusalScope(enum.Enum):
    """What a refusal is about, which decides what the vehicle does next."""

    TASK = "task"  # the task, its round or its result is over or unacceptable: drop the task, pull the next
    CLIENT_ID = "client_id"  # the server does not know this client id: register again
    VEHICLE = "vehicle"  # the vehicle's own credentials or identity: no retry can help, it stops


# Reasons naming the client id or the vehicle; every other reason is about a task. Every
# UNAUTHENTICATED refusal (missing, unknown or revoked credentials) is about the vehicle, whatever its label.
SCOPE_OF_REASON = {"unknown_client": RefusalScope.CLIENT_ID, "wrong_vehicle": RefusalScope.VEHICLE}
# A server that sends no reason: NOT_FOUND may be an unknown client id or a task's model version;
# registering again is harmless and covers both.
SCOPE_OF_CODE = {grpc.StatusCode.PERMISSION_DENIED: RefusalScope.VEHICLE, grpc.StatusCode.NOT_FOUND: RefusalScope.CLIENT_ID}


def refusal_scope(code: grpc.StatusCode, reason: str) -> RefusalScope:
    """Classify a refusal by its reason label, or by its status code when the server sent none."""
    if code is grpc.StatusCode.UNAUTHENTICATED:
        return RefusalScope.VEHICLE
    if reason:
        return SCOPE_OF_REASON.get(reason, RefusalScope.TASK)
    return SCOPE_OF_CODE.get(code, RefusalScope.TASK)


class ServerRefused(Exception):
    """The server answered with a non-retryable status.

    ``code``, ``reason`` (the ``fedvru-reason`` label, "" if none came) and ``details`` say why;
    ``scope`` says what the refusal is about.
    """

    def __init__(self, code: grpc.StatusCode, details: str, reason: str = "") -> None:
        super().__init__(f"{code.name}{f' ({reason})' if reason else ''}: {details}")
        self.code = code
        self.details = details
        self.reason = reason
        self.scope = refusal_scope(code, reason)


class Stopped(Exception):
    """The agent was asked to stop while waiting to retry."""


def _raise_if_refused(error: grpc.RpcError) -> None:
    """Raise ServerRefused unless ``error`` is a network failure worth retrying."""
    code = error.code()
    if code not in RETRYABLE_CODES:
        reason = next((value for key, value in error.trailing_metadata() or () if key == REASON_METADATA), "")
        raise ServerRefused(code, error.details() or "", reason) from None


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
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        """``security`` None is a plaintext channel, for servers explicitly started ``insecure`` on loopback.

        gRPC's own reconnect backoff is bounded by ``backoff``'s: its default grows to 120 s.
        """
        options = [
            ("grpc.max_receive_message_length", GRPC_MESSAGE_LIMIT_BYTES),
            ("grpc.max_send_message_length", GRPC_MESSAGE_LIMIT_BYTES),
            *grpc_reconnect_options(backoff.initial_s, backoff.max_s),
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
        self._clock = clock
        self._next_unreachable_warning_s = 0.0
        # When a call last ended and whether a task pull is open: the heartbeat thread reads them.
        self._contact_lock = threading.Lock()
        self._last_call_end_s = clock()
        self._pull_open = False
        self.address = address

    def close(self) -> None:
        self._channel.close()

    def quiet_for_s(self) -> float:
        """Seconds since a call to the server last ended; 0 while a task pull is open (the server holds it as alive)."""
        with self._contact_lock:
            return 0.0 if self._pull_open else max(0.0, self._clock() - self._last_call_end_s)

    def _attempt(self, call: Callable[[], R], *, pull: bool = False) -> R:
        """One call, noting when it ended (answered or not)."""
        if pull:
            with self._contact_lock:
                self._pull_open = True
        try:
            return call()
        finally:
            with self._contact_lock:
                self._last_call_end_s = self._clock()
                if pull:
                    self._pull_open = False

    def _with_retries(self, what: str, call: Callable[[], R], *, pull: bool = False) -> R:
        while True:
            if self._stop.is_set():
                raise Stopped()
            try:
                result = self._attempt(call, pull=pull)
            except grpc.RpcError as error:
                _raise_if_refused(error)
                self._wait_to_retry(what, error)
                continue
            if self._backoff.attempt:
                log.info("reached the server at %s again after %d failed attempts", self.address, self._backoff.attempt)
                self._backoff.reset()
            return result

    def _wait_to_retry(self, what: str, error: grpc.RpcError) -> None:
        """Sleep one backoff delay, saying so at WARNING on an outage's first failure and every ~30 s after."""
        delay_s = self._backoff.next_delay_s()
        now_s = self._clock()
        level = logging.DEBUG
        if self._backoff.attempt == 1 or now_s >= self._next_unreachable_warning_s:
            level = logging.WARNING
            self._next_unreachable_warning_s = now_s + UNREACHABLE_WARNING_INTERVAL_S
        log.log(
            level,
            "cannot reach the server at %s for %s (%s: %s); attempt %d, retrying in %.1f s",
            self.address, what, error.code().name, error.details(), self._backoff.attempt, delay_s,
        )
        if self._stop.wait(delay_s):
            raise Stopped() from None

    def register(self, request: federation_pb2.RegisterRequest) -> federation_pb2.RegisterResponse:
        return self._with_retries("register", lambda: _interruptible(self._stub.Register, request, self._rpc_timeout_s))

    def heartbeat(self, client_id: str) -> None:
        """One attempt only: a missed beat is harmless and the next one comes soon.

        A refusal is raised: it may say the server no longer knows this client id.
        """
        try:
            self._attempt(
                lambda: _interruptible(
                    self._stub.Heartbeat, federation_pb2.HeartbeatRequest(client_id=client_id), self._rpc_timeout_s
                )
            )
        except grpc.RpcError as error:
            _raise_if_refused(error)
            log.debug("heartbeat failed: %s", error.code().name)

    def leave(self, client_id: str) -> None:
        _interruptible(self._stub.Leave, federation_pb2.LeaveRequest(client_id=client_id), self._rpc_timeout_s)

    def pull_task(self, client_id: str, max_wait_s: float) -> federation_pb2.PullTaskResponse:
        request = federation_pb2.PullTaskRequest(client_id=client_id, max_wait_ms=int(max_wait_s * 1000))
        return self._with_retries(
            "pull", lambda: _interruptible(self._stub.PullTask, request, max_wait_s + self._rpc_timeout_s), pull=True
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

    def upload_update(self, client_id: str, task_id: str, payload: bytes) -> federation_pb2.UploadResponse:
        """Stream the update: a header chunk, then the serialized ModelUpdate in chunks."""

        def chunks() -> Iterator[federation_pb2.UpdateChunk]:
            yield federation_pb2.UpdateChunk(
                header=federation_pb2.UpdateHeader(client_id=client_id, task_id=task_id, total_bytes=len(payload))
            )
            for part in split_bytes(payload, self._chunk_bytes):
                yield federation_pb2.UpdateChunk(data=part)

        return self._with_retries(
            f"upload of task {task_id}", lambda: _interruptible(self._stub.UploadUpdate, chunks(), self._rpc_timeout_s)
        )

    def report_evaluation(self, report: federation_pb2.EvaluationReport) -> None:
        self._with_retries(
            f"evaluation report of task {report.task_id}",
            lambda: _interruptible(self._stub.ReportEvaluation, report, self._rpc_timeout_s),
        )
