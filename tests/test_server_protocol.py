"""The aggregation server over real gRPC on loopback: rounds, deadlines, quorum, bad input."""

from __future__ import annotations

import asyncio
import threading
import time
import urllib.request

import grpc
import pytest
import torch
from grpc_health.v1 import health_pb2, health_pb2_grpc

from fedvru.proto import federation_pb2, tensor_pb2
from conftest import RawClient, metric, update_message

pytestmark = pytest.mark.timeout(120)


def _zero_delta(client: RawClient, task: federation_pb2.Task) -> dict[str, torch.Tensor]:
    return {name: torch.zeros_like(t) for name, t in client.download(task.model_version).items()}


def _wait_for(condition, timeout_s: float = 20.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        assert time.monotonic() < deadline, "condition not reached in time"
        time.sleep(0.05)


def test_round_aggregates_weighted_deltas_from_two_clients(make_server, raw_client) -> None:
    server = make_server(min_available_clients=2, min_fit_clients=2, min_fit_results=2, strategy="fedavg", round_timeout_s=60.0)
    a, b = raw_client(server.port), raw_client(server.port)
    a.register(num_train=30)
    b.register(num_train=10)
    task_a, task_b = a.pull_task(), b.pull_task()
    assert task_a.round == task_b.round == 1 and task_a.config.proximal_mu == 0.0
    base = a.download(task_a.model_version)
    delta_a = {n: torch.full_like(t, 1.0) for n, t in base.items()}
    delta_b = {n: torch.full_like(t, -1.0) for n, t in base.items()}
    assert a.upload_delta(task_a, delta_a, num_examples=30).accepted
    assert b.upload_delta(task_b, delta_b, num_examples=10).accepted
    _wait_for(lambda: server.service.model_version == 1)
    new = a.download(1)
    for name, tensor in base.items():  # (30·1 + 10·−1) / 40 = 0.5
        assert torch.allclose(new[name], tensor + 0.5, atol=1e-6)
    assert metric(server, "fedvru_updates_accepted_total") == 2
    assert metric(server, "fedvru_rounds_completed_total") == 1
    assert server.service.history()[0]["completed"] == 2


@pytest.mark.parametrize("chunk_bytes", [1 << 20, 1024])
def test_a_model_that_fits_in_one_chunk_travels_inline_with_its_task(make_server, raw_client, chunk_bytes: int) -> None:
    server = make_server(min_available_clients=1, min_fit_clients=1, chunk_bytes=chunk_bytes, round_timeout_s=60.0)
    client = raw_client(server.port)
    client.register()
    task = client.pull_task()
    downloaded = b"".join(
        chunk.data
        for chunk in client.stub.DownloadModel(
            federation_pb2.DownloadModelRequest(client_id=client.client_id, version=task.model_version), timeout=10
        )
    )
    fits = len(downloaded) <= chunk_bytes
    assert fits == (chunk_bytes == 1 << 20)  # the test's small model fits 1 MiB, not 1 KiB
    assert task.model_payload == (downloaded if fits else b"")
    # every byte sent counts, inline or downloaded
    assert metric(server, "fedvru_bytes_down_total") == len(downloaded) * (2 if fits else 1)


def test_long_poll_answers_as_soon_as_work_exists(make_server, raw_client) -> None:
    server = make_server(min_available_clients=2, max_long_poll_s=30.0)
    first, second = raw_client(server.port), raw_client(server.port)
    first.register()
    empty = first.pull(max_wait_s=0.3)  # nothing to do yet: answered at the end of its wait
    assert not empty.HasField("task") and empty.retry_after_ms > 0
    answered: list[tuple[float, federation_pb2.PullTaskResponse]] = []
    waiting = threading.Thread(target=lambda: answered.append((time.monotonic(), first.pull(max_wait_s=30.0))))
    waiting.start()
    time.sleep(0.5)  # the pull is now held open by the server
    registered_at = time.monotonic()
    second.register()  # the round can start: the held pull must be answered now, not after 30 s
    waiting.join(timeout=25)
    assert answered, "the held pull was not answered"
    answered_at, response = answered[0]
    assert response.HasField("task") and response.task.round == 1
    assert answered_at - registered_at < 10.0  # far below the 30 s the pull could have been held


def test_straggler_does_not_block_and_its_late_update_is_rejected(make_server, raw_client) -> None:
    server = make_server(min_available_clients=2, min_fit_clients=2, round_timeout_s=1.5)
    fast, slow = raw_client(server.port), raw_client(server.port)
    fast.register()
    slow.register()
    task_fast, task_slow = fast.pull_task(), slow.pull_task()
    slow_delta = _zero_delta(slow, task_slow)
    started = time.monotonic()
    assert fast.upload_delta(task_fast, _zero_delta(fast, task_fast)).accepted
    _wait_for(lambda: server.service.model_version == 1)
    assert time.monotonic() - started < 8.0  # the 1.5 s deadline, not the straggler, closed the round
    with pytest.raises(grpc.RpcError) as late:
        slow.upload_delta(task_slow, slow_delta)
    assert late.value.code() == grpc.StatusCode.FAILED_PRECONDITION
    assert "closed" in late.value.details()
    with pytest.raises(grpc.RpcError) as repeated:  # a vehicle repeating its late upload is refused, counted once
        slow.upload_delta(task_slow, slow_delta)
    assert repeated.value.code() == grpc.StatusCode.FAILED_PRECONDITION
    assert metric(server, "fedvru_updates_late_total") == 1
    assert metric(server, "fedvru_updates_rejected_total", reason="late") == 2
    assert metric(server, "fedvru_stragglers_total") == 1
    entry = server.service.history()[0]
    assert (entry["completed"], entry["stragglers"], entry["late"]) == (1, 1, 1)


def test_quorum_not_met_fails_the_round_and_retries_it(make_server, raw_client) -> None:
    server = make_server(min_available_clients=2, min_fit_clients=2, min_fit_results=2, round_timeout_s=1.0)
    a, b = raw_client(server.port), raw_client(server.port)
    a.register()
    b.register()
    first_try = a.pull_task()
    b.pull_task()
    assert a.upload_delta(first_try, _zero_delta(a, first_try)).accepted
    _wait_for(lambda: metric(server, "fedvru_rounds_failed_total") == 1)
    assert server.service.model_version == 0  # one update is not a quorum of two
    retry_a, retry_b = a.pull_task(), b.pull_task()
    assert retry_a.round == 1 and retry_a.task_id != first_try.task_id
    for client, task in ((a, retry_a), (b, retry_b)):
        assert client.upload_delta(task, _zero_delta(client, task)).accepted
    _wait_for(lambda: server.service.model_version == 1)
    assert server.service.history()[0]["failed_attempts"] == 1


def test_federated_evaluation_is_weighted_by_sample_count(make_server, raw_client) -> None:
    server = make_server(min_available_clients=2, min_fit_clients=2, min_fit_results=2, eval_every=1, num_rounds=1)
    a, b = raw_client(server.port), raw_client(server.port)
    a.register(num_test=30)
    b.register(num_test=10)
    for client in (a, b):
        task = client.pull_task()
        client.upload_delta(task, _zero_delta(client, task))
    for client, (ade, fde, n) in ((a, (1.0, 2.0, 30)), (b, (3.0, 6.0, 10))):
        task = client.pull_task()
        assert task.kind == federation_pb2.TASK_KIND_EVALUATE and task.model_version == 1
        client.stub.ReportEvaluation(
            federation_pb2.EvaluationReport(
                client_id=client.client_id, task_id=task.task_id, round=task.round, num_examples=n, ade_m=ade, fde_m=fde
            ),
            timeout=5,
        )
    _wait_for(lambda: server.service.finished)
    entry = server.service.history()[0]
    assert entry["ade"] == pytest.approx(1.5) and entry["fde"] == pytest.approx(3.0)
    assert metric(server, "fedvru_eval_ade_meters") == pytest.approx(1.5)
    assert a.pull(max_wait_s=0.1).federation_finished


def test_metrics_endpoint_serves_prometheus_text(make_server, raw_client, unused_tcp_port) -> None:
    server = make_server(metrics_port=unused_tcp_port)
    raw_client(server.port).register()
    body = urllib.request.urlopen(f"http://127.0.0.1:{server.metrics_port}/metrics", timeout=5).read().decode()
    for name in ("fedvru_round_current", "fedvru_clients_connected 1.0", "fedvru_round_duration_seconds_bucket"):
        assert name in body


# -- bad input: every case gets a status naming the problem, is counted, and changes nothing --


@pytest.fixture
def open_round(make_server, raw_client):
    server = make_server(min_available_clients=1, round_timeout_s=30.0)
    client = raw_client(server.port)
    client.register(num_train=100)
    task = client.pull_task()
    base = client.download(task.model_version)
    return server, client, task, base


def _expect(call, code: grpc.StatusCode, text: str) -> None:
    with pytest.raises(grpc.RpcError) as error:
        call()
    assert error.value.code() == code, error.value.details()
    assert text in error.value.details()


def _bad_updates(task: federation_pb2.Task, base: dict[str, torch.Tensor]) -> list[tuple[str, bytes, grpc.StatusCode, str]]:
    zero = {n: torch.zeros_like(t) for n, t in base.items()}
    name = next(iter(base))
    nan = {**zero, name: torch.full_like(base[name], float("nan"))}
    nan_message = update_message(task, zero)
    nan_message.tensors[0].data = nan[name].numpy().tobytes()
    return [
        ("garbage", b"\xff\x00garbage-bytes" * 10, grpc.StatusCode.INVALID_ARGUMENT, "not a ModelUpdate"),
        ("unknown tensor", update_message(task, {**zero, "evil.weight": torch.zeros(3)}).SerializeToString(),
         grpc.StatusCode.INVALID_ARGUMENT, "unknown tensor"),
        ("missing tensor", update_message(task, {name: zero[name]}).SerializeToString(),
         grpc.StatusCode.INVALID_ARGUMENT, "lacks tensor"),
        ("wrong shape", update_message(task, {**zero, name: torch.zeros(2, 2)}).SerializeToString(),
         grpc.StatusCode.INVALID_ARGUMENT, "shape"),
        ("wrong dtype", update_message(task, {**zero, name: torch.zeros_like(base[name], dtype=torch.int64)}).SerializeToString(),
         grpc.StatusCode.INVALID_ARGUMENT, "dtype"),
        ("NaN", nan_message.SerializeToString(), grpc.StatusCode.INVALID_ARGUMENT, "NaN"),
        ("wrong round", update_message(task, zero, round=task.round + 5).SerializeToString(),
         grpc.StatusCode.FAILED_PRECONDITION, "round"),
        ("stale base", update_message(task, zero, base_model_version=task.model_version - 1).SerializeToString(),
         grpc.StatusCode.FAILED_PRECONDITION, "version"),
        ("inflated weight", update_message(task, zero, num_examples=10**9).SerializeToString(),
         grpc.StatusCode.INVALID_ARGUMENT, "num_examples"),
        ("bad kind", update_message(task, zero, kind=tensor_pb2.UPDATE_KIND_UNSPECIFIED).SerializeToString(),
         grpc.StatusCode.INVALID_ARGUMENT, "kind"),
    ]


def test_each_malformed_update_is_refused_counted_and_harmless(open_round) -> None:
    server, client, task, base = open_round
    cases = _bad_updates(task, base)
    for label, payload, code, text in cases:
        _expect(lambda: client.upload_bytes(task.task_id, payload), code, text)
    rejected = sum(
        metric(server, "fedvru_updates_rejected_total", reason=r)
        for r in ("malformed_message", "unknown_tensor", "missing_tensor", "wrong_shape", "wrong_dtype", "non_finite",
                  "wrong_round", "stale_base", "bad_num_examples", "bad_update_kind")
    )
    assert rejected == len(cases)
    assert metric(server, "fedvru_updates_accepted_total") == 0
    # the task is still open and a good update is still taken, exactly once
    assert client.upload_delta(task, {n: torch.zeros_like(t) for n, t in base.items()}).accepted
    _expect(
        lambda: client.upload_delta(task, {n: torch.zeros_like(t) for n, t in base.items()}),
        grpc.StatusCode.ALREADY_EXISTS, "already",
    )
    assert metric(server, "fedvru_updates_accepted_total") == 1


def test_framing_identity_and_garbage_requests_are_refused(open_round, raw_client) -> None:
    server, client, task, base = open_round
    payload = update_message(task, {n: torch.zeros_like(t) for n, t in base.items()}).SerializeToString()
    stub = client.stub

    def upload(chunks):
        return stub.UploadUpdate(iter(chunks), timeout=5)

    header = federation_pb2.UpdateChunk(
        header=federation_pb2.UpdateHeader(client_id=client.client_id, task_id=task.task_id, total_bytes=len(payload))
    )
    _expect(lambda: upload([federation_pb2.UpdateChunk(data=payload)]), grpc.StatusCode.INVALID_ARGUMENT, "header")
    _expect(lambda: upload([header, federation_pb2.UpdateChunk(data=payload[:10])]), grpc.StatusCode.INVALID_ARGUMENT, "ended at")
    _expect(lambda: upload([header, federation_pb2.UpdateChunk(data=payload + b"x")]), grpc.StatusCode.INVALID_ARGUMENT, "exceeds")
    huge = federation_pb2.UpdateChunk(
        header=federation_pb2.UpdateHeader(client_id=client.client_id, task_id=task.task_id, total_bytes=1 << 40)
    )
    _expect(lambda: upload([huge]), grpc.StatusCode.RESOURCE_EXHAUSTED, "bytes")
    _expect(lambda: upload([header, federation_pb2.UpdateChunk(data=b"\0" * (5 << 20))]), grpc.StatusCode.RESOURCE_EXHAUSTED, "chunk")
    stranger = federation_pb2.UpdateChunk(
        header=federation_pb2.UpdateHeader(client_id="nobody", task_id=task.task_id, total_bytes=len(payload))
    )
    _expect(lambda: upload([stranger, federation_pb2.UpdateChunk(data=payload)]), grpc.StatusCode.NOT_FOUND, "unknown client")
    other = raw_client(server.port)
    other.register()
    _expect(lambda: other.upload_bytes(task.task_id, payload), grpc.StatusCode.PERMISSION_DENIED, "not assigned")
    _expect(lambda: client.upload_bytes("no-such-task", payload), grpc.StatusCode.INVALID_ARGUMENT, "names task")
    _expect(
        lambda: stub.PullTask(federation_pb2.PullTaskRequest(client_id="nobody"), timeout=5),
        grpc.StatusCode.NOT_FOUND, "unknown client",
    )
    _expect(
        lambda: stub.Register(federation_pb2.RegisterRequest(client_id="bad id!"), timeout=5),
        grpc.StatusCode.INVALID_ARGUMENT, "client id",
    )
    _expect(
        lambda: list(stub.DownloadModel(federation_pb2.DownloadModelRequest(client_id=client.client_id, version=99), timeout=5)),
        grpc.StatusCode.NOT_FOUND, "version 99",
    )
    raw_register = client.channel.unary_unary("/fedvru.v1.Federation/Register")
    _expect(lambda: raw_register(b"\xff\xff\xff\xff garbage", timeout=5), grpc.StatusCode.INVALID_ARGUMENT, "RegisterRequest")
    assert metric(server, "fedvru_requests_rejected_total", method="Register", reason="malformed_message") == 1
    assert metric(server, "fedvru_requests_rejected_total", method="UploadUpdate", reason="oversized_chunk") == 1
    assert metric(server, "fedvru_updates_accepted_total") == 0
    assert client.upload_bytes(task.task_id, payload).accepted  # nothing above changed the open round


def test_bad_evaluation_reports_are_refused(make_server, raw_client) -> None:
    server = make_server(eval_every=1, num_rounds=1)
    client = raw_client(server.port)
    client.register(num_test=20)
    task = client.pull_task()
    client.upload_delta(task, _zero_delta(client, task))
    evaluation = client.pull_task()
    assert evaluation.kind == federation_pb2.TASK_KIND_EVALUATE

    def report(**fields):
        values = dict(client_id=client.client_id, task_id=evaluation.task_id, round=evaluation.round, num_examples=20,
                      ade_m=0.5, fde_m=1.0)
        values.update(fields)
        return client.stub.ReportEvaluation(federation_pb2.EvaluationReport(**values), timeout=5)

    _expect(lambda: report(ade_m=float("nan")), grpc.StatusCode.INVALID_ARGUMENT, "finite")
    _expect(lambda: report(num_examples=21), grpc.StatusCode.INVALID_ARGUMENT, "num_examples")
    _expect(lambda: report(task_id=task.task_id), grpc.StatusCode.INVALID_ARGUMENT, "fit task")
    _expect(lambda: report(round=7), grpc.StatusCode.FAILED_PRECONDITION, "round")
    report()
    _expect(report, grpc.StatusCode.ALREADY_EXISTS, "already")


# -- a burst of calls while the server is busy waits for it instead of being dropped --


async def _burst_of_health_checks(port: int, calls: int) -> dict[str, int]:
    outcomes: dict[str, int] = {}
    async with grpc.aio.insecure_channel(f"127.0.0.1:{port}") as channel:
        stub = health_pb2_grpc.HealthStub(channel)
        await stub.Check(health_pb2.HealthCheckRequest(), timeout=10)  # connected before the burst

        async def check() -> None:
            try:
                await stub.Check(health_pb2.HealthCheckRequest(), timeout=30)
                outcome = "OK"
            except grpc.aio.AioRpcError as error:
                outcome = error.code().name
            outcomes[outcome] = outcomes.get(outcome, 0) + 1

        await asyncio.gather(*(check() for _ in range(calls)))
    return outcomes


@pytest.mark.parametrize(("max_pending_calls", "all_answered"), [(20_000, True), (100, False)])
def test_calls_arriving_while_the_server_is_busy_wait_up_to_max_pending_calls(
    make_server, max_pending_calls: int, all_answered: bool
) -> None:
    """gRPC holds calls no handler has taken yet; past its pending limit it drops them (CANCELLED).

    A round's sampled vehicles call at once while the server's event loop is busy, so the
    server's limit (``max_pending_calls``) must hold such a burst; the small limit shows the
    drop the default of gRPC (1,000) caused at 5,000 vehicles.
    """
    server = make_server(max_pending_calls=max_pending_calls)
    busy_s = 2.0
    server._runtime.loop.call_soon_threadsafe(time.sleep, busy_s)  # the loop takes no call meanwhile
    outcomes = asyncio.run(_burst_of_health_checks(server.port, 1_500))
    assert sum(outcomes.values()) == 1_500
    if all_answered:
        assert outcomes == {"OK": 1_500}
    else:
        assert outcomes.get("OK", 0) < 1_500 and set(outcomes) <= {"OK", "CANCELLED"}, outcomes
