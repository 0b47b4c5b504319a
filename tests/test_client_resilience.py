"""A vehicle survives the server's normal refusals, network faults and its own shutdown.

Refusals are classified by their ``fedvru-reason`` label: the task's are dropped, an unknown
client id is registered again, and only the vehicle's own credentials end it. The channel bounds
gRPC's reconnect backoff, an unreachable server is named in the log, and every exit is clean.
"""

from __future__ import annotations

import contextlib
import logging
import random
import signal
import subprocess
import threading
import time
import types
from collections.abc import Callable, Iterator
from typing import Any
from pathlib import Path

import grpc
import pytest
import torch

from conftest import RawClient, fedvru_process, metric, walker_windows
from fedvru.client.agent import VehicleAgent
from fedvru.client.config import ClientConfig
from fedvru.client.connection import Backoff, FederationConnection, RefusalScope, ServerRefused, refusal_scope
from fedvru.common.retry_policy import (
    DEFAULT_INITIAL_BACKOFF_S,
    DEFAULT_MAX_BACKOFF_S,
    DEFAULT_RPC_TIMEOUT_S,
    grpc_reconnect_options,
)
from fedvru.common.data.windows import SceneWindow
from fedvru.proto import federation_pb2
from fedvru.server.app import RunningServer

Code = grpc.StatusCode


class WalkerProvider:
    """A vehicle's local data: a few windows of constant-velocity walkers."""

    domain = "test"

    def train_windows(self) -> list[SceneWindow]:
        return walker_windows(6, seed=1)

    def test_windows(self) -> list[SceneWindow]:
        return walker_windows(2, seed=2)


def connection_to(
    address: str,
    stop: threading.Event,
    kind: type[FederationConnection] = FederationConnection,
    clock: Callable[[], float] = time.monotonic,
) -> FederationConnection:
    return kind(
        address, rpc_timeout_s=5.0, backoff=Backoff(0.05, 0.2, random.Random(0)), stop=stop, chunk_bytes=1 << 16, clock=clock
    )


def client_args(port: int, state_dir: Path) -> list[str]:
    return [
        "fedvru.client", f"--server-address=127.0.0.1:{port}", f"--state-dir={state_dir}", "--long-poll-s=1",
        "--initial-backoff-s=0.2", "--max-backoff-s=1", "--insecure",
    ]


# -- classification ---------------------------------------------------------------------


@pytest.mark.parametrize(
    ("code", "reason", "scope"),
    [
        (Code.NOT_FOUND, "model_version_unavailable", RefusalScope.TASK),
        (Code.NOT_FOUND, "unknown_task", RefusalScope.TASK),
        (Code.FAILED_PRECONDITION, "late", RefusalScope.TASK),
        (Code.FAILED_PRECONDITION, "stale_base", RefusalScope.TASK),
        (Code.FAILED_PRECONDITION, "wrong_round", RefusalScope.TASK),
        (Code.ALREADY_EXISTS, "duplicate", RefusalScope.TASK),
        (Code.PERMISSION_DENIED, "task_not_assigned", RefusalScope.TASK),
        (Code.INVALID_ARGUMENT, "non_finite", RefusalScope.TASK),
        (Code.RESOURCE_EXHAUSTED, "oversized_update", RefusalScope.TASK),
        (Code.NOT_FOUND, "unknown_client", RefusalScope.CLIENT_ID),
        (Code.UNAUTHENTICATED, "revoked", RefusalScope.VEHICLE),
        (Code.UNAUTHENTICATED, "unknown_token", RefusalScope.VEHICLE),
        (Code.UNAUTHENTICATED, "a_label_added_later", RefusalScope.VEHICLE),
        (Code.PERMISSION_DENIED, "wrong_vehicle", RefusalScope.VEHICLE),
        # a server that sends no reason: the status code decides
        (Code.UNAUTHENTICATED, "", RefusalScope.VEHICLE),
        (Code.PERMISSION_DENIED, "", RefusalScope.VEHICLE),
        (Code.NOT_FOUND, "", RefusalScope.CLIENT_ID),
        (Code.FAILED_PRECONDITION, "", RefusalScope.TASK),
        (Code.DATA_LOSS, "", RefusalScope.TASK),
    ],
)
def test_refusals_are_classified_by_reason_then_by_status_code(code: grpc.StatusCode, reason: str, scope: RefusalScope) -> None:
    assert refusal_scope(code, reason) is scope
    assert ServerRefused(code, "details", reason).scope is scope


def test_the_reason_is_read_from_the_servers_trailing_metadata(
    make_server: Callable[..., RunningServer], raw_client: Callable[..., RawClient]
) -> None:
    server = make_server()
    client_id = raw_client(server.port).register()
    stop = threading.Event()
    connection = connection_to(f"127.0.0.1:{server.port}", stop)
    try:
        with pytest.raises(ServerRefused) as stale:
            connection.download_model(client_id, server.service.model_version + 1)
        with pytest.raises(ServerRefused) as unknown:
            connection.pull_task("nobody", max_wait_s=0.1)
    finally:
        connection.close()
    assert (stale.value.code, stale.value.reason, stale.value.scope) == (
        Code.NOT_FOUND, "model_version_unavailable", RefusalScope.TASK
    )
    assert (unknown.value.code, unknown.value.reason, unknown.value.scope) == (
        Code.NOT_FOUND, "unknown_client", RefusalScope.CLIENT_ID
    )


# -- the agent's reactions -----------------------------------------------------------------


class ScriptedConnection:
    """Stands in for FederationConnection: pulls answer from a script, and a call named in ``refusals`` is refused once."""

    address = "scripted"

    def __init__(self, pulls: list[federation_pb2.PullTaskResponse], refusals: dict[str, ServerRefused]) -> None:
        self._pulls = pulls
        self.refusals = refusals
        self.registrations = 0

    def _maybe_refuse(self, call: str) -> None:
        refusal = self.refusals.pop(call, None)
        if refusal is not None:
            raise refusal

    def register(self, request: federation_pb2.RegisterRequest) -> federation_pb2.RegisterResponse:
        self.registrations += 1
        return federation_pb2.RegisterResponse(client_id="vehicle-0", heartbeat_interval_ms=100)

    def heartbeat(self, client_id: str) -> None:
        self._maybe_refuse("heartbeat")

    def quiet_for_s(self) -> float:
        return 1.0  # always due: a beat per interval, as from a vehicle that is training

    def pull_task(self, client_id: str, max_wait_s: float) -> federation_pb2.PullTaskResponse:
        self._maybe_refuse("pull")
        return self._pulls.pop(0)

    def download_model(self, client_id: str, version: int) -> bytes:
        self._maybe_refuse("download")
        raise AssertionError("the scripted server serves no model")


FIT_TASK = federation_pb2.PullTaskResponse(
    task=federation_pb2.Task(task_id="t1", kind=federation_pb2.TASK_KIND_FIT, round=1, model_version=1, deadline_in_ms=5000)
)
NO_TASK = federation_pb2.PullTaskResponse(retry_after_ms=300)
FINISHED = federation_pb2.PullTaskResponse(federation_finished=True)


LONG_POLL_S = 0.3


def run_scripted(tmp_path: Path, connection: ScriptedConnection) -> None:
    config = ClientConfig(state_dir=tmp_path / "vehicle", long_poll_s=LONG_POLL_S, insecure=True)
    VehicleAgent(config, WalkerProvider(), connection, threading.Event()).run()  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("refused_call", "pulls"),
    [("pull", [FINISHED]), ("download", [FIT_TASK, FINISHED]), ("heartbeat", [NO_TASK, NO_TASK, FINISHED])],
    ids=["pull", "download", "heartbeat"],
)
def test_an_unknown_client_id_is_registered_again_wherever_it_is_refused(
    tmp_path: Path, refused_call: str, pulls: list[federation_pb2.PullTaskResponse]
) -> None:
    unknown = ServerRefused(Code.NOT_FOUND, "unknown client id 'vehicle-0'; register first", "unknown_client")
    connection = ScriptedConnection(pulls, {refused_call: unknown})
    run_scripted(tmp_path, connection)
    assert connection.registrations == 2 and not connection.refusals


def test_a_refused_pull_is_tried_again_after_a_long_poll(tmp_path: Path) -> None:
    malformed = ServerRefused(Code.INVALID_ARGUMENT, "request bytes are not a valid PullTaskRequest", "malformed_message")
    connection = ScriptedConnection([FINISHED], {"pull": malformed})
    started_s = time.monotonic()
    run_scripted(tmp_path, connection)
    assert time.monotonic() - started_s >= LONG_POLL_S and connection.registrations == 1 and not connection.refusals


REVOKED = ServerRefused(Code.UNAUTHENTICATED, "revoked vehicle vehicle-0", "revoked")


def test_a_refused_vehicle_stops_with_the_refusal(tmp_path: Path) -> None:
    with pytest.raises(ServerRefused) as raised:
        run_scripted(tmp_path, ScriptedConnection([FIT_TASK, FINISHED], {"download": REVOKED}))
    assert raised.value.reason == "revoked"


@pytest.mark.parametrize("refusals", [{}, {"pull": REVOKED}], ids=["finished", "refused"])
def test_run_ends_only_after_its_heartbeat_thread(tmp_path: Path, refusals: dict[str, ServerRefused]) -> None:
    """A heartbeat thread outliving run() could drop the agent's last reference (and its tensors) while the
    interpreter finalises: torch's tensor deleter then takes the GIL, the thread is unwound and the process aborts."""
    with contextlib.suppress(ServerRefused):
        run_scripted(tmp_path, ScriptedConnection([NO_TASK, FINISHED], dict(refusals)))
    assert [t.name for t in threading.enumerate() if t.name == "fedvru-heartbeat"] == []


def test_a_vehicle_whose_model_version_moved_on_drops_the_task_and_trains_the_next_round(
    make_server: Callable[..., RunningServer],
    raw_client: Callable[..., RawClient],
    tmp_path: Path,
    caplog: pytest.LogCaptureFixture,
) -> None:
    # both vehicles are asked each round (over-selection); the first result closes it; 1 KiB chunks
    # keep the model out of the task (no inline copy), so the vehicle downloads it
    server = make_server(
        num_rounds=2, min_available_clients=2, fraction_fit=0.5, min_fit_clients=1, over_selection=2.0, round_timeout_s=60.0,
        chunk_bytes=1024,
    )
    fast = raw_client(server.port)
    fast.register()
    delayed_versions: list[int] = []

    class DownloadAfterTheRoundClosed(FederationConnection):
        """A slow vehicle: its first model download starts only once the server's model moved on."""

        def download_model(self, client_id: str, version: int) -> bytes:
            if not delayed_versions:
                delayed_versions.append(version)
                deadline = time.monotonic() + 60
                while server.service.model_version == version:
                    assert time.monotonic() < deadline, "the round never closed"
                    time.sleep(0.05)
            return super().download_model(client_id, version)

    stop = threading.Event()
    config = ClientConfig(server_address=f"127.0.0.1:{server.port}", state_dir=tmp_path / "slow", long_poll_s=1.0, insecure=True)
    connection = connection_to(config.server_address, stop, DownloadAfterTheRoundClosed)
    agent = VehicleAgent(config, WalkerProvider(), connection, stop)
    failures: list[BaseException] = []

    def run_agent() -> None:
        try:
            agent.run()
        except BaseException as error:  # reported by the assertion below
            failures.append(error)

    slow = threading.Thread(target=run_agent)
    try:
        with caplog.at_level(logging.WARNING, logger="fedvru.client"):
            slow.start()
            task = fast.pull_task()
            fast.upload_delta(task, {name: torch.zeros_like(t) for name, t in fast.download(task.model_version).items()})
            slow.join(timeout=120)
    finally:
        stop.set()
        slow.join(timeout=30)
        connection.close()
    assert not failures and not slow.is_alive()
    assert delayed_versions == [task.model_version]
    assert metric(server, "fedvru_requests_rejected_total", method="DownloadModel", reason="model_version_unavailable") == 1
    assert agent.rounds_trained == 1 and server.service.finished
    assert "round 1: dropped task" in caplog.text and "model_version_unavailable" in caplog.text


# -- the channel and an unreachable server -------------------------------------------------------


def test_the_channel_bounds_grpcs_reconnect_backoff_by_the_vehicles(monkeypatch: pytest.MonkeyPatch) -> None:
    channel_options: list[list[tuple[str, object]]] = []
    insecure_channel = grpc.insecure_channel

    def recording_channel(address: str, options: list[tuple[str, object]]) -> grpc.Channel:
        channel_options.append(options)
        return insecure_channel(address, options=options)

    monkeypatch.setattr(grpc, "insecure_channel", recording_channel)
    connection = FederationConnection(
        "127.0.0.1:1", rpc_timeout_s=1.0, backoff=Backoff(0.2, 3.0, random.Random(0)), stop=threading.Event(), chunk_bytes=1
    )
    connection.close()
    [options] = channel_options
    assert set(grpc_reconnect_options(0.2, 3.0)) <= set(options)
    assert ("grpc.max_reconnect_backoff_ms", 3000) in options
    defaults = ClientConfig(insecure=True)
    assert (defaults.initial_backoff_s, defaults.max_backoff_s, defaults.rpc_timeout_s) == (
        DEFAULT_INITIAL_BACKOFF_S, DEFAULT_MAX_BACKOFF_S, DEFAULT_RPC_TIMEOUT_S
    )


class Unreachable(grpc.RpcError):
    def code(self) -> grpc.StatusCode:
        return Code.UNAVAILABLE

    def details(self) -> str:
        return "failed to connect to all addresses"

    def trailing_metadata(self) -> tuple[()]:
        return ()


class FakeUnary:
    """A stub method as the connection calls it, gRPC's ``.future(request, timeout)``; ``result()`` runs ``answer``."""

    def __init__(self, answer: Callable[[Any, float], Any]) -> None:
        self._answer = answer

    def future(self, request: Any, timeout: float) -> Any:
        answer = self._answer
        return types.SimpleNamespace(result=lambda: answer(request, timeout), cancel=lambda: False)


class ReachableAfter:
    """A Register stub failing with UNAVAILABLE ``failures`` times before it answers, each attempt taking 10 s."""

    def __init__(self, failures: int) -> None:
        self._failures = failures
        self.now_s = 0.0
        self.Register = FakeUnary(self._register)

    def _register(self, request: federation_pb2.RegisterRequest, timeout: float) -> federation_pb2.RegisterResponse:
        self.now_s += 10.0
        if self._failures:
            self._failures -= 1
            raise Unreachable()
        return federation_pb2.RegisterResponse(client_id="vehicle-0")


class HeldPull:
    """A PullTask stub that records how quiet its connection reports itself while the pull is open."""

    def __init__(self, connection: FederationConnection, clock: list[float]) -> None:
        self._connection = connection
        self._clock = clock
        self.quiet_while_open_s = -1.0
        self.PullTask = FakeUnary(self._pull_task)

    def _pull_task(self, request: federation_pb2.PullTaskRequest, timeout: float) -> federation_pb2.PullTaskResponse:
        self._clock[0] += 20.0  # the server held the pull 20 s
        self.quiet_while_open_s = self._connection.quiet_for_s()
        return federation_pb2.PullTaskResponse(retry_after_ms=10)


def test_a_connection_is_never_quiet_while_a_pull_is_held_and_quiet_from_the_end_of_its_last_call() -> None:
    now_s = [0.0]
    connection = connection_to("127.0.0.1:5999", threading.Event(), clock=lambda: now_s[0])
    stub = HeldPull(connection, now_s)
    connection._stub = stub  # type: ignore[assignment]
    try:
        now_s[0] = 30.0
        assert connection.quiet_for_s() == 30.0  # nothing since the channel opened at 0 s
        connection.pull_task("vehicle-0", max_wait_s=20.0)
        assert stub.quiet_while_open_s == 0.0  # the server counts a held pull as alive: no heartbeat due
        now_s[0] += 4.0
        assert connection.quiet_for_s() == 4.0  # from the pull's end at 50 s
    finally:
        connection.close()


def test_an_unreachable_server_is_named_at_the_first_failure_then_every_30_s(caplog: pytest.LogCaptureFixture) -> None:
    stub = ReachableAfter(failures=11)
    connection = connection_to("127.0.0.1:5999", threading.Event(), clock=lambda: stub.now_s)
    connection._stub = stub  # type: ignore[assignment]
    try:
        with caplog.at_level(logging.DEBUG, logger="fedvru.client.connection"):
            connection.register(federation_pb2.RegisterRequest())
    finally:
        connection.close()
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    # failures at t = 0, 10, ..., 100 s: warned at 0 s (the first), 30, 60 and 90 s
    assert [m.split("; attempt ")[1].split(",")[0] for m in warnings] == ["1", "4", "7", "10"]
    assert warnings[0].startswith("cannot reach the server at 127.0.0.1:5999 for register (UNAVAILABLE: failed to connect")
    assert "retrying in" in warnings[0]
    back = [r.getMessage() for r in caplog.records if "again" in r.getMessage()]
    assert back == ["reached the server at 127.0.0.1:5999 again after 11 failed attempts"]


# -- real processes --------------------------------------------------------------------------


@contextlib.contextmanager
def killed_on_exit(processes: list[subprocess.Popen]) -> Iterator[None]:
    """Whichever of ``processes`` still runs when the block ends, by a failure too, is killed."""
    try:
        yield
    finally:
        for process in processes:
            if process.poll() is None:
                process.kill()


def _ignore_sigint() -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_a_client_with_no_server_names_the_address_and_stops_on_sigterm_and_sigint(
    tmp_path: Path, unused_tcp_port: int
) -> None:
    signals = [signal.SIGTERM, signal.SIGINT]
    logs = [tmp_path / f"vehicle-{s.name}.log" for s in signals]
    # started the way a script's background job is (`fedvru client &` in a non-interactive shell): SIGINT ignored
    clients = [
        fedvru_process(client_args(unused_tcp_port, tmp_path / s.name), log, preexec_fn=_ignore_sigint)
        for s, log in zip(signals, logs)
    ]
    with killed_on_exit(clients):
        deadline = time.monotonic() + 180  # the imports: seconds, but minutes on a machine shared with benchmarks
        expected = f"cannot reach the server at 127.0.0.1:{unused_tcp_port} for register (UNAVAILABLE"
        while not all(expected in log.read_text() for log in logs):
            assert time.monotonic() < deadline, [log.read_text()[-2000:] for log in logs]
            assert all(client.poll() is None for client in clients)
            time.sleep(0.2)
        for client, sent in zip(clients, signals):
            client.send_signal(sent)
        codes = [client.wait(timeout=60) for client in clients]
    texts = [log.read_text() for log in logs]
    assert codes == [130, 130], texts
    assert all("WARNING" in text and "attempt 1, retrying in" in text and "Traceback" not in text for text in texts)


def run_to_the_end(
    make_server: Callable[..., RunningServer], tmp_path: Path, wave: int, vehicles: int
) -> list[tuple[Path, int]]:
    """Each log and exit code of ``vehicles`` client processes taking part until their federation finishes."""
    server = make_server(
        state_dir=tmp_path / f"state-{wave}", num_rounds=2, min_available_clients=vehicles, min_fit_clients=vehicles,
        min_fit_results=vehicles, eval_every=1, min_evaluate_clients=vehicles, heartbeat_interval_s=0.2,
        max_long_poll_s=1.0, round_timeout_s=60.0,
    )
    logs = [tmp_path / f"wave-{wave}-vehicle-{index}.log" for index in range(vehicles)]
    clients = [fedvru_process(client_args(server.port, tmp_path / f"wave-{wave}-{index}"), log) for index, log in enumerate(logs)]
    with killed_on_exit(clients):
        return [(log, client.wait(timeout=240)) for client, log in zip(clients, logs)]


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_client_processes_exit_0_at_every_federation_end(make_server: Callable[..., RunningServer], tmp_path: Path) -> None:
    """A heartbeat thread outliving the agent aborted about one exit in 25 (exit 134); heartbeats every 0.2 s
    keep one in flight at almost any moment, also when the federation finishes."""
    exits = [ended for wave in range(2) for ended in run_to_the_end(make_server, tmp_path, wave, vehicles=3)]
    failed = {log.name: log.read_text()[-1500:] for log, code in exits if code != 0}
    assert not failed, failed
    assert all("federation finished after 2 rounds" in log.read_text() for log, _ in exits)


def test_an_interrupted_call_is_cancelled_before_the_interrupt_travels_on() -> None:
    """SIGINT/SIGTERM raise KeyboardInterrupt wherever the main thread is; inside gRPC's blocking call path it could
    deadlock Channel.close() (grpc/grpc#19973), so calls wait on their future and cancel it."""
    cancelled: list[bool] = []

    def interrupted() -> object:
        raise KeyboardInterrupt

    class Method:
        def future(self, request: object, timeout: float) -> object:
            return types.SimpleNamespace(result=interrupted, cancel=lambda: cancelled.append(True))

    connection = connection_to("127.0.0.1:5999", threading.Event())
    connection._stub = types.SimpleNamespace(Register=Method())  # type: ignore[assignment]
    try:
        with pytest.raises(KeyboardInterrupt):
            connection.register(federation_pb2.RegisterRequest())
    finally:
        connection.close()
    assert cancelled == [True]
