"""gRPC transport (grpc.aio): unpack requests, call the federation service, map refusals to status codes.

Nothing here decides anything about rounds or models. Handlers are coroutines on one event
loop, so a vehicle waiting for a task holds no thread: its pull subscribes a wake-up that only a
task for that vehicle (or the end of the federation) fires. Work that blocks — disk writes,
decoding an update — runs on a bounded thread pool (``grpc_workers``); everything else (pulls,
heartbeats, downloads) is answered on the loop.

A request whose bytes do not parse is not left to gRPC's generic INTERNAL error: the
deserializers are wrapped so that the handler answers INVALID_ARGUMENT naming the message type,
and counts it.

Every Federation call is authenticated first (before its bytes are looked at): the handler
wrappers hand the ``authorization`` metadata and the verified client certificate's common name
to the ``VehicleAuthenticator`` and pass the resulting ``Caller`` to the method, which lets a
request act only as its own vehicle's client id. Doing it here rather than in a gRPC
interceptor is deliberate: an interceptor sees neither the TLS peer nor a place to hand the
identity to the method, and the health service, a servicer of its own, stays open to probes.
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import logging
from collections.abc import AsyncIterable, AsyncIterator, Callable
from concurrent.futures import Executor
from dataclasses import dataclass
from typing import Any, NoReturn, TypeVar

import grpc
from google.protobuf.message import DecodeError

from fedvru.common.codec import split_bytes
from fedvru.common.retry_policy import REASON_METADATA
from fedvru.proto import federation_pb2, federation_pb2_grpc
from fedvru.server.auth import ANYBODY, Caller, VehicleAuthenticator
from fedvru.server.errors import ErrorKind, RequestRejected
from fedvru.server.messages import pull_response
from fedvru.server.service import EvaluationReport, FederationService, PullResult
from fedvru.server.store import ClientRecord
from fedvru.server.telemetry import ServerTelemetry

log = logging.getLogger(__name__)

STATUS_OF_KIND = {
    ErrorKind.INVALID_ARGUMENT: grpc.StatusCode.INVALID_ARGUMENT,
    ErrorKind.NOT_FOUND: grpc.StatusCode.NOT_FOUND,
    ErrorKind.ALREADY_EXISTS: grpc.StatusCode.ALREADY_EXISTS,
    ErrorKind.FAILED_PRECONDITION: grpc.StatusCode.FAILED_PRECONDITION,
    ErrorKind.PERMISSION_DENIED: grpc.StatusCode.PERMISSION_DENIED,
    ErrorKind.RESOURCE_EXHAUSTED: grpc.StatusCode.RESOURCE_EXHAUSTED,
    ErrorKind.UNAUTHENTICATED: grpc.StatusCode.UNAUTHENTICATED,
}
# Refusals worth a log line: someone presenting bad credentials or acting as another vehicle.
LOGGED_KINDS = frozenset({ErrorKind.UNAUTHENTICATED, ErrorKind.PERMISSION_DENIED})
AUTHORIZATION_METADATA = "authorization"
COMMON_NAME_PROPERTY = "x509_common_name"



@dataclass(frozen=True)
class MalformedRequest:
    """Stands in for a request message whose bytes did not parse."""

    message_type: str
    detail: str


def _tolerant(deserializer: Callable[[bytes], Any] | None) -> Callable[[bytes], Any] | None:
    if deserializer is None:
        return None
    message_type = getattr(deserializer, "__self__", None)
    type_name = message_type.__name__ if isinstance(message_type, type) else "request"

    def deserialize(data: bytes) -> Any:
        try:
            return deserializer(data)
        except DecodeError as error:
            return MalformedRequest(type_name, str(error))

    return deserialize


class MalformedRequestInterceptor(grpc.aio.ServerInterceptor):
    """Let handlers see unparsable requests as ``MalformedRequest`` instead of failing inside gRPC."""

    async def intercept_service(self, continuation: Callable, handler_call_details: grpc.HandlerCallDetails) -> Any:
        handler = await continuation(handler_call_details)
        if handler is None:
            return None
        return handler._replace(request_deserializer=_tolerant(handler.request_deserializer))


def _check_parsed(request: Any) -> None:
    if isinstance(request, MalformedRequest):
        raise RequestRejected(
            ErrorKind.INVALID_ARGUMENT, "malformed_message", f"request bytes are not a valid {request.message_type} message"
        )


F = TypeVar("F", bound=Callable[..., Any])
R = TypeVar("R")


def _rpc(method: F) -> F:
    """Authenticate, call ``method(self, request, context, caller)``, map RequestRejected to a counted status."""

    @functools.wraps(method)
    async def handler(self: FederationServicer, request: Any, context: grpc.aio.ServicerContext) -> Any:
        try:
            return await method(self, request, context, self._admit(request, context))
        except RequestRejected as error:
            await self._refuse(method.__name__, error, context)

    return handler  # type: ignore[return-value]


def _streaming_rpc(method: F) -> F:
    """``_rpc`` for handlers that yield their responses."""

    @functools.wraps(method)
    async def handler(self: FederationServicer, request: Any, context: grpc.aio.ServicerContext) -> AsyncIterator[Any]:
        try:
            async for response in method(self, request, context, self._admit(request, context)):
                yield response
        except RequestRejected as error:
            await self._refuse(method.__name__, error, context)

    return handler  # type: ignore[return-value]


async def assemble_upload(
    chunks: AsyncIterable[federation_pb2.UpdateChunk | MalformedRequest],
    *,
    caller: Caller,
    max_chunk_bytes: int,
    max_update_bytes: int,
) -> tuple[str, federation_pb2.UpdateHeader, bytes]:
    """Reassemble a header chunk followed by data chunks, enforcing the size limits.

    Also returns the client id the caller may upload as, checked on the header before any data is read.
    """
    iterator = aiter(chunks)
    first = await anext(iterator, None)
    if first is None:
        raise RequestRejected(ErrorKind.INVALID_ARGUMENT, "empty_upload", "upload stream had no chunk")
    _check_parsed(first)
    if first.WhichOneof("payload") != "header":
        raise RequestRejected(ErrorKind.INVALID_ARGUMENT, "missing_header", "the first upload chunk must be the header")
    header = first.header
    client_id = caller.client_id(header.client_id)
    if header.total_bytes <= 0:
        raise RequestRejected(
            ErrorKind.INVALID_ARGUMENT, "bad_total_bytes", f"header announces {header.total_bytes} bytes; an update has at least 1"
        )
    if header.total_bytes > max_update_bytes:
        raise RequestRejected(
            ErrorKind.RESOURCE_EXHAUSTED,
            "oversized_update",
            f"update of {header.total_bytes} bytes exceeds the {max_update_bytes} bytes any update of this model can take",
        )
    parts: list[bytes] = []
    received = 0
    async for chunk in iterator:
        _check_parsed(chunk)
        if chunk.WhichOneof("payload") != "data":
            raise RequestRejected(ErrorKind.INVALID_ARGUMENT, "repeated_header", "only the first upload chunk may be a header")
        data = chunk.data  # each read of a bytes field copies it
        if len(data) > max_chunk_bytes:
            raise RequestRejected(
                ErrorKind.RESOURCE_EXHAUSTED,
                "oversized_chunk",
                f"upload chunk of {len(data)} bytes exceeds the {max_chunk_bytes}-byte limit",
            )
        received += len(data)
        if received > header.total_bytes:
            raise RequestRejected(
                ErrorKind.INVALID_ARGUMENT, "size_mismatch", f"upload exceeds its announced {header.total_bytes} bytes"
            )
        parts.append(data)
    if received != header.total_bytes:
        raise RequestRejected(
            ErrorKind.INVALID_ARGUMENT, "size_mismatch", f"upload ended at {received} of {header.total_bytes} announced bytes"
        )
    return client_id, header, b"".join(parts)


class FederationServicer(federation_pb2_grpc.FederationServicer):
    """The ``fedvru.v1.Federation`` service on top of a FederationService."""

    def __init__(
        self,
        service: FederationService,
        telemetry: ServerTelemetry,
        authenticator: VehicleAuthenticator | None,
        blocking_pool: Executor,
    ) -> None:
        """``authenticator`` None admits anybody as any client (a server started with ``insecure``)."""
        self._service = service
        self._telemetry = telemetry
        self._authenticator = authenticator
        self._blocking_pool = blocking_pool

    async def _blocking(self, function: Callable[..., R], *args: Any) -> R:
        """Run disk- or CPU-bound service work off the event loop."""
        return await asyncio.get_running_loop().run_in_executor(self._blocking_pool, function, *args)

    def _admit(self, request: Any, context: grpc.aio.ServicerContext) -> Caller:
        """Who is calling; raises RequestRejected for bad credentials, then for unparsable request bytes."""
        caller = self._authenticate(context)
        _check_parsed(request)
        return caller

    def _authenticate(self, context: grpc.aio.ServicerContext) -> Caller:
        if self._authenticator is None:
            return ANYBODY
        authorization = next((value for key, value in context.invocation_metadata() if key == AUTHORIZATION_METADATA), None)
        names = context.auth_context().get(COMMON_NAME_PROPERTY, [])
        return self._authenticator.authenticate(authorization, names[0].decode() if names else None)

    async def _refuse(self, method_name: str, error: RequestRejected, context: grpc.aio.ServicerContext) -> NoReturn:
        self._telemetry.requests_rejected.labels(method=method_name, reason=error.reason).inc()
        if error.kind in LOGGED_KINDS:
            log.info("refused %s from %s: %s", method_name, context.peer(), error.message)
        context.set_trailing_metadata(((REASON_METADATA, error.reason),))
        await context.abort(STATUS_OF_KIND[error.kind], error.message)

    @_rpc
    async def Register(
        self, request: federation_pb2.RegisterRequest, context: grpc.aio.ServicerContext, caller: Caller
    ) -> federation_pb2.RegisterResponse:
        record = ClientRecord(
            client_id=caller.client_id(request.client_id, registering=True),
            num_train_examples=request.num_train_examples,
            num_test_examples=request.num_test_examples,
            domain=request.domain,
            encodings=tuple(request.supported_encodings),
        )
        client_id = await self._blocking(self._service.register, record)
        interval_ms = int(self._service.config.heartbeat_interval_s * 1000)
        return federation_pb2.RegisterResponse(client_id=client_id, heartbeat_interval_ms=interval_ms)

    @_rpc
    async def Heartbeat(
        self, request: federation_pb2.HeartbeatRequest, context: grpc.aio.ServicerContext, caller: Caller
    ) -> federation_pb2.HeartbeatResponse:
        self._service.heartbeat(caller.client_id(request.client_id))
        return federation_pb2.HeartbeatResponse()

    @_rpc
    async def Leave(
        self, request: federation_pb2.LeaveRequest, context: grpc.aio.ServicerContext, caller: Caller
    ) -> federation_pb2.LeaveResponse:
        await self._blocking(self._service.leave, caller.client_id(request.client_id))
        return federation_pb2.LeaveResponse()

    @_rpc
    async def PullTask(
        self, request: federation_pb2.PullTaskRequest, context: grpc.aio.ServicerContext, caller: Caller
    ) -> federation_pb2.PullTaskResponse:
        client_id = caller.client_id(request.client_id)
        result = self._service.poll_task(client_id) or await self._wait_for_task(client_id, request.max_wait_ms / 1000.0)
        return pull_response(result)

    async def _wait_for_task(self, client_id: str, max_wait_s: float) -> PullResult:
        """Hold the pull (no thread) until this client's task appears or the wait is over."""
        loop = asyncio.get_running_loop()
        woken = asyncio.Event()
        unsubscribe = self._service.subscribe(client_id, lambda: loop.call_soon_threadsafe(woken.set))
        try:
            result = self._service.poll_task(client_id)  # a task published just before the subscription
            if result is None:
                wait_s = max(0.0, min(max_wait_s, self._service.config.max_long_poll_s))
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(woken.wait(), wait_s)
                result = self._service.poll_task(client_id)
        finally:
            unsubscribe()
        return result or self._service.no_task()

    @_streaming_rpc
    async def DownloadModel(
        self, request: federation_pb2.DownloadModelRequest, context: grpc.aio.ServicerContext, caller: Caller
    ) -> AsyncIterator[federation_pb2.ModelChunk]:
        payload = self._service.model_payload(caller.client_id(request.client_id), request.version)
        offset = 0
        for part in split_bytes(payload, self._service.config.chunk_bytes):
            yield federation_pb2.ModelChunk(version=request.version, offset=offset, total_bytes=len(payload), data=part)
            offset += len(part)

    @_rpc
    async def UploadUpdate(
        self, request_iterator: AsyncIterable[federation_pb2.UpdateChunk], context: grpc.aio.ServicerContext, caller: Caller
    ) -> federation_pb2.UploadResponse:
        client_id, header, payload = await assemble_upload(
            request_iterator,
            caller=caller,
            max_chunk_bytes=self._service.config.max_chunk_bytes,
            max_update_bytes=self._service.max_update_bytes,
        )
        # A stream can stay open for minutes: a vehicle revoked meanwhile must not get its upload in.
        self._authenticate(context)
        await self._blocking(self._service.submit_update, client_id, header.task_id, payload)
        return federation_pb2.UploadResponse(accepted=True, detail=f"task {header.task_id} accepted")

    @_rpc
    async def ReportEvaluation(
        self, request: federation_pb2.EvaluationReport, context: grpc.aio.ServicerContext, caller: Caller
    ) -> federation_pb2.EvaluationAck:
        report = EvaluationReport(
            client_id=caller.client_id(request.client_id),
            task_id=request.task_id,
            round=request.round,
            num_examples=request.num_examples,
            ade_m=request.ade_m,
            fde_m=request.fde_m,
            loss=request.loss,
        )
        await self._blocking(self._service.report_evaluation, report)
        return federation_pb2.EvaluationAck()
