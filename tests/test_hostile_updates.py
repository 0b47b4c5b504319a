"""A vehicle the server does not control: each attack of issue 10 is refused and changes nothing.

Every test asserts the status code, the refusal's reason, and that the server's durable state
(model bytes, store rows, journal files) is what it was before the attack; honest vehicles keep
being served.
"""

from __future__ import annotations

import hashlib
import logging
import re
import sqlite3
import struct
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import grpc
import pytest
import torch

from fedvru.client.config import ClientConfig
from fedvru.common.retry_policy import reconnect_window_s
from fedvru.proto import federation_pb2, tensor_pb2
from fedvru.server.app import RunningServer
from fedvru.server.config import ServerConfig
from fedvru.server.devcerts import generate_dev_pki
from fedvru.server.validation import update_size_bound
from conftest import RawClient, metric, update_message
from test_security import revoke, tls, tls_settings, token

pytestmark = pytest.mark.timeout(120)

JPEG_AND_GPS = b"\xff\xd8\xff\xe0\x00\x10JFIF\x00" + b"GPS 48.137154,11.576124 " * 40


@dataclass(frozen=True)
class DurableState:
    """What an attack must not change: the served model, the store's rows and every file on disk."""

    model_version: int
    model_sha256: str
    rows: dict[str, int]
    files: dict[str, str]


def durable_state(server: RunningServer) -> DurableState:
    state_dir = server.config.state_dir
    with sqlite3.connect(f"file:{state_dir / 'federation.sqlite3'}?mode=ro", uri=True) as db:
        rows = {table: db.execute(f"SELECT COUNT(*) FROM {table}").fetchone()[0] for table in ("clients", "updates", "models")}
    files = {
        str(path.relative_to(state_dir)): hashlib.sha256(path.read_bytes()).hexdigest()
        for folder in ("models", "updates")
        for path in sorted((state_dir / folder).glob("*"))
    }
    service = server.service
    return DurableState(service.model_version, service.model.sha256, rows, files)


def expect_refusal(call, code: grpc.StatusCode, text: str) -> grpc.RpcError:
    with pytest.raises(grpc.RpcError) as raised:
        call()
    assert raised.value.code() == code, raised.value.details()
    assert text in (raised.value.details() or ""), raised.value.details()
    return raised.value


def reason_of(error: grpc.RpcError) -> str:
    return dict(error.trailing_metadata() or ()).get("fedvru-reason", "")


@pytest.fixture
def fit_task(make_server, raw_client) -> tuple[RunningServer, RawClient, federation_pb2.Task, dict[str, torch.Tensor]]:
    """A server whose round 1 is open, with one registered vehicle holding its task."""
    server = make_server(round_timeout_s=60.0, strategy="fedavg")
    client = raw_client(server.port)
    client.register(num_train=100)
    task = client.pull_task()
    return server, client, task, client.download(task.model_version)


def zeros_like(state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    return {name: torch.zeros_like(tensor) for name, tensor in state.items()}


def peak_rss_kib() -> int:
    return int(re.search(r"VmHWM:\s+(\d+)", Path("/proc/self/status").read_text()).group(1))


def reset_peak_rss() -> None:
    Path("/proc/self/clear_refs").write_text("5")  # Linux: VmHWM restarts from the current RSS


# -- 1. model poisoning ---------------------------------------------------------------------


def test_float64_values_that_overflow_float32_are_refused(fit_task) -> None:
    server, client, task, base = fit_task
    before = durable_state(server)
    update = update_message(task, zeros_like(base))
    message = min(update.tensors, key=lambda m: len(m.data))  # FLOAT64 1e300: finite in float64, Inf in float32
    numel = len(message.data) // 4
    message.dtype = tensor_pb2.DTYPE_FLOAT64
    message.data = struct.pack(f"<{numel}d", *([1e300] * numel))
    error = expect_refusal(lambda: client.upload_bytes(task.task_id, update.SerializeToString()),
                           grpc.StatusCode.INVALID_ARGUMENT, "dtype")
    assert reason_of(error) == "wrong_dtype"
    assert durable_state(server) == before
    assert client.upload_delta(task, zeros_like(base)).accepted  # the honest update still goes in


def test_float32_values_near_the_maximum_are_refused_by_the_norm_bound(fit_task) -> None:
    server, client, task, base = fit_task
    before = durable_state(server)
    huge = {name: torch.full_like(tensor, 3e38) for name, tensor in base.items()}
    error = expect_refusal(lambda: client.upload_delta(task, huge, num_examples=10), grpc.StatusCode.INVALID_ARGUMENT, "L2 norm")
    assert reason_of(error) == "update_norm"
    assert metric(server, "fedvru_updates_rejected_total", reason="update_norm") == 1
    assert durable_state(server) == before


def test_update_above_the_configured_norm_is_refused_and_one_below_accepted(make_server, raw_client) -> None:
    server = make_server(max_update_l2_norm=2.0)
    client = raw_client(server.port)
    client.register()
    task = client.pull_task()
    base = client.download(task.model_version)
    name = next(iter(base))
    over = {**zeros_like(base), name: torch.zeros_like(base[name]).flatten().index_fill_(0, torch.tensor([0]), 2.5).view_as(base[name])}
    expect_refusal(lambda: client.upload_delta(task, over), grpc.StatusCode.INVALID_ARGUMENT, "above the server's limit of 2")
    under = {**zeros_like(base), name: torch.zeros_like(base[name]).flatten().index_fill_(0, torch.tensor([0]), 1.5).view_as(base[name])}
    assert client.upload_delta(task, under).accepted


def test_a_full_update_is_bounded_by_its_difference_to_the_model(make_server, raw_client) -> None:
    server = make_server(update_kind="full")
    client = raw_client(server.port)
    client.register()
    task = client.pull_task()
    base = client.download(task.model_version)
    before = durable_state(server)
    far = {n: t + 1e6 for n, t in base.items()}
    error = expect_refusal(
        lambda: client.upload_delta(task, far, kind=tensor_pb2.UPDATE_KIND_FULL), grpc.StatusCode.INVALID_ARGUMENT, "L2 norm"
    )
    assert reason_of(error) == "update_norm"
    assert durable_state(server) == before
    near = {n: t + 0.01 for n, t in base.items()}
    assert client.upload_delta(task, near, kind=tensor_pb2.UPDATE_KIND_FULL).accepted


def test_an_aggregate_that_overflows_is_not_committed_and_the_round_is_retried(make_server, raw_client) -> None:
    # The norm bound is what prevents this; an operator who lifts it still never gets an Inf model.
    server = make_server(max_update_l2_norm=1e39, strategy="fedavg", round_timeout_s=60.0)
    client = raw_client(server.port)
    client.register(num_train=100)
    task = client.pull_task()
    base = client.download(task.model_version)
    name = next(iter(base))
    spike = zeros_like(base)
    spike[name].view(-1)[0] = 3e38  # norm 3e38 <= 1e39, but 10 · 3e38 overflows the float32 sum
    before = durable_state(server)
    assert client.upload_delta(task, spike, num_examples=10).accepted
    retry = client.pull_task()
    assert (retry.round, retry.model_version) == (1, 0) and retry.task_id != task.task_id
    assert metric(server, "fedvru_aggregates_refused_total") == 1
    assert metric(server, "fedvru_rounds_failed_total") == 1
    assert (server.service.model_version, server.service.model.sha256) == (before.model_version, before.model_sha256)
    step = {n: torch.full_like(t, 0.25) for n, t in base.items()}
    assert client.upload_delta(retry, step, num_examples=10).accepted
    deadline = time.monotonic() + 20
    while server.service.model_version != 1:
        assert time.monotonic() < deadline
        time.sleep(0.05)
    for n, tensor in client.download(1).items():
        assert torch.allclose(tensor, base[n] + 0.25, atol=1e-6)


# -- 2. memory amplification ----------------------------------------------------------------


def test_a_tiny_tensor_declaring_2_to_the_28_values_allocates_nothing(fit_task) -> None:
    server, client, task, base = fit_task
    update = update_message(task, zeros_like(base))
    for message in update.tensors[:5]:  # five 15-byte top-k tensors, each declaring 2^28 values
        message.Clear()
        message.name, message.dtype, message.encoding = next(iter(base)), tensor_pb2.DTYPE_FLOAT32, tensor_pb2.ENCODING_TOPK_SPARSE
        message.shape[:] = [1 << 28]
        message.indices[:] = [5]
        message.data = b"\0\0\x80?"
    before = durable_state(server)
    reset_peak_rss()
    start_kib = peak_rss_kib()
    error = expect_refusal(lambda: client.upload_bytes(task.task_id, update.SerializeToString()), grpc.StatusCode.INVALID_ARGUMENT, "")
    assert reason_of(error) in {"wrong_shape", "duplicate_tensor"}
    assert peak_rss_kib() - start_kib < 50 * 1024
    assert durable_state(server) == before


def test_uploads_beyond_the_models_own_size_are_refused_at_the_header(fit_task) -> None:
    server, client, task, base = fit_task
    bound = update_size_bound(base)
    assert server.service.max_update_bytes == bound
    valid = update_message(task, {n: torch.randn_like(t) for n, t in base.items()}, encoding=tensor_pb2.ENCODING_TOPK_SPARSE)
    assert len(valid.SerializeToString()) <= bound  # the largest honest encoding fits
    header = federation_pb2.UpdateChunk(
        header=federation_pb2.UpdateHeader(client_id=client.client_id, task_id=task.task_id, total_bytes=bound + 1)
    )
    sent: list[int] = []

    def chunks() -> Iterator[federation_pb2.UpdateChunk]:
        yield header
        for _ in range(1000):  # never read: the header already says too much
            sent.append(1)
            yield federation_pb2.UpdateChunk(data=b"\0" * 1024)

    expect_refusal(lambda: client.stub.UploadUpdate(chunks(), timeout=10), grpc.StatusCode.RESOURCE_EXHAUSTED, "any update of this model")
    for total_bytes in (0, -5):
        bad = federation_pb2.UpdateChunk(
            header=federation_pb2.UpdateHeader(client_id=client.client_id, task_id=task.task_id, total_bytes=total_bytes)
        )
        error = expect_refusal(lambda: client.stub.UploadUpdate(iter([bad]), timeout=10), grpc.StatusCode.INVALID_ARGUMENT, "announces")
        assert reason_of(error) == "bad_total_bytes"


# -- 3. one vehicle stalls everyone -----------------------------------------------------------


def test_a_huge_or_slow_update_does_not_delay_another_vehicle(make_server, raw_client) -> None:
    server = make_server(min_available_clients=2, min_fit_clients=2, min_fit_results=2, round_timeout_s=60.0)
    hostile, honest = raw_client(server.port), raw_client(server.port)
    hostile.register()
    honest.register()
    hostile_task, honest_task = hostile.pull_task(), honest.pull_task()
    base = honest.download(honest_task.model_version)
    head = tensor_pb2.ModelUpdate(
        round=hostile_task.round, task_id=hostile_task.task_id, base_model_version=hostile_task.model_version,
        kind=tensor_pb2.UPDATE_KIND_DELTA, num_examples=10,
    ).SerializeToString()
    one = tensor_pb2.Tensor(name="t", dtype=tensor_pb2.DTYPE_FLOAT32, shape=[1], encoding=tensor_pb2.ENCODING_RAW,
                            data=b"\0\0\0\0").SerializeToString()
    many = head + (b"\x2a" + bytes([len(one)]) + one) * 1_000_000  # field 5 (tensors), a million times: 19 MB
    expect_refusal(lambda: hostile.upload_bytes(hostile_task.task_id, many, chunk_bytes=1 << 20),
                   grpc.StatusCode.RESOURCE_EXHAUSTED, "any update of this model")  # at its header, unread
    # a hostile stream that announces the largest allowed update and trickles it in
    release = threading.Event()

    def trickle() -> Iterator[federation_pb2.UpdateChunk]:
        yield federation_pb2.UpdateChunk(
            header=federation_pb2.UpdateHeader(client_id=hostile.client_id, task_id=hostile_task.task_id,
                                               total_bytes=server.service.max_update_bytes)
        )
        yield federation_pb2.UpdateChunk(data=b"\x01" * 100)
        release.wait(20)

    outcome: list[object] = []
    stalling = threading.Thread(target=lambda: outcome.append(_call(lambda: hostile.stub.UploadUpdate(trickle(), timeout=30))))
    stalling.start()
    time.sleep(0.3)
    assert honest.upload_delta(honest_task, zeros_like(base)).accepted
    assert stalling.is_alive() and not release.is_set()  # taken while the hostile stream still holds its call open
    release.set()
    stalling.join(30)
    assert isinstance(outcome[0], grpc.RpcError) and outcome[0].code() == grpc.StatusCode.INVALID_ARGUMENT


def _call(call) -> object:
    try:
        return call()
    except grpc.RpcError as error:
        return error


# -- 4. self-assigned weight ------------------------------------------------------------------


def test_registered_example_counts_are_capped_by_the_server(make_server, raw_client) -> None:
    server = make_server(max_examples_per_client=1000)
    client = raw_client(server.port)
    client.register(num_train=10)
    before = durable_state(server)
    for num_train, num_test in ((2**63 - 1, 1), (1001, 1), (10, 2**63 - 1), (-1, 0)):
        error = expect_refusal(lambda: client.register(num_train=num_train, num_test=num_test, client_id=client.client_id),
                               grpc.StatusCode.INVALID_ARGUMENT, "max_examples_per_client")
        assert reason_of(error) == "bad_example_count"
    assert durable_state(server) == before
    assert server.service.registry.get(client.client_id).num_train_examples == 10  # the earlier registration stands
    assert ServerConfig(insecure=True).max_examples_per_client < 2**40  # the default caps too


def test_num_examples_beyond_the_registered_count_is_refused(fit_task) -> None:
    server, client, task, base = fit_task
    error = expect_refusal(lambda: client.upload_delta(task, zeros_like(base), num_examples=101),
                           grpc.StatusCode.INVALID_ARGUMENT, "num_examples")
    assert reason_of(error) == "bad_num_examples"


# -- 5. smuggled data -------------------------------------------------------------------------


def _with_unknown_field(message_bytes: bytes, field_number: int, value: bytes) -> bytes:
    tag = bytes([(field_number << 3 | 2) & 0x7F | 0x80, field_number >> 4])  # two-byte varint tag, wire type 2
    length = bytes([len(value) & 0x7F | 0x80, len(value) >> 7])
    return message_bytes + tag + length + value


def _files_containing(root: Path, needle: bytes) -> list[Path]:
    return [path for path in root.rglob("*") if path.is_file() and needle in path.read_bytes()]


def test_unknown_fields_and_undeclared_metrics_are_refused_and_never_stored(fit_task) -> None:
    server, client, task, base = fit_task
    before = durable_state(server)
    honest = update_message(task, zeros_like(base), metrics={"train_loss": 0.5})
    smuggled_top = _with_unknown_field(honest.SerializeToString(), 99, JPEG_AND_GPS)
    error = expect_refusal(lambda: client.upload_bytes(task.task_id, smuggled_top), grpc.StatusCode.INVALID_ARGUMENT, "99")
    assert reason_of(error) == "unknown_field"
    inner = update_message(task, zeros_like(base))
    inner.tensors[0].MergeFromString(_with_unknown_field(b"", 42, JPEG_AND_GPS))
    error = expect_refusal(lambda: client.upload_bytes(task.task_id, inner.SerializeToString()), grpc.StatusCode.INVALID_ARGUMENT, "42")
    assert reason_of(error) == "unknown_field"
    extra_metrics = {f"gps_{i}": float(i) for i in range(202)}
    error = expect_refusal(lambda: client.upload_delta(task, zeros_like(base), metrics={"train_loss": 0.5, **extra_metrics}),
                           grpc.StatusCode.INVALID_ARGUMENT, "202 undeclared metric")
    assert reason_of(error) == "undeclared_metric"
    assert durable_state(server) == before
    assert client.upload_delta(task, zeros_like(base), metrics={"train_loss": 0.5, "epochs_completed": 1.0}).accepted
    assert _files_containing(server.config.state_dir, b"GPS 48.137154") == []
    assert _files_containing(server.config.state_dir, b"gps_1") == []


# -- 6. log injection -------------------------------------------------------------------------


def test_free_strings_are_restricted_so_nothing_forges_a_log_line(make_server, raw_client, caplog) -> None:
    server = make_server()
    client = raw_client(server.port)
    caplog.set_level(logging.DEBUG)
    before = durable_state(server)
    for domain in ("plaza\n2026-12-18 INFO fedvru.server: round 9 closed", "x" * 65, "café"):
        request = federation_pb2.RegisterRequest(num_train_examples=10, domain=domain)
        error = expect_refusal(lambda: client.stub.Register(request, timeout=5), grpc.StatusCode.INVALID_ARGUMENT, "domain")
        assert reason_of(error) == "bad_domain"
    expect_refusal(lambda: client.register(client_id="evil\nid"), grpc.StatusCode.INVALID_ARGUMENT, "client id")
    assert "round 9 closed" not in caplog.text and all("\n" not in record.getMessage() for record in caplog.records)
    assert durable_state(server) == before
    client.stub.Register(federation_pb2.RegisterRequest(num_train_examples=10, domain="zara_01.plaza-2"), timeout=5)


# -- 7. revocation of an open stream -----------------------------------------------------------


def test_an_upload_opened_before_a_revocation_is_refused_after_it(make_server, raw_client, tmp_path: Path) -> None:
    pki = generate_dev_pki(tmp_path / "pki", ("vehicle-0", "vehicle-1"))
    server = make_server(**tls_settings(pki), tokens_file=pki.tokens_file, round_timeout_s=60.0)
    vehicle = raw_client(server.port, tls(pki, token(pki, "vehicle-0")))
    vehicle.register()
    task = vehicle.pull_task()
    payload = update_message(task, zeros_like(vehicle.download(task.model_version))).SerializeToString()
    revoked = threading.Event()

    def chunks() -> Iterator[federation_pb2.UpdateChunk]:
        yield federation_pb2.UpdateChunk(
            header=federation_pb2.UpdateHeader(client_id="vehicle-0", task_id=task.task_id, total_bytes=len(payload))
        )
        yield federation_pb2.UpdateChunk(data=payload[:10])
        revoked.wait(10)
        yield federation_pb2.UpdateChunk(data=payload[10:])

    outcome: list[object] = []
    upload = threading.Thread(target=lambda: outcome.append(_call(lambda: vehicle.stub.UploadUpdate(chunks(), timeout=20))))
    upload.start()
    time.sleep(0.5)  # the stream is open and was authenticated
    revoke(pki, "vehicle-0")
    revoked.set()
    upload.join(20)
    assert isinstance(outcome[0], grpc.RpcError), outcome
    assert outcome[0].code() == grpc.StatusCode.UNAUTHENTICATED and "revoked" in outcome[0].details()
    assert metric(server, "fedvru_updates_accepted_total") == 0
    assert not server.service.store.is_accepted(task.task_id)


# -- 9. resume grace --------------------------------------------------------------------------


def test_resume_grace_is_the_default_vehicles_reconnect_window() -> None:
    vehicle = ClientConfig(insecure=True)
    assert ServerConfig(insecure=True).resume_grace_s == reconnect_window_s(vehicle.max_backoff_s, vehicle.rpc_timeout_s)
    assert reconnect_window_s(vehicle.max_backoff_s, vehicle.rpc_timeout_s) > vehicle.max_backoff_s * 2


def test_a_resumed_round_stays_open_for_the_grace(make_server, raw_client) -> None:
    server = make_server(round_timeout_s=1.0, min_fit_results=1, resume_grace_s=30.0)
    client = raw_client(server.port)
    client.register()
    task = client.pull_task()
    server.stop(0)
    time.sleep(1.5)  # the deadline passes while the server is down
    restarted = make_server(round_timeout_s=1.0, min_fit_results=1, resume_grace_s=30.0)
    late_vehicle = raw_client(restarted.port)
    late_vehicle.client_id = client.client_id
    time.sleep(2.0)  # well past the original deadline, within the grace
    base = late_vehicle.download(task.model_version)
    assert late_vehicle.upload_delta(task, zeros_like(base)).accepted
