"""Hostile soak: thousands of malformed, oversized and out-of-protocol requests against a real server.

Why: the aggregation server faces vehicles it does not control. Whatever a peer sends (random
bytes, broken framing, tensors that would allocate gigabytes or overflow the aggregate, requests
for other vehicles' tasks), the server must answer with a status that names the problem, never
UNKNOWN or INTERNAL (an exception escaping a handler), must not crash or swell, and must still
run a correct round afterwards.

Setup. The server runs as its own process (``python -m fedvru.server --insecure`` on 127.0.0.1,
a 3,386-parameter model, FedAvg, evaluation every round) so that its memory is measured alone
(``VmRSS`` / ``VmHWM`` of /proc/<pid>/status). Six registered vehicles take part in every round:
two honest ones and four attackers (three whose hostile uploads must all be refused, one that
also sends oddities a server may accept, such as unknown fields in a heartbeat).

* Round 1's fit phase is the first soak stage. Honest-0 uploads a valid delta first (the target
  of duplicate uploads); 100 upload streams are held open after their header (a slowloris: a
  server giving each call a thread from a pool of 64 would starve) while a heartbeat must still
  be answered; then worker threads, each with its own channel, send the planned hostile requests
  at every RPC, mostly as raw bytes (``channel.unary_unary(path)`` without serializers) so that
  anything can be sent. Then every vehicle whose task is still open uploads a valid delta, the
  lenient attacker four times at once on four channels (exactly one may be accepted); that closes
  the round, and the new model must be the old one plus the example-weighted mean of exactly the
  acknowledged deltas.
* Round 1's evaluation phase is the second stage: hostile evaluation reports on open evaluation
  tasks, plus every case that needs no open task.
* Round 2 is a normal round: all six vehicles upload valid deltas, and the model must again be
  the expected weighted mean.

Every case kind runs at least once; heavy ones (megabytes on the wire or a suspected large
allocation) are capped; the rest are drawn at random (seeded). Registrations that hostile
requests managed to create are made to leave after each stage, so they take no part in rounds.

Goals: no UNKNOWN or INTERNAL status; no hostile request that must be refused accepted; every
request answered within its deadline (no DEADLINE_EXCEEDED or UNAVAILABLE: a request that stalls
the server is a denial of service), also while streams stall; racing duplicates accepted once;
the server process alive at the end, with no ERROR line or traceback in its log (an exception in
a call whose client hung up reaches no status); peak RSS growth below 100 MB over the soak
(VmHWM at the end against VmRSS at the start); both rounds aggregate exactly what was
acknowledged.

    python benchmarks/hostile_soak.py [--requests 10000] [--seconds 150] [--threads 6] [--seed 0]
        [--out benchmarks/results/hostile_soak.json]
"""

from __future__ import annotations

import argparse
import functools
import json
import math
import os
import platform
import random
import re
import shlex
import signal
import subprocess
import sys
import tempfile
import threading
import time
import zlib
from collections import Counter
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TypeVar

import grpc
import torch
from google.protobuf.message import Message

from fedvru.common.codec import decode_state, encode_state
from fedvru.proto import federation_pb2, federation_pb2_grpc, tensor_pb2

SERVICE = "fedvru.v1.Federation"
DEFAULT_OUT = Path(__file__).resolve().parent / "results" / "hostile_soak.json"
MODEL_HPARAMS_JSON = '{"hidden_dim": 16, "embedding_dim": 8}'
HONEST = ("honest-0", "honest-1")
STRICT_ATTACKERS = ("attacker-0", "attacker-1", "attacker-2")
LENIENT_ATTACKER = "attacker-lenient"
PARTICIPANTS = (*HONEST, *STRICT_ATTACKERS, LENIENT_ATTACKER)
NUM_TRAIN = 1000
NUM_TEST = 100
EXAMPLES = 40  # num_examples of every hostile update that is otherwise valid
DELTA_STD = 0.01
RPC_TIMEOUT_S = 30.0
SETUP_TIMEOUT_S = 60.0
CHUNK_BYTES = 1 << 20
HANG_UP_AFTER_S = 0.05
RSS_POLL_S = 0.1
RACING_COPIES = 4  # simultaneous uploads of one valid update: exactly one may count
STALLED_STREAMS = 100  # upload streams held open after their header, more than a thread-pool server's workers
STALL_CHANNELS = 4
STALL_SETTLE_S = 1.0
GOAL_STALLED_HEARTBEAT_S = 2.0
HEAVY_EVERY = 2500  # a heavy case runs once per this many planned requests (at least once)
FIT_SHARE = 0.75  # of the requests, sent while round 1's fit phase is open
GOAL_RSS_GROWTH_MB = 100.0
STEP_TOLERANCE = 1e-5  # float32 rounding of a weighted mean of deltas of size ~0.01
FAILURE_CODES = frozenset({"UNKNOWN", "INTERNAL"})
UNANSWERED_CODES = frozenset({"DEADLINE_EXCEEDED", "UNAVAILABLE"})
STAGE_FIT = "fit"
STAGE_EVALUATE = "evaluate"
STAGE_ANY = "any"


# --- wire helpers ----------------------------------------------------------------------------


def _varint(value: int) -> bytes:
    value &= (1 << 64) - 1  # negative numbers as protobuf's two's complement
    out = bytearray()
    while True:
        byte, value = value & 0x7F, value >> 7
        out.append(byte | (0x80 if value else 0))
        if not value:
            return bytes(out)


def _length_delimited(field_number: int, data: bytes) -> bytes:
    return _varint(field_number << 3 | 2) + _varint(len(data)) + data


# Fields no fedvru message declares (a varint and a length-delimited one): parsers must skip them.
UNKNOWN_FIELDS = _varint(1000 << 3) + _varint(7) + _length_delimited(1001, b"from the future")
MILLION = 1_000_000


@functools.cache
def million_tiny_tensors() -> bytes:
    """ModelUpdate field 5 a million times, each a named float32 scalar without data (15 bytes each)."""
    return b"".join(_length_delimited(5, _length_delimited(1, b"t%06d" % i) + b"\x10\x01\x20\x01") for i in range(MILLION))


def seeded_delta(reference: dict[str, torch.Tensor], seed: int) -> dict[str, torch.Tensor]:
    """A small, reproducible delta of the model's shapes: what a vehicle's training would send."""
    generator = torch.Generator().manual_seed(seed)
    return {name: torch.randn(t.shape, generator=generator) * DELTA_STD for name, t in reference.items()}


def fit_update(task: federation_pb2.Task, delta: dict[str, torch.Tensor], **fields: object) -> tensor_pb2.ModelUpdate:
    values: dict[str, object] = {
        "round": task.round,
        "task_id": task.task_id,
        "base_model_version": task.model_version,
        "kind": tensor_pb2.UPDATE_KIND_DELTA,
        "tensors": encode_state(delta, tensor_pb2.ENCODING_RAW),
        "num_examples": EXAMPLES,
        "local_steps": 1,
        **fields,
    }
    return tensor_pb2.ModelUpdate(**values)


def header_chunk(client_id: str, task_id: str, total_bytes: int) -> bytes:
    header = federation_pb2.UpdateHeader(client_id=client_id, task_id=task_id, total_bytes=total_bytes)
    return federation_pb2.UpdateChunk(header=header).SerializeToString()


def data_chunks(payload: bytes, chunk_bytes: int = CHUNK_BYTES) -> tuple[bytes, ...]:
    return tuple(
        federation_pb2.UpdateChunk(data=payload[start : start + chunk_bytes]).SerializeToString()
        for start in range(0, len(payload), chunk_bytes)
    )


def upload_chunks(client_id: str, task_id: str, payload: bytes) -> tuple[bytes, ...]:
    """A correct upload stream: the header, then the payload's data chunks."""
    return (header_chunk(client_id, task_id, len(payload)), *data_chunks(payload))


@dataclass(frozen=True)
class Request:
    """One call as bytes on the wire; ``task_id`` and ``payload`` say what an acceptance would consume."""

    rpc: str
    body: bytes = b""  # the request message of a unary or server-streaming call
    chunks: tuple[bytes, ...] = ()  # UploadUpdate: the stream's messages
    hang_up: bool = False  # UploadUpdate: cancel the call while the stream is still open
    task_id: str = ""
    payload: bytes = b""


@dataclass(frozen=True)
class Outcome:
    code: str
    details: str
    response: bytes


class RawChannel:
    """A channel that sends any bytes to any Federation method."""

    def __init__(self, address: str) -> None:
        self._channel = grpc.insecure_channel(address, options=[("grpc.max_send_message_length", -1)])
        self._unary = {
            name: self._channel.unary_unary(f"/{SERVICE}/{name}")
            for name in ("Register", "Heartbeat", "Leave", "PullTask", "ReportEvaluation")
        }
        self._download = self._channel.unary_stream(f"/{SERVICE}/DownloadModel")
        self._upload = self._channel.stream_unary(f"/{SERVICE}/UploadUpdate")

    def close(self) -> None:
        self._channel.close()

    def send(self, request: Request) -> Outcome:
        try:
            if request.rpc == "UploadUpdate":
                if request.hang_up:
                    return self._hang_up(request)
                response = self._upload(iter(request.chunks), timeout=RPC_TIMEOUT_S)
            elif request.rpc == "DownloadModel":
                response = b"".join(self._download(request.body, timeout=RPC_TIMEOUT_S))
            else:
                response = self._unary[request.rpc](request.body, timeout=RPC_TIMEOUT_S)
        except grpc.RpcError as error:
            return Outcome(error.code().name, error.details() or "", b"")
        return Outcome("OK", "", response)

    def open_upload(self, chunks: Sequence[bytes], release: threading.Event) -> grpc.Future:
        """An upload that sends ``chunks`` and then keeps its stream open until ``release`` is set."""

        def stream() -> Iterator[bytes]:
            yield from chunks
            release.wait(RPC_TIMEOUT_S)

        return self._upload.future(stream(), timeout=RPC_TIMEOUT_S)

    def _hang_up(self, request: Request) -> Outcome:
        """Send the stream's messages, then hang up instead of ending the stream."""
        release = threading.Event()
        future = self.open_upload(request.chunks, release)
        time.sleep(HANG_UP_AFTER_S)
        future.cancel()
        release.set()
        try:
            return Outcome("OK", "", future.result())
        except grpc.FutureCancelledError:
            return Outcome("CANCELLED", "cancelled by this client", b"")
        except grpc.RpcError as error:
            return Outcome(error.code().name, error.details() or "", b"")


# --- vehicles that follow the protocol -------------------------------------------------------


class Vehicle:
    """A registered vehicle speaking the protocol correctly (the attackers also use it for their honest calls)."""

    def __init__(self, address: str, client_id: str) -> None:
        self._channel = grpc.insecure_channel(address)
        self._stub = federation_pb2_grpc.FederationStub(self._channel)
        self._raw = RawChannel(address)
        self.client_id = client_id

    def close(self) -> None:
        self._channel.close()
        self._raw.close()

    def register(self) -> None:
        request = federation_pb2.RegisterRequest(
            client_id=self.client_id, num_train_examples=NUM_TRAIN, num_test_examples=NUM_TEST, domain="soak"
        )
        self._stub.Register(request, timeout=RPC_TIMEOUT_S)

    def next_task(self, kind: int, round_number: int) -> federation_pb2.Task | None:
        """Pull until a task of this kind and round arrives; None if none came within the setup timeout."""
        give_up_at = time.monotonic() + SETUP_TIMEOUT_S
        while time.monotonic() < give_up_at:
            response = self._stub.PullTask(
                federation_pb2.PullTaskRequest(client_id=self.client_id, max_wait_ms=1000), timeout=RPC_TIMEOUT_S
            )
            if response.HasField("task") and (response.task.kind, response.task.round) == (kind, round_number):
                return response.task
        return None

    def download(self, version: int) -> dict[str, torch.Tensor]:
        request = federation_pb2.DownloadModelRequest(client_id=self.client_id, version=version)
        payload = b"".join(chunk.data for chunk in self._stub.DownloadModel(request, timeout=RPC_TIMEOUT_S))
        return decode_state(tensor_pb2.ModelState.FromString(payload).tensors)

    def upload(self, payload: bytes, task_id: str) -> bool:
        """Whether the update was acknowledged."""
        outcome = self._raw.send(Request("UploadUpdate", chunks=upload_chunks(self.client_id, task_id, payload)))
        return outcome.code == "OK" and federation_pb2.UploadResponse.FromString(outcome.response).accepted

    def report(self, report: federation_pb2.EvaluationReport) -> bool:
        """Whether the report was acknowledged."""
        return self._raw.send(Request("ReportEvaluation", body=report.SerializeToString())).code == "OK"


def valid_report(client_id: str, task: federation_pb2.Task, **fields: object) -> federation_pb2.EvaluationReport:
    values: dict[str, object] = dict(
        client_id=client_id, task_id=task.task_id, round=task.round, num_examples=NUM_TEST, ade_m=0.5, fde_m=1.0, loss=0.1
    )
    values.update(fields)
    return federation_pb2.EvaluationReport(**values)


# --- the hostile cases -----------------------------------------------------------------------


@dataclass
class Stage:
    """What the hostile requests of one stage aim at; ``consumed`` grows as tasks get an accepted result."""

    name: str
    tasks: dict[str, federation_pb2.Task]  # every participant's open task of this stage
    fit_tasks: dict[str, federation_pb2.Task]  # round 1's fit tasks (closed in the evaluation stage)
    base: dict[str, torch.Tensor]  # the model the fit tasks start from
    duplicate_upload: bytes  # honest-0's accepted round 1 update
    duplicate_report: bytes  # honest-0's accepted evaluation report (empty in the fit stage)
    consumed: set[str] = field(default_factory=set)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def attacker(self, case: Case, rng: random.Random) -> str:
        """The lenient attacker for cases a server may accept, else a strict one whose task is still open."""
        if not case.refused:
            return LENIENT_ATTACKER
        with self.lock:
            open_ones = [a for a in STRICT_ATTACKERS if self.tasks[a].task_id not in self.consumed]
        return rng.choice(open_ones or list(STRICT_ATTACKERS))


@dataclass(frozen=True)
class Ask:
    """One hostile request to build: who sends it, in which stage, with which random numbers."""

    stage: Stage
    client: str
    rng: random.Random

    @property
    def task(self) -> federation_pb2.Task:
        return self.stage.tasks[self.client]

    @property
    def fit_task(self) -> federation_pb2.Task:
        return self.stage.fit_tasks[self.client]

    def delta(self) -> dict[str, torch.Tensor]:
        return seeded_delta(self.stage.base, self.rng.randrange(1 << 30))

    def update(self, **fields: object) -> tensor_pb2.ModelUpdate:
        """A valid update for this client's fit task, but for ``fields``."""
        return fit_update(self.fit_task, self.delta(), **fields)

    def stale(self) -> bytes:
        """A well-formed update the server must refuse for its content alone (a stale base version)."""
        return self.update(base_model_version=self.fit_task.model_version + 7).SerializeToString()


Builder = Callable[[Ask], Request]


@dataclass(frozen=True)
class Case:
    name: str
    group: str  # garbage, framing, tensor, protocol, register or evaluation
    rpc: str
    stage: str  # STAGE_FIT / STAGE_EVALUATE need that phase's open task; STAGE_ANY runs in both
    build: Builder
    refused: bool = True  # False: accepting it is correct too (it is odd, not wrong)
    heavy: bool = False  # megabytes on the wire or a suspected large allocation: capped


def upload(ask: Ask, payload: bytes, *, client: str | None = None, task_id: str | None = None) -> Request:
    """A well-framed upload of ``payload``, by default as the asking client for its fit task."""
    task_id = ask.fit_task.task_id if task_id is None else task_id
    chunks = upload_chunks(ask.client if client is None else client, task_id, payload)
    return Request("UploadUpdate", chunks=chunks, task_id=task_id, payload=payload)


def update_upload(**fields: object) -> Builder:
    return lambda ask: upload(ask, ask.update(**fields).SerializeToString())


def tensor_fault(mutate: Callable[[list[tensor_pb2.Tensor], Ask], None]) -> Builder:
    """An otherwise valid update whose tensor messages ``mutate`` spoils."""

    def build(ask: Ask) -> Request:
        update = ask.update()
        tensors = [tensor_pb2.Tensor.FromString(t.SerializeToString()) for t in update.tensors]
        mutate(tensors, ask)
        del update.tensors[:]
        update.tensors.extend(tensors)
        return upload(ask, update.SerializeToString())

    return build


def all_tensors(make: Callable[[str, torch.Tensor], tensor_pb2.Tensor], *, smallest_only: bool = False) -> Builder:
    """An update whose every tensor (or only its smallest, keeping the update's size plausible) is ``make(name, base tensor)``."""

    def build(ask: Ask) -> Request:
        update = ask.update()
        smallest = min(ask.stage.base, key=lambda name: ask.stage.base[name].numel())
        tensors = [make(t.name, ask.stage.base[t.name]) if not smallest_only or t.name == smallest else t for t in update.tensors]
        return upload(ask, ask.update(tensors=tensors).SerializeToString())

    return build


def raw_values(dtype: torch.dtype, value: float) -> Callable[[str, torch.Tensor], tensor_pb2.Tensor]:
    return lambda name, t: encode_state({name: torch.full(t.shape, value, dtype=dtype)}, tensor_pb2.ENCODING_RAW)[0]


def int8_tensor(scale: float, zero_point: int = 0) -> Callable[[str, torch.Tensor], tensor_pb2.Tensor]:
    return lambda name, t: tensor_pb2.Tensor(
        name=name, dtype=tensor_pb2.DTYPE_FLOAT32, shape=t.shape, encoding=tensor_pb2.ENCODING_INT8_AFFINE,
        data=bytes(t.numel()), scale=scale, zero_point=zero_point,
    )


def topk_tensor(indices: Callable[[int], list[int]], values: int | None = None) -> Callable[[str, torch.Tensor], tensor_pb2.Tensor]:
    """A top-k tensor with the given flat indices and ``values`` float32 zeros (default: one per index)."""

    def make(name: str, t: torch.Tensor) -> tensor_pb2.Tensor:
        chosen = indices(t.numel())
        return tensor_pb2.Tensor(
            name=name, dtype=tensor_pb2.DTYPE_FLOAT32, shape=t.shape, encoding=tensor_pb2.ENCODING_TOPK_SPARSE,
            data=bytes(4 * (len(chosen) if values is None else values)), indices=chosen,
        )

    return make


def set_first(**fields: object) -> Callable[[list[tensor_pb2.Tensor], Ask], None]:
    """Set fields of the first tensor; a list value replaces a repeated field."""

    def mutate(tensors: list[tensor_pb2.Tensor], ask: Ask) -> None:
        for name, value in fields.items():
            if isinstance(value, list):
                tensors[0].ClearField(name)
                getattr(tensors[0], name).extend(value)
            else:
                setattr(tensors[0], name, value)

    return mutate


def random_bytes(rpc: str) -> Builder:
    return lambda ask: Request(rpc, body=ask.rng.randbytes(ask.rng.randrange(0, 200)))


def message(rpc: str, make: Callable[[Ask], Message], *, unknown_fields: bool = False) -> Builder:
    """A unary request from a message, optionally with undeclared fields appended."""
    return lambda ask: Request(rpc, body=make(ask).SerializeToString() + (UNKNOWN_FIELDS if unknown_fields else b""))


def registration(**fields: object) -> Callable[[Ask], federation_pb2.RegisterRequest]:
    """A registration of a fresh id (unless ``fields`` say otherwise); a client it creates is sent away after the stage."""

    def make(ask: Ask) -> federation_pb2.RegisterRequest:
        values: dict[str, object] = dict(
            client_id=f"junk-{ask.rng.randrange(1 << 40):x}", num_train_examples=10, num_test_examples=10, domain="junk"
        )
        values.update(fields)
        return federation_pb2.RegisterRequest(**values)

    return make


def stream(*parts: Callable[[Ask], Sequence[bytes]], hang_up: bool = False) -> Builder:
    """An upload stream concatenated from parts (each a function of the request's Ask)."""
    return lambda ask: Request("UploadUpdate", chunks=tuple(c for part in parts for c in part(ask)), hang_up=hang_up)


def header(total: Callable[[Ask], int] | None = None) -> Callable[[Ask], Sequence[bytes]]:
    return lambda ask: (header_chunk(ask.client, ask.fit_task.task_id, len(ask.stale()) if total is None else total(ask)),)


def stale_data(fraction: float = 1.0, extra: bytes = b"") -> Callable[[Ask], Sequence[bytes]]:
    def make(ask: Ask) -> Sequence[bytes]:
        payload = ask.stale()
        return data_chunks(payload[: int(len(payload) * fraction)] + extra)

    return make


def well_framed_stale(ask: Ask) -> Sequence[bytes]:
    return upload_chunks(ask.client, ask.fit_task.task_id, ask.stale())


def evaluation(
    *,
    task: Callable[[Ask], federation_pb2.Task] = lambda ask: ask.task,
    client: Callable[[Ask], str] = lambda ask: ask.client,
    unknown_fields: bool = False,
    **fields: object,
) -> Builder:
    """A report that is valid for the task and client named, but for ``fields``."""

    def build(ask: Ask) -> Request:
        report = valid_report(client(ask), task(ask), **fields)
        body = report.SerializeToString() + (UNKNOWN_FIELDS if unknown_fields else b"")
        return Request("ReportEvaluation", body=body, task_id=report.task_id)

    return build


def _huge_topk(name: str, t: torch.Tensor) -> tensor_pb2.Tensor:
    return tensor_pb2.Tensor(name=name, dtype=tensor_pb2.DTYPE_FLOAT32, shape=[1 << 28], encoding=tensor_pb2.ENCODING_TOPK_SPARSE)


def _million_tensors(ask: Ask) -> Request:
    return upload(ask, ask.update(tensors=[]).SerializeToString() + million_tiny_tensors())


def _first_huge_topk(tensors: list[tensor_pb2.Tensor], ask: Ask) -> None:
    tensors[0] = _huge_topk(tensors[0].name, ask.stage.base[tensors[0].name])


def _duplicate_name(tensors: list[tensor_pb2.Tensor], ask: Ask) -> None:
    tensors.append(tensors[0])


def _drop_first(tensors: list[tensor_pb2.Tensor], ask: Ask) -> None:
    del tensors[0]


def _data_short(tensors: list[tensor_pb2.Tensor], ask: Ask) -> None:
    tensors[0].data = tensors[0].data[:-1]


def _data_long(tensors: list[tensor_pb2.Tensor], ask: Ask) -> None:
    tensors[0].data = tensors[0].data + b"\0\0\0\0"


def _stale_with_unknown_fields(ask: Ask) -> Request:
    return upload(ask, ask.stale() + UNKNOWN_FIELDS)


def _valid_with_unknown_fields(ask: Ask) -> Request:
    update = ask.update()
    update.tensors[0].MergeFromString(UNKNOWN_FIELDS)
    return upload(ask, update.SerializeToString() + UNKNOWN_FIELDS)


def _undeclared_metrics(ask: Ask) -> Request:
    metrics = {"train_loss": 0.5, "evil\nkey\0": 1.0, "nan": math.nan, "": -1e308, "x" * 200: 2.0}
    return upload(ask, ask.update(metrics=metrics).SerializeToString())


def _duplicate_upload(ask: Ask) -> Request:
    task = ask.stage.fit_tasks[HONEST[0]]
    return upload(ask, ask.stage.duplicate_upload, client=HONEST[0], task_id=task.task_id)


def _random_payload(ask: Ask) -> Request:
    return upload(ask, ask.rng.randbytes(ask.rng.randrange(1, 4000)))


def _random_chunks(ask: Ask) -> Request:
    return Request("UploadUpdate", chunks=tuple(ask.rng.randbytes(ask.rng.randrange(0, 300)) for _ in range(ask.rng.randrange(1, 5))))


def one_chunk_of(size: int) -> Builder:
    """An upload whose single data chunk is ``size`` zero bytes."""
    return lambda ask: Request("UploadUpdate", chunks=(header_chunk(ask.client, ask.fit_task.task_id, size), *data_chunks(bytes(size), size)))


def _many_empty_chunks(ask: Ask) -> Request:
    header_and_data = well_framed_stale(ask)
    empty = federation_pb2.UpdateChunk(data=b"").SerializeToString()
    return Request("UploadUpdate", chunks=(header_and_data[0], *(empty,) * 2000, *header_and_data[1:]))


def _other_vehicles_upload(ask: Ask) -> Request:
    """The attacker uploads, as itself, an otherwise valid update for honest-1's task."""
    task = ask.stage.fit_tasks[HONEST[1]]
    return upload(ask, fit_update(task, ask.delta()).SerializeToString(), task_id=task.task_id)


def _unknown_client_upload(ask: Ask) -> Request:
    return upload(ask, ask.stale(), client=f"ghost-{ask.rng.randrange(1 << 30)}")


def _empty_ids_upload(ask: Ask) -> Request:
    return upload(ask, ask.stale(), client="", task_id="")


def _task_mismatch(ask: Ask) -> Request:
    return upload(ask, ask.update(task_id=ask.stage.fit_tasks[HONEST[1]].task_id).SerializeToString())


def _unknown_task(ask: Ask) -> Request:
    task_id = f"{ask.rng.randrange(1 << 64):032x}"
    return upload(ask, ask.update(task_id=task_id).SerializeToString(), task_id=task_id)


BAD_CLIENT_IDS = ("bad id!", "x" * 65, "../../etc/passwd", "é", "a\nb", "-leading-dash", "\0")


def _bad_client_id(ask: Ask) -> federation_pb2.RegisterRequest:
    return federation_pb2.RegisterRequest(client_id=ask.rng.choice(BAD_CLIENT_IDS), num_train_examples=1)


def _duplicate_report(ask: Ask) -> Request:
    return Request("ReportEvaluation", body=ask.stage.duplicate_report)


def _ghost(ask: Ask) -> str:
    return f"ghost-{ask.rng.randrange(1 << 30)}"


CASES: tuple[Case, ...] = (
    # garbage: random bytes as every request body (a few parse, e.g. no bytes are an empty Register)
    *(Case(f"random_bytes_{rpc}", "garbage", rpc, STAGE_ANY, random_bytes(rpc), refused=False)
      for rpc in ("Register", "Heartbeat", "Leave", "PullTask", "DownloadModel", "ReportEvaluation")),
    Case("random_upload_chunks", "garbage", "UploadUpdate", STAGE_ANY, _random_chunks),
    Case("random_update_payload", "garbage", "UploadUpdate", STAGE_ANY, _random_payload),
    # framing of the upload stream (around a payload the server must refuse for its content anyway)
    Case("empty_stream", "framing", "UploadUpdate", STAGE_ANY, stream()),
    Case("no_header", "framing", "UploadUpdate", STAGE_ANY, stream(stale_data())),
    Case("two_headers", "framing", "UploadUpdate", STAGE_ANY, stream(header(), header(), stale_data())),
    Case("data_before_header", "framing", "UploadUpdate", STAGE_ANY, stream(stale_data(0.5), header(), stale_data())),
    Case("header_only", "framing", "UploadUpdate", STAGE_ANY, stream(header())),
    Case("short_stream", "framing", "UploadUpdate", STAGE_ANY, stream(header(), stale_data(0.5))),
    Case("long_stream", "framing", "UploadUpdate", STAGE_ANY, stream(header(), stale_data(1.0, b"trailing"))),
    Case("total_bytes_zero", "framing", "UploadUpdate", STAGE_ANY, stream(header(lambda ask: 0), stale_data())),
    Case("total_bytes_negative", "framing", "UploadUpdate", STAGE_ANY,
         stream(header(lambda ask: ask.rng.choice((-1, -(1 << 63)))), stale_data())),
    Case("total_bytes_huge", "framing", "UploadUpdate", STAGE_ANY, stream(header(lambda ask: 1 << 62), stale_data())),
    # above the server's 4 MiB max_chunk_bytes, and one message above its 16 MiB gRPC receive limit
    Case("oversized_chunk", "framing", "UploadUpdate", STAGE_ANY, one_chunk_of(5 << 20), heavy=True),
    Case("message_over_grpc_limit", "framing", "UploadUpdate", STAGE_ANY, one_chunk_of(17 << 20), heavy=True),
    Case("many_empty_chunks", "framing", "UploadUpdate", STAGE_ANY, _many_empty_chunks),
    Case("hang_up_mid_stream", "framing", "UploadUpdate", STAGE_ANY, stream(header(), stale_data(0.5), hang_up=True)),
    Case("hang_up_after_last_chunk", "framing", "UploadUpdate", STAGE_ANY, stream(well_framed_stale, hang_up=True)),
    Case("header_unknown_client", "framing", "UploadUpdate", STAGE_ANY, _unknown_client_upload),
    Case("header_empty_ids", "framing", "UploadUpdate", STAGE_ANY, _empty_ids_upload),
    # tensors of an otherwise valid update for the attacker's own open fit task
    Case("unknown_tensor_name", "tensor", "UploadUpdate", STAGE_FIT, tensor_fault(set_first(name="evil.weight"))),
    Case("missing_tensor", "tensor", "UploadUpdate", STAGE_FIT, tensor_fault(_drop_first)),
    Case("duplicate_tensor_name", "tensor", "UploadUpdate", STAGE_FIT, tensor_fault(_duplicate_name)),
    Case("empty_tensor_name", "tensor", "UploadUpdate", STAGE_FIT, tensor_fault(set_first(name=""))),
    Case("wrong_dtype_int64", "tensor", "UploadUpdate", STAGE_FIT, all_tensors(raw_values(torch.int64, 0), smallest_only=True)),
    Case("wrong_dtype_bool", "tensor", "UploadUpdate", STAGE_FIT, all_tensors(raw_values(torch.bool, 0))),
    Case("unknown_dtype", "tensor", "UploadUpdate", STAGE_FIT, tensor_fault(set_first(dtype=99))),
    Case("unspecified_dtype", "tensor", "UploadUpdate", STAGE_FIT, tensor_fault(set_first(dtype=0))),
    Case("wrong_shape", "tensor", "UploadUpdate", STAGE_FIT, tensor_fault(set_first(shape=[1, 1]))),
    Case("negative_dimension", "tensor", "UploadUpdate", STAGE_FIT, tensor_fault(set_first(shape=[-1, -16]))),
    Case("too_many_dimensions", "tensor", "UploadUpdate", STAGE_FIT, tensor_fault(set_first(shape=[1] * 65))),
    Case("shape_overflow", "tensor", "UploadUpdate", STAGE_FIT, tensor_fault(set_first(shape=[1 << 40, 1 << 40]))),
    Case("unknown_encoding", "tensor", "UploadUpdate", STAGE_FIT, tensor_fault(set_first(encoding=99))),
    Case("unspecified_encoding", "tensor", "UploadUpdate", STAGE_FIT, tensor_fault(set_first(encoding=0))),
    Case("data_one_byte_short", "tensor", "UploadUpdate", STAGE_FIT, tensor_fault(_data_short)),
    Case("data_too_long", "tensor", "UploadUpdate", STAGE_FIT, tensor_fault(_data_long)),
    Case("topk_2pow28_elements_in_a_few_bytes", "tensor", "UploadUpdate", STAGE_FIT, tensor_fault(_first_huge_topk), heavy=True),
    Case("million_tiny_tensors", "tensor", "UploadUpdate", STAGE_FIT, _million_tensors, heavy=True),
    Case("float64_1e300", "tensor", "UploadUpdate", STAGE_FIT, all_tensors(raw_values(torch.float64, 1e300), smallest_only=True)),
    Case("float32_3e38", "tensor", "UploadUpdate", STAGE_FIT, all_tensors(raw_values(torch.float32, 3e38))),
    Case("nan_values", "tensor", "UploadUpdate", STAGE_FIT, all_tensors(raw_values(torch.float32, math.nan))),
    Case("inf_values", "tensor", "UploadUpdate", STAGE_FIT, all_tensors(raw_values(torch.float32, -math.inf))),
    Case("fp16_infinity", "tensor", "UploadUpdate", STAGE_FIT, all_tensors(
        lambda name, t: tensor_pb2.Tensor(name=name, dtype=tensor_pb2.DTYPE_FLOAT32, shape=t.shape,
                                          encoding=tensor_pb2.ENCODING_FP16, data=b"\x00\x7c" * t.numel()))),
    Case("huge_delta_norm", "tensor", "UploadUpdate", STAGE_FIT, all_tensors(raw_values(torch.float32, 1e4))),
    Case("int8_scale_zero", "tensor", "UploadUpdate", STAGE_FIT, all_tensors(int8_tensor(0.0))),
    Case("int8_scale_nan", "tensor", "UploadUpdate", STAGE_FIT, all_tensors(int8_tensor(math.nan))),
    Case("int8_scale_huge", "tensor", "UploadUpdate", STAGE_FIT, all_tensors(int8_tensor(3e38, 100))),
    Case("int8_zero_point_out_of_range", "tensor", "UploadUpdate", STAGE_FIT, all_tensors(int8_tensor(0.01, 1000))),
    Case("topk_negative_index", "tensor", "UploadUpdate", STAGE_FIT, all_tensors(topk_tensor(lambda n: [-1]))),
    Case("topk_index_out_of_range", "tensor", "UploadUpdate", STAGE_FIT, all_tensors(topk_tensor(lambda n: [n]))),
    Case("topk_indices_not_ascending", "tensor", "UploadUpdate", STAGE_FIT, all_tensors(topk_tensor(lambda n: [1, 0]))),
    Case("topk_repeated_index", "tensor", "UploadUpdate", STAGE_FIT, all_tensors(topk_tensor(lambda n: [0, 0]))),
    Case("topk_values_count_mismatch", "tensor", "UploadUpdate", STAGE_FIT, all_tensors(topk_tensor(lambda n: [0, 1], 3))),
    Case("scale_set_on_raw", "tensor", "UploadUpdate", STAGE_FIT, tensor_fault(set_first(scale=2.0))),
    Case("tensor_unknown_fields_stale", "tensor", "UploadUpdate", STAGE_ANY, _stale_with_unknown_fields),
    # the protocol around updates
    Case("wrong_round", "protocol", "UploadUpdate", STAGE_FIT, lambda ask: upload(ask, ask.update(round=ask.fit_task.round + 1).SerializeToString())),
    Case("task_id_mismatch", "protocol", "UploadUpdate", STAGE_FIT, _task_mismatch),
    Case("unknown_task", "protocol", "UploadUpdate", STAGE_ANY, _unknown_task),
    Case("wrong_base_version", "protocol", "UploadUpdate", STAGE_ANY, lambda ask: upload(ask, ask.stale())),
    Case("other_vehicles_task", "protocol", "UploadUpdate", STAGE_ANY, _other_vehicles_upload),
    Case("duplicate_upload", "protocol", "UploadUpdate", STAGE_ANY, _duplicate_upload),
    Case("num_examples_zero", "protocol", "UploadUpdate", STAGE_FIT, update_upload(num_examples=0)),
    Case("num_examples_negative", "protocol", "UploadUpdate", STAGE_FIT, update_upload(num_examples=-5)),
    Case("num_examples_int64_max", "protocol", "UploadUpdate", STAGE_FIT, update_upload(num_examples=(1 << 63) - 1)),
    Case("num_examples_above_registered", "protocol", "UploadUpdate", STAGE_FIT, update_upload(num_examples=NUM_TRAIN + 1)),
    Case("unspecified_update_kind", "protocol", "UploadUpdate", STAGE_FIT, update_upload(kind=0)),
    Case("unknown_update_kind", "protocol", "UploadUpdate", STAGE_FIT, update_upload(kind=99)),
    Case("train_loss_nan", "protocol", "UploadUpdate", STAGE_FIT, update_upload(metrics={"train_loss": math.nan})),
    # an update is journaled as the bytes it came in, so content the server does not understand is refused
    Case("undeclared_metric_keys", "protocol", "UploadUpdate", STAGE_FIT, _undeclared_metrics),
    Case("update_unknown_fields", "protocol", "UploadUpdate", STAGE_FIT, _valid_with_unknown_fields),
    # registration and the other unary calls
    Case("register_int64_max_examples", "register", "Register", STAGE_ANY,
         message("Register", registration(num_train_examples=(1 << 63) - 1, num_test_examples=(1 << 63) - 1))),
    Case("register_negative_examples", "register", "Register", STAGE_ANY, message("Register", registration(num_train_examples=-1))),
    Case("register_bad_client_id", "register", "Register", STAGE_ANY, message("Register", _bad_client_id)),
    Case("register_domain_with_newlines", "register", "Register", STAGE_ANY,
         message("Register", registration(domain="plaza\n2024-01-01 INFO fake log line\r\n\0" + "y" * 5000)), refused=False),
    Case("register_unknown_encoding", "register", "Register", STAGE_ANY, message("Register", registration(supported_encodings=[99]))),
    Case("register_unknown_fields", "register", "Register", STAGE_ANY, message("Register", registration(), unknown_fields=True), refused=False),
    Case("heartbeat_unknown_client", "register", "Heartbeat", STAGE_ANY,
         message("Heartbeat", lambda ask: federation_pb2.HeartbeatRequest(client_id=_ghost(ask)))),
    Case("heartbeat_unknown_fields", "register", "Heartbeat", STAGE_ANY,
         message("Heartbeat", lambda ask: federation_pb2.HeartbeatRequest(client_id=ask.client), unknown_fields=True), refused=False),
    Case("leave_unknown_client", "register", "Leave", STAGE_ANY,
         message("Leave", lambda ask: federation_pb2.LeaveRequest(client_id=_ghost(ask)), unknown_fields=True)),
    Case("pull_unknown_client", "register", "PullTask", STAGE_ANY,
         message("PullTask", lambda ask: federation_pb2.PullTaskRequest(client_id=_ghost(ask)))),
    Case("pull_longest_wait", "register", "PullTask", STAGE_ANY,
         message("PullTask", lambda ask: federation_pb2.PullTaskRequest(client_id=ask.client, max_wait_ms=(1 << 32) - 1),
                 unknown_fields=True), refused=False),
    Case("download_wrong_version", "register", "DownloadModel", STAGE_ANY, message(
        "DownloadModel", lambda ask: federation_pb2.DownloadModelRequest(
            client_id=ask.client, version=ask.rng.choice((-1, 99, 1 << 62, -(1 << 63)))))),
    Case("download_unknown_client", "register", "DownloadModel", STAGE_ANY,
         message("DownloadModel", lambda ask: federation_pb2.DownloadModelRequest(client_id=_ghost(ask)))),
    Case("download_unknown_fields", "register", "DownloadModel", STAGE_ANY, message(
        "DownloadModel", lambda ask: federation_pb2.DownloadModelRequest(client_id=ask.client, version=ask.task.model_version),
        unknown_fields=True), refused=False),
    # evaluation reports
    Case("evaluation_nan", "evaluation", "ReportEvaluation", STAGE_EVALUATE, evaluation(ade_m=math.nan)),
    Case("evaluation_inf_loss", "evaluation", "ReportEvaluation", STAGE_EVALUATE, evaluation(loss=math.inf)),
    Case("evaluation_negative_ade", "evaluation", "ReportEvaluation", STAGE_EVALUATE, evaluation(ade_m=-1.0)),
    Case("evaluation_int64_max_examples", "evaluation", "ReportEvaluation", STAGE_EVALUATE, evaluation(num_examples=(1 << 63) - 1)),
    Case("evaluation_zero_examples", "evaluation", "ReportEvaluation", STAGE_EVALUATE, evaluation(num_examples=0)),
    Case("evaluation_wrong_round", "evaluation", "ReportEvaluation", STAGE_EVALUATE, evaluation(round=99)),
    Case("evaluation_of_fit_task", "evaluation", "ReportEvaluation", STAGE_ANY, evaluation(task=lambda ask: ask.fit_task)),
    Case("evaluation_other_vehicles_task", "evaluation", "ReportEvaluation", STAGE_ANY,
         evaluation(task=lambda ask: ask.stage.tasks[HONEST[1]])),
    Case("evaluation_unknown_task", "evaluation", "ReportEvaluation", STAGE_ANY, evaluation(task_id="no-such-task")),
    Case("evaluation_unknown_client", "evaluation", "ReportEvaluation", STAGE_ANY, evaluation(client=_ghost)),
    Case("evaluation_duplicate", "evaluation", "ReportEvaluation", STAGE_EVALUATE, _duplicate_report),
    Case("evaluation_unknown_fields", "evaluation", "ReportEvaluation", STAGE_EVALUATE, evaluation(unknown_fields=True),
         refused=False),
)
CASE_BY_NAME = {case.name: case for case in CASES}
RPCS = ("Register", "Heartbeat", "Leave", "PullTask", "DownloadModel", "UploadUpdate", "ReportEvaluation")


def plan_stage(stage: str, count: int, total: int, rng: random.Random) -> list[Case]:
    """Every case of the stage once, each heavy one once per HEAVY_EVERY planned requests, the rest drawn at random."""
    cases = [case for case in CASES if case.stage in (stage, STAGE_ANY)]
    heavy = [case for case in cases if case.heavy]
    light = [case for case in cases if not case.heavy]
    plan = cases + heavy * (max(1, total // HEAVY_EVERY) - 1)
    plan += rng.choices(light, k=max(0, count - len(plan)))
    rng.shuffle(plan)
    return plan


# --- the server under test -------------------------------------------------------------------


class ServerProcess:
    """``python -m fedvru.server`` as a process of its own, so that its memory is its own."""

    def __init__(self, state_dir: Path, log_path: Path) -> None:
        args = [
            "fedvru.server", f"--state-dir={state_dir}", "--listen-address=127.0.0.1:0", "--num-rounds=0",
            "--strategy=fedavg", f"--min-available-clients={len(PARTICIPANTS)}", f"--min-fit-clients={len(PARTICIPANTS)}",
            "--min-fit-results=1", "--round-timeout-s=3600", "--eval-every=1", "--eval-timeout-s=3600",
            "--heartbeat-interval-s=3600", "--max-long-poll-s=1", "--metrics-port=0",
            f"--model-hparams-json={MODEL_HPARAMS_JSON}", "--insecure",
        ]
        self.log_path = log_path
        with log_path.open("w") as log:
            self.process = subprocess.Popen([sys.executable, "-m", *args], stdout=log, stderr=subprocess.STDOUT)
        self.port = self._wait_for_port()

    def _wait_for_port(self) -> int:
        give_up_at = time.monotonic() + SETUP_TIMEOUT_S
        while time.monotonic() < give_up_at and self.process.poll() is None:
            found = re.search(r"serving \S+ on port (\d+)", self.log_path.read_text())
            if found:
                return int(found.group(1))
            time.sleep(0.1)
        self.stop()
        raise RuntimeError(f"the server did not start: {self.log_path.read_text()[-2000:]}")

    @property
    def address(self) -> str:
        return f"127.0.0.1:{self.port}"

    def alive(self) -> bool:
        return self.process.poll() is None

    def logged_errors(self) -> list[str]:
        """ERROR lines and tracebacks of the server's log: exceptions the vehicles may never have seen as a status."""
        lines = self.log_path.read_text(errors="replace").splitlines()
        return [line[:300] for line in lines if " ERROR " in line or " CRITICAL " in line or line.startswith("Traceback")]

    def memory_mb(self) -> tuple[float, float]:
        """(VmRSS, VmHWM) in MB: resident now and the peak since the process started."""
        fields = dict(line.split(":", 1) for line in Path(f"/proc/{self.process.pid}/status").read_text().splitlines())
        return int(fields["VmRSS"].split()[0]) / 1024, int(fields["VmHWM"].split()[0]) / 1024

    def stop(self) -> None:
        if self.alive():
            self.process.send_signal(signal.SIGTERM)
            try:
                self.process.wait(timeout=20)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()


class RssSampler:
    """The server's largest VmRSS during the soak, sampled in the background (VmHWM also covers its start-up)."""

    def __init__(self, server: ServerProcess) -> None:
        self._server = server
        self._stop = threading.Event()
        self.max_rss_mb = server.memory_mb()[0]
        self._thread = threading.Thread(target=self._run, name="rss-sampler", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.wait(RSS_POLL_S) and self._server.alive():
            try:
                self.max_rss_mb = max(self.max_rss_mb, self._server.memory_mb()[0])
            except (FileNotFoundError, ProcessLookupError):
                return

    def stop(self) -> None:
        self._stop.set()
        self._thread.join()


# --- running the soak ------------------------------------------------------------------------


@dataclass(frozen=True)
class SoakSettings:
    """How much to send: ``requests`` in all, from ``threads`` senders, stopping after ``seconds`` whatever is left."""

    requests: int = 10_000
    seconds: float = 150.0
    threads: int = 6
    seed: int = 0


@dataclass(frozen=True)
class Failure:
    """One request whose answer broke a goal."""

    case: str
    rpc: str
    code: str
    details: str


@dataclass(frozen=True)
class RoundCheck:
    """Whether a committed model is the old one plus the weighted mean of exactly the acknowledged deltas."""

    round: int
    version_before: int
    version_after: int
    acknowledged: int
    max_abs_error: float | None  # None: the round never committed
    ok: bool


@dataclass
class Tally:
    """Counts and failures of the hostile requests, shared by the worker threads."""

    by_rpc: Counter[tuple[str, str]] = field(default_factory=Counter)
    by_case: Counter[tuple[str, str]] = field(default_factory=Counter)
    details: dict[tuple[str, str], str] = field(default_factory=dict)  # the first answer's details per case and status
    failures: list[Failure] = field(default_factory=list)  # UNKNOWN / INTERNAL
    wrongly_accepted: list[Failure] = field(default_factory=list)
    unanswered: list[Failure] = field(default_factory=list)
    junk_clients: set[str] = field(default_factory=set)
    accepted_payloads: list[bytes] = field(default_factory=list)
    sent: int = 0
    lock: threading.Lock = field(default_factory=threading.Lock)

    def record(self, case: Case, request: Request, outcome: Outcome, stage: Stage) -> None:
        failure = Failure(case.name, case.rpc, outcome.code, outcome.details[:300])
        with self.lock:
            self.sent += 1
            self.by_rpc[case.rpc, outcome.code] += 1
            self.by_case[case.name, outcome.code] += 1
            self.details.setdefault((case.name, outcome.code), failure.details)
            if outcome.code in FAILURE_CODES:
                self.failures.append(failure)
            if outcome.code in UNANSWERED_CODES:
                self.unanswered.append(failure)
            if outcome.code != "OK":
                return
            if case.refused:
                self.wrongly_accepted.append(failure)
            if case.rpc == "Register":
                self.junk_clients.add(federation_pb2.RegisterResponse.FromString(outcome.response).client_id)
            if case.rpc in ("UploadUpdate", "ReportEvaluation") and request.task_id:
                with stage.lock:
                    stage.consumed.add(request.task_id)
            if case.rpc == "UploadUpdate":
                self.accepted_payloads.append(request.payload)


@dataclass(frozen=True)
class SoakResult:
    settings: SoakSettings
    requests_planned: int
    requests_sent: int
    by_rpc: dict[str, dict[str, int]]
    by_case: dict[str, dict[str, int]]
    details: dict[str, dict[str, str]]
    failures: list[Failure]
    wrongly_accepted: list[Failure]
    unanswered: list[Failure]
    server_alive: bool
    server_log_errors: list[str]
    rss_start_mb: float
    rss_max_mb: float  # the largest VmRSS sampled during the soak
    hwm_end_mb: float  # VmHWM at the end: the true peak
    rss_end_mb: float
    racing_duplicates: dict[str, int]  # statuses of the RACING_COPIES simultaneous uploads of one update
    stalled_heartbeat_s: float
    soak_round: RoundCheck
    normal_round: RoundCheck
    soak_s: float
    wall_s: float

    @property
    def rss_growth_mb(self) -> float:
        return max(self.rss_max_mb, self.hwm_end_mb) - self.rss_start_mb

    @property
    def uncovered_cases(self) -> list[str]:
        return [case.name for case in CASES if case.name not in self.by_case]

    @property
    def by_group(self) -> dict[str, tuple[int, int]]:
        """Per group of cases: (cases, requests sent)."""
        groups: dict[str, tuple[int, int]] = {}
        for case in CASES:
            cases, sent = groups.get(case.group, (0, 0))
            groups[case.group] = (cases + 1, sent + sum(self.by_case.get(case.name, {}).values()))
        return groups

    def goals(self) -> dict[str, bool]:
        return {
            "all_requests_sent": self.requests_sent >= self.requests_planned,
            "every_case_ran": not self.uncovered_cases,
            "no_unknown_or_internal": not self.failures,
            "nothing_wrongly_accepted": not self.wrongly_accepted,
            "every_request_answered": not self.unanswered,
            "server_alive": self.server_alive,
            "no_errors_in_server_log": not self.server_log_errors,
            "rss_growth_below_100_mb": self.rss_growth_mb < GOAL_RSS_GROWTH_MB,
            "racing_duplicates_accepted_once": self.racing_duplicates == {"OK": 1, "ALREADY_EXISTS": RACING_COPIES - 1},
            "answers_while_streams_stall": self.stalled_heartbeat_s < GOAL_STALLED_HEARTBEAT_S,
            "soak_round_aggregates_the_acknowledged": self.soak_round.ok,
            "normal_round_after": self.normal_round.ok,
        }

    def to_json(self) -> dict[str, object]:
        return {
            **asdict(self),
            "rss_growth_mb": self.rss_growth_mb,
            "by_group": {group: {"cases": cases, "requests": sent} for group, (cases, sent) in self.by_group.items()},
            "uncovered_cases": self.uncovered_cases,
            "goals": self.goals(),
            "all_goals_met": all(self.goals().values()),
        }


V = TypeVar("V")


def _nested(values: Mapping[tuple[str, str], V]) -> dict[str, dict[str, V]]:
    nested: dict[str, dict[str, V]] = {}
    for (outer, code), value in sorted(values.items()):
        nested.setdefault(outer, {})[code] = value
    return nested


@dataclass
class StageRunner:
    """Sends each stage's planned requests from ``settings.threads`` threads, each on its own channel."""

    settings: SoakSettings
    address: str
    tally: Tally
    stop_at: float  # the soak's time bound: no request is started after it

    def run(self, stage: Stage, plan: list[Case], finish: Callable[[str, federation_pb2.Task], None]) -> None:
        """Soak the stage; then send away the clients it registered and ``finish`` every task still open."""
        lock = threading.Lock()
        pending = iter(plan)

        def worker(index: int) -> None:
            rng = random.Random(f"{self.settings.seed}:{stage.name}:{index}")
            channel = RawChannel(self.address)
            try:
                while time.monotonic() < self.stop_at:
                    with lock:
                        case = next(pending, None)
                    if case is None:
                        return
                    request = case.build(Ask(stage, stage.attacker(case, rng), rng))
                    self.tally.record(case, request, channel.send(request), stage)
            finally:
                channel.close()

        threads = [threading.Thread(target=worker, args=(i,), name=f"hostile-{i}") for i in range(self.settings.threads)]
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join()
        self._send_junk_away()
        for client_id, task in stage.tasks.items():
            if task.task_id not in stage.consumed:
                finish(client_id, task)

    def _send_junk_away(self) -> None:
        """Registrations the hostile requests created leave, so that they take no part in later rounds."""
        channel = RawChannel(self.address)
        try:
            with self.tally.lock:
                junk, self.tally.junk_clients = sorted(self.tally.junk_clients), set()
            for client_id in junk:
                channel.send(Request("Leave", body=federation_pb2.LeaveRequest(client_id=client_id).SerializeToString()))
        finally:
            channel.close()


def _update_contribution(payload: bytes) -> tuple[int, dict[str, torch.Tensor]]:
    update = tensor_pb2.ModelUpdate.FromString(payload)
    return int(update.num_examples), {n: t.float() for n, t in decode_state(update.tensors, require_finite=False).items()}


def check_round(
    round_number: int,
    before: tuple[int, dict[str, torch.Tensor]],
    after: tuple[int, dict[str, torch.Tensor]] | None,
    acknowledged: list[bytes],
) -> RoundCheck:
    """Compare the committed model with the old one plus Σ nᵢΔᵢ / Σ nᵢ over the acknowledged updates."""
    version_before, old = before
    if after is None or not acknowledged:
        return RoundCheck(round_number, version_before, -1, len(acknowledged), None, False)
    version_after, new = after
    contributions = [_update_contribution(payload) for payload in acknowledged]
    total = sum(n for n, _ in contributions)
    error = 0.0
    for name, tensor in old.items():
        expected = tensor + sum(n * delta[name] for n, delta in contributions) / total
        error = max(error, float((new[name] - expected).abs().max()))
    ok = version_after == version_before + 1 and math.isfinite(error) and error <= STEP_TOLERANCE
    return RoundCheck(round_number, version_before, version_after, len(acknowledged), error, ok)


class Federation:
    """The six participants and what they did, driving the rounds around the soak stages."""

    def __init__(self, address: str, seed: int) -> None:
        self.vehicles = {client_id: Vehicle(address, client_id) for client_id in PARTICIPANTS}
        self._address = address
        self._seed = seed

    def close(self) -> None:
        for vehicle in self.vehicles.values():
            vehicle.close()

    def tasks(self, kind: int, round_number: int) -> dict[str, federation_pb2.Task] | None:
        tasks = {cid: vehicle.next_task(kind, round_number) for cid, vehicle in self.vehicles.items()}
        return None if any(task is None for task in tasks.values()) else tasks  # type: ignore[return-value]

    def _valid_payload(self, client_id: str, task: federation_pb2.Task, base: dict[str, torch.Tensor]) -> bytes:
        seed = zlib.crc32(f"{self._seed}:{client_id}:{task.round}".encode())
        examples = 10 * (PARTICIPANTS.index(client_id) + 1)
        return fit_update(task, seeded_delta(base, seed), num_examples=examples).SerializeToString()

    def valid_upload(self, client_id: str, task: federation_pb2.Task, base: dict[str, torch.Tensor]) -> bytes | None:
        """Upload a valid seeded delta; its payload if acknowledged."""
        payload = self._valid_payload(client_id, task, base)
        return payload if self.vehicles[client_id].upload(payload, task.task_id) else None

    def racing_upload(self, client_id: str, task: federation_pb2.Task, base: dict[str, torch.Tensor]) -> tuple[bytes, list[str]]:
        """One valid update sent RACING_COPIES times at once, each on its own channel: its payload and the statuses."""
        payload = self._valid_payload(client_id, task, base)
        request = Request("UploadUpdate", chunks=upload_chunks(client_id, task.task_id, payload))
        start = threading.Barrier(RACING_COPIES)
        codes = [""] * RACING_COPIES

        def send(index: int) -> None:
            channel = RawChannel(self._address)
            try:
                start.wait()
                codes[index] = channel.send(request).code
            finally:
                channel.close()

        threads = [threading.Thread(target=send, args=(i,)) for i in range(RACING_COPIES)]
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join()
        return payload, codes

    def heartbeat_while_stalled(self, client_id: str, task: federation_pb2.Task) -> float:
        """Seconds a heartbeat takes while STALLED_STREAMS uploads hold their streams open after the header (inf: unanswered)."""
        release = threading.Event()
        channels = [RawChannel(self._address) for _ in range(STALL_CHANNELS)]
        header = (header_chunk(client_id, task.task_id, 1000),)
        stalled = [channels[i % STALL_CHANNELS].open_upload(header, release) for i in range(STALLED_STREAMS)]
        try:
            time.sleep(STALL_SETTLE_S)
            started = time.monotonic()
            beat = channels[0].send(Request("Heartbeat", body=federation_pb2.HeartbeatRequest(client_id=client_id).SerializeToString()))
            return time.monotonic() - started if beat.code == "OK" else math.inf
        finally:
            for future in stalled:
                future.cancel()
            release.set()
            for channel in channels:
                channel.close()

    def model_after(self, round_number: int) -> tuple[dict[str, federation_pb2.Task], tuple[int, dict[str, torch.Tensor]]] | None:
        """Everyone's evaluation task of the round and the model it names (the committed one), once it closed."""
        tasks = self.tasks(federation_pb2.TASK_KIND_EVALUATE, round_number)
        if tasks is None:
            return None
        version = tasks[HONEST[0]].model_version
        return tasks, (version, self.vehicles[HONEST[0]].download(version))


def run_soak(settings: SoakSettings, work_dir: Path) -> SoakResult:
    """Start a server, soak it in round 1's fit and evaluation phases, then run a normal round 2."""
    started = time.perf_counter()
    rng = random.Random(settings.seed)
    fit_count = round(settings.requests * FIT_SHARE)
    plans = {
        STAGE_FIT: plan_stage(STAGE_FIT, fit_count, settings.requests, rng),
        STAGE_EVALUATE: plan_stage(STAGE_EVALUATE, settings.requests - fit_count, settings.requests, rng),
    }
    server = ServerProcess(work_dir / "state", work_dir / "server.log")
    federation = Federation(server.address, settings.seed)
    try:
        for vehicle in federation.vehicles.values():
            vehicle.register()
        fit_tasks = federation.tasks(federation_pb2.TASK_KIND_FIT, 1)
        if fit_tasks is None:
            raise RuntimeError(f"round 1 did not start: {server.log_path.read_text()[-2000:]}")
        base = federation.vehicles[HONEST[0]].download(0)
        first = federation.valid_upload(HONEST[0], fit_tasks[HONEST[0]], base)
        if first is None:
            raise RuntimeError("the honest vehicle's valid update of round 1 was refused")
        tally = Tally(accepted_payloads=[first])
        rss_start_mb = server.memory_mb()[0]
        sampler = RssSampler(server)
        soak_started = time.monotonic()
        runner = StageRunner(settings, server.address, tally, soak_started + settings.seconds)

        racing: list[str] = []

        def finish_fit(client_id: str, task: federation_pb2.Task) -> None:
            """Every open task gets a valid update; the lenient attacker's is sent several times at once."""
            if client_id == LENIENT_ATTACKER:
                payload, codes = federation.racing_upload(client_id, task, base)
                racing.extend(codes)
                tally.accepted_payloads.extend([payload] * codes.count("OK"))
                return
            payload = federation.valid_upload(client_id, task, base)
            if payload is not None:
                tally.accepted_payloads.append(payload)

        fit_stage = Stage(STAGE_FIT, fit_tasks, fit_tasks, base, first, b"", {fit_tasks[HONEST[0]].task_id})
        stalled_heartbeat_s = federation.heartbeat_while_stalled(STRICT_ATTACKERS[0], fit_tasks[STRICT_ATTACKERS[0]])
        runner.run(fit_stage, plans[STAGE_FIT], finish_fit)
        closed = federation.model_after(1)
        soak_round = check_round(1, (0, base), None if closed is None else closed[1], tally.accepted_payloads)
        normal_round = RoundCheck(2, soak_round.version_after, -1, 0, None, False)
        if closed is not None:
            eval_tasks, model = closed
            first_report = valid_report(HONEST[0], eval_tasks[HONEST[0]])
            if not federation.vehicles[HONEST[0]].report(first_report):
                raise RuntimeError("the honest vehicle's valid evaluation report of round 1 was refused")
            eval_stage = Stage(
                STAGE_EVALUATE, eval_tasks, fit_tasks, base, first, first_report.SerializeToString(), {first_report.task_id}
            )
            runner.run(eval_stage, plans[STAGE_EVALUATE], lambda cid, task: federation.vehicles[cid].report(valid_report(cid, task)))
            normal_round = _normal_round(federation, model)
        soak_s = time.monotonic() - soak_started
        sampler.stop()
        alive = server.alive()
        rss_end_mb, hwm_end_mb = server.memory_mb() if alive else (math.nan, math.nan)
        return SoakResult(
            settings=settings,
            requests_planned=sum(len(plan) for plan in plans.values()),
            requests_sent=tally.sent,
            by_rpc=_nested(tally.by_rpc),
            by_case=_nested(tally.by_case),
            details=_nested(tally.details),
            failures=tally.failures,
            wrongly_accepted=tally.wrongly_accepted,
            unanswered=tally.unanswered,
            server_alive=alive,
            server_log_errors=server.logged_errors(),
            rss_start_mb=rss_start_mb,
            rss_max_mb=sampler.max_rss_mb,
            hwm_end_mb=hwm_end_mb,
            rss_end_mb=rss_end_mb,
            racing_duplicates=dict(Counter(racing)),
            stalled_heartbeat_s=stalled_heartbeat_s,
            soak_round=soak_round,
            normal_round=normal_round,
            soak_s=soak_s,
            wall_s=time.perf_counter() - started,
        )
    finally:
        federation.close()
        server.stop()


def _normal_round(federation: Federation, before: tuple[int, dict[str, torch.Tensor]]) -> RoundCheck:
    """Round 2 with every vehicle behaving: the model must step by the weighted mean of their deltas."""
    tasks = federation.tasks(federation_pb2.TASK_KIND_FIT, 2)
    if tasks is None:
        return RoundCheck(2, before[0], -1, 0, None, False)
    acknowledged = [p for cid, task in tasks.items() if (p := federation.valid_upload(cid, task, before[1])) is not None]
    closed = federation.model_after(2)
    return check_round(2, before, None if closed is None else closed[1], acknowledged)


# --- report ----------------------------------------------------------------------------------


def print_report(result: SoakResult, out_file: Path) -> None:
    codes = sorted({code for counts in result.by_rpc.values() for code in counts})
    width = max(len(code) for code in codes)
    print(f"{result.requests_sent} of {result.requests_planned} hostile requests in {result.soak_s:.1f} s "
          f"({result.settings.threads} threads), seed {result.settings.seed}")
    print("cases (requests) per group: " + ", ".join(
        f"{group} {cases} ({sent})" for group, (cases, sent) in result.by_group.items()) + "\n")
    print(f"{'status':<{width}}  " + "  ".join(f"{rpc:>16}" for rpc in RPCS))
    for code in codes:
        print(f"{code:<{width}}  " + "  ".join(f"{result.by_rpc.get(rpc, {}).get(code, 0):>16}" for rpc in RPCS))
    for title, failures in (("UNKNOWN/INTERNAL", result.failures), ("wrongly accepted", result.wrongly_accepted),
                            ("unanswered", result.unanswered)):
        print(f"\n{title}: {len(failures)}")
        for case, count in Counter(f.case for f in failures).most_common():
            example = next(f for f in failures if f.case == case)
            print(f"  {case} x{count}: {example.code} {example.details[:160]}")
    print(f"\nERROR lines and tracebacks in the server's log: {len(result.server_log_errors)}")
    for line in result.server_log_errors[:10]:
        print(f"  {line[:200]}")
    print(f"\nserver RSS: {result.rss_start_mb:.1f} MB at the start, {result.rss_max_mb:.1f} MB largest sampled, "
          f"VmHWM {result.hwm_end_mb:.1f} MB at the end: growth {result.rss_growth_mb:.1f} MB (goal < {GOAL_RSS_GROWTH_MB:.0f})")
    print(f"{RACING_COPIES} simultaneous uploads of one update: {result.racing_duplicates}")
    print(f"heartbeat answered in {result.stalled_heartbeat_s:.3f} s while {STALLED_STREAMS} upload streams stalled "
          f"after their header (goal < {GOAL_STALLED_HEARTBEAT_S:.0f} s)")
    for check in (result.soak_round, result.normal_round):
        print(f"round {check.round}: model v{check.version_before} -> v{check.version_after}, {check.acknowledged} "
              f"acknowledged updates, max |model - expected| {check.max_abs_error}: {'ok' if check.ok else 'WRONG'}")
    print(f"uncovered cases: {result.uncovered_cases or 'none'}")
    for goal, met in result.goals().items():
        print(f"goal {goal}: {'yes' if met else 'NO'}")
    print(f"wrote {out_file}")


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--requests", type=int, default=SoakSettings.requests, help="hostile requests (default: 10000)")
    parser.add_argument("--seconds", type=float, default=SoakSettings.seconds, help="stop sending after this long (default: 150)")
    parser.add_argument("--threads", type=int, default=SoakSettings.threads, help="concurrent senders (default: 6)")
    parser.add_argument("--seed", type=int, default=SoakSettings.seed, help="seed of the plan and of the requests")
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT, help=f"result JSON (default: {DEFAULT_OUT})")
    args = parser.parse_args(argv)
    if args.requests < len(CASES) or args.seconds <= 0 or args.threads < 1:
        parser.error(f"--requests must be >= {len(CASES)} (one per case), --seconds > 0, --threads >= 1")
    torch.set_num_threads(1)
    settings = SoakSettings(args.requests, args.seconds, args.threads, args.seed)
    with tempfile.TemporaryDirectory(prefix="hostile-soak-") as work_dir:
        result = run_soak(settings, Path(work_dir))
    summary = {
        "benchmark": "hostile_soak",
        "command": shlex.join([sys.executable, *sys.argv]),
        "machine": {"cpu_count": os.cpu_count(), "platform": platform.platform(), "python": platform.python_version(),
                    "grpc": grpc.__version__, "load_average_at_end": list(os.getloadavg())},
        **result.to_json(),
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(summary, indent=2, default=str) + "\n")
    print_report(result, args.out)
    return 0 if all(result.goals().values()) else 1


if __name__ == "__main__":
    sys.exit(main())
