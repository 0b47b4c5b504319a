"""Fleet scale: thousands of connected vehicles against one aggregation server process (issue 11).

Why: a fleet is thousands of vehicles that mostly wait. The event-driven server must keep every
one of them connected (heartbeats, held task pulls) while it runs rounds, with a cost per update
that does not grow with the fleet, and sampling must pick 1,000 of 5,000 connected vehicles.

Setup. The server runs as its own process (``python -m fedvru.server``) on 127.0.0.1 with TLS and
a tokens file of one token per vehicle (``generate_dev_pki``), its default settings except: a
3,386-parameter model (lstm-ed, hidden 16, embedding 8), no evaluation, no metrics endpoint,
state in a temporary folder, ``num_rounds`` = the measured rounds, ``min_available_clients`` = N
and ``min_fit_clients`` = ``fraction_fit`` x N = the sampled count (N up to ``--sample``, else
``--sample``). The N vehicles are coroutines of this one process, each speaking real gRPC through
grpc.aio stubs and sending its own token as per-call ``authorization`` metadata. By default every
vehicle has a channel (one TCP + TLS connection) of its own, as a real vehicle has:
``grpc.use_local_subchannel_pool`` keeps gRPC from merging channels to one target into one
connection, and the server's socket count is reported to show it. ``--vehicles-per-channel K``
multiplexes K vehicles on one connection instead (HTTP/2 streams) for a lighter fleet process.

Each vehicle does what ``fedvru client`` does, without training: register (at most
``REGISTER_CONCURRENCY`` registrations in flight), heartbeat after each interval (the one the
server answers) of quiet and never while a pull is held (``heartbeat_due_in_s``), long-poll PullTask (20 s, the client's default), take the task's model inline (a model that fits in
one download chunk comes with its task) or else download it (all chunks, length checked; not decoded), upload one small valid delta (seeded N(0, 1e-3) values in the model's
shapes, raw float32, 100 examples of the 100 registered) as a header chunk and a data chunk, and
pull again, until the server says the federation finished. A refused or failed call is counted
by method and status code and the vehicle pulls again after ``RETRY_S``.

Definitions, per fleet size N:

* idle span (``--idle-s``, before any round): N - 1 vehicles registered, holding pulls (the server
  counts a held pull as alive, so an idle vehicle sends no heartbeat). Server CPU over it, as a share of one core and per call answered (heartbeats and pulls):
  what merely keeping a fleet connected costs.
* measured window: from the moment the idle span ends, with N - 1 vehicles registered (the
  server's CPU is sampled before the N-th registration is sent, so before round 1 can open), to
  the first vehicle told that the federation finished (the last round is committed and served).
  Start-up, PKI, registration, the idle span and the linger after the last round are outside it.
* server CPU per accepted update: utime + stime of the server process (/proc/<pid>/stat, all its
  threads) over the window, divided by the updates the server accepted in the window (its round
  history). It includes everything the fleet costs the server meanwhile: heartbeats and held
  pulls of vehicles not sampled, downloads, uploads, round opening and closing; calls per update
  says how many answered calls (of every method) one update came with.
* round time: from the opening of a round to its new model being served, the server's own
  ``publish`` mark; fit time is its ``duration_s`` (open until the close is decided).
* wait between rounds: from a round's model being served to the next round's opening. The
  driver opens a round only once N vehicles are connected (holding a pull, or heard from within
  the last ``offline_after_missed_heartbeats`` x ``heartbeat_interval_s``), so calls answered late
  show here.
* vehicle errors: calls that ended with a status instead of an answer, by method and code, up to
  the window's end; those after it (the server lingering and exiting) are counted apart. A call
  answered after its deadline ends DEADLINE_EXCEEDED. CANCELLED, within about a second, is the
  server's gRPC core refusing calls that its application takes too slowly: beyond
  ``max_pending_calls`` (gRPC's ``grpc.server.max_pending_requests``; gRPC's own default of 1,000
  dropped thousands of calls per run at N = 5,000) calls waiting to be handed to the handlers it
  drops new ones at random, beyond twice that all of them, before any handler or interceptor
  sees them.
* registration time: first Register sent to the last answered (connection set-up and TLS
  handshakes included, the idle span left out); per-call latency median / max.
* server memory: VmRSS before round 1 (N - 1 registered) and at the end of the window, VmHWM
  (peak) at the end; sockets: socket descriptors of the server process at the end of the window.
* gRPC floor (the reference, run in the same benchmark): before any vehicle registers, the server's
  CPU per bare gRPC call, ``REFERENCE_CALLS`` health checks over the first ``REFERENCE_CHANNELS``
  vehicles' own TLS connections (each connection opened by one call first), concurrently. Nothing
  of fedvru's runs in such a call (no token, no store, no round), so calls per update x the floor
  is what gRPC alone costs per update here; the rest is fedvru's.
* server probe: a health check sent every second over a connection of its own, answered by the
  same event loop as the vehicles: its answer time (median / max over the window) is the
  server's backlog, plus this process's own delay; probes without an answer are counted by code.
* fleet CPU: this process's CPU over the window, and the largest delay of its event loop (a
  timer due every 0.25 s): a saturated fleet process stretches round times, not server CPU.

Goals: at N = 1,000 every round completes with every vehicle's update; server CPU per accepted
update <= 5 ms at N = 100 and N = 1,000, and at most 1.5 times as high at 1,000 as at 100; with
5,000 connected, every round samples 1,000 vehicles and completes with all 1,000 updates. A
missed goal is reported (FAIL), not raised; the exit status is non-zero only when the figures
mean nothing (the server did not start or died, or the benchmark itself broke).

    python benchmarks/fleet_scale.py [--fleet-sizes 100,1000,5000] [--rounds 5] [--sample 1000]
        [--idle-s 20] [--vehicles-per-channel 1] [--timeout-s 900] [--out DIR] [--quick]
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import math
import os
import re
import resource
import shlex
import statistics
import subprocess
import sys
import tempfile
import time
from collections import Counter
from collections.abc import Awaitable, Iterator, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, TypeVar

import grpc
import torch
from grpc_health.v1 import health_pb2, health_pb2_grpc

from fedvru.common.codec import encode_state
from fedvru.common.config import ENV_PREFIX
from fedvru.common.models.registry import build_model
from fedvru.common.retry_policy import heartbeat_due_in_s
from fedvru.proto import federation_pb2, federation_pb2_grpc, tensor_pb2
from fedvru.server.devcerts import DevPki, generate_dev_pki, vehicle_ids
from fedvru.server.selection import target_count
from fedvru.server.service import round_history
from fedvru.server.store import PHASE_DONE, StateStore
from round_overhead import _table, machine_info

MODEL = "lstm-ed"
HPARAMS = {"hidden_dim": 16, "embedding_dim": 8}  # 3,386 parameters
EXAMPLES_PER_VEHICLE = 100
DELTA_STD = 1e-3
LONG_POLL_S = 20.0  # ClientConfig.long_poll_s
RPC_TIMEOUT_S = 30.0  # ClientConfig.rpc_timeout_s
RETRY_S = 0.5
REGISTER_CONCURRENCY = 64
LOOP_TICK_S = 0.25
PROBE_INTERVAL_S = 1.0
REFERENCE_CALLS = 2000
REFERENCE_CHANNELS = 100
SERVER_START_TIMEOUT_S = 120.0
SERVER_EXIT_TIMEOUT_S = 60.0
FD_MARGIN = 256  # descriptors beyond one per channel: files, pipes, gRPC's own
SERVING_LINE = re.compile(r"serving \S+ on port (\d+)")
LOG_RECORD_START = re.compile(r"\d{4}-\d\d-\d\d \d\d:\d\d:\d\d")  # the server's LOG_FORMAT
LOGGED_PROBLEM = re.compile(r" (WARNING|ERROR|CRITICAL) ")
MAX_LOGGED_PROBLEMS = 20
# A vehicle refused as itself cannot go on; any other refusal or failure is retried.
VEHICLE_REFUSALS = frozenset({grpc.StatusCode.UNAUTHENTICATED, grpc.StatusCode.PERMISSION_DENIED})

GOAL_FULL_ROUNDS_AT = 1000
GOAL_CPU_MS_PER_UPDATE = 5.0
GOAL_CPU_FLAT_FROM, GOAL_CPU_FLAT_TO, GOAL_CPU_FLAT_RATIO = 100, 1000, 1.5
GOAL_CONNECTED, GOAL_SAMPLED = 5000, 1000
DEFAULT_FLEET_SIZES = (100, 1000, 5000)
QUICK_FLEET_SIZE, QUICK_ROUNDS, QUICK_IDLE_S, QUICK_TIMEOUT_S = 50, 2, 2.0, 50.0
DEFAULT_OUT = Path(__file__).resolve().parent / "results"
RESULT_FILE = "fleet_scale.json"

R = TypeVar("R")


@dataclass(frozen=True)
class FleetPlan:
    vehicles: int  # connected: registered and holding pulls
    sampled: int  # asked per round
    rounds: int
    idle_s: float  # the idle span before round 1 (0: none)
    vehicles_per_channel: int
    timeout_s: float  # the fleet's run, registration to the last vehicle told the federation finished

    @property
    def channels(self) -> int:
        return -(-self.vehicles // self.vehicles_per_channel)

    @property
    def fraction_fit(self) -> float:
        """sampled / vehicles, nudged down where float rounding would have the server sample one more."""
        fraction = self.sampled / self.vehicles
        while target_count(self.vehicles, fraction, self.sampled) > self.sampled:
            fraction = math.nextafter(fraction, 0.0)
        return fraction

    def server_settings(self, pki: DevPki, state_dir: Path) -> dict[str, object]:
        """The settings that differ from the server's defaults."""
        return {
            "listen_address": "127.0.0.1:0",
            "metrics_port": 0,
            "state_dir": state_dir,
            "tls_cert_file": pki.server_cert_file,
            "tls_key_file": pki.server_key_file,
            "tokens_file": pki.tokens_file,
            "model": MODEL,
            "model_hparams_json": json.dumps(HPARAMS),
            "eval_every": 0,
            "num_rounds": self.rounds,
            "min_available_clients": self.vehicles,
            "min_fit_clients": self.sampled,
            "fraction_fit": self.fraction_fit,
        }


@dataclass(frozen=True)
class ProcessSample:
    """The server process at one moment, from /proc."""

    cpu_s: float  # utime + stime of all its threads
    rss_kib: int
    hwm_kib: int  # peak RSS so far

    @classmethod
    def read(cls, pid: int) -> ProcessSample:
        ticks = Path(f"/proc/{pid}/stat").read_text().rpartition(")")[2].split()
        status = dict(line.split(":", 1) for line in Path(f"/proc/{pid}/status").read_text().splitlines())
        return cls(
            cpu_s=(int(ticks[11]) + int(ticks[12])) / os.sysconf("SC_CLK_TCK"),
            rss_kib=int(status["VmRSS"].split()[0]),
            hwm_kib=int(status["VmHWM"].split()[0]),
        )


def socket_count(pid: int) -> int:
    return sum(1 for fd in Path(f"/proc/{pid}/fd").iterdir() if os.readlink(fd).startswith("socket:"))


def _own_cpu_s() -> float:
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime


@dataclass(frozen=True)
class Mark:
    """One end of a measured span: the server, this process's CPU, the calls answered so far."""

    at_s: float  # perf_counter
    server: ProcessSample
    fleet_cpu_s: float
    calls: dict[str, int]  # answered calls per method


@dataclass(frozen=True)
class Span:
    seconds: float
    server_cpu_s: float
    fleet_cpu_s: float
    calls: dict[str, int]  # answered within the span, per method

    @classmethod
    def between(cls, start: Mark, end: Mark) -> Span:
        calls = {method: end.calls[method] - start.calls.get(method, 0) for method in sorted(end.calls)}
        return cls(
            end.at_s - start.at_s, end.server.cpu_s - start.server.cpu_s, end.fleet_cpu_s - start.fleet_cpu_s,
            {method: count for method, count in calls.items() if count},
        )

    @property
    def total_calls(self) -> int:
        return sum(self.calls.values())

    @property
    def server_core_share(self) -> float:
        return self.server_cpu_s / self.seconds

    @property
    def fleet_core_share(self) -> float:
        return self.fleet_cpu_s / self.seconds


@dataclass(frozen=True)
class Spread:
    median: float
    max: float

    @classmethod
    def of(cls, values: Sequence[float]) -> Spread | None:
        return cls(statistics.median(values), max(values)) if values else None


@dataclass(frozen=True)
class RoundFigures:
    """One completed round as the server's history records it."""

    round: int
    selected: int
    accepted: int
    stragglers: int
    rejected: int
    late: int
    failed_attempts: int
    round_s: float  # opened -> new model served
    fit_s: float  # opened -> close decided
    last_result_s: float | None  # opened -> last update accepted
    # the previous round's model served -> this round opened: the wait for N connected (failed attempts included)
    wait_before_s: float | None

    @classmethod
    def of(cls, entry: dict[str, Any], wait_before_s: float | None) -> RoundFigures:
        phases = entry["phases"]
        return cls(
            round=entry["round"], selected=entry["selected"], accepted=entry["completed"], stragglers=entry["stragglers"],
            rejected=entry["rejected"], late=entry["late"], failed_attempts=entry["failed_attempts"],
            round_s=phases["publish"], fit_s=entry["duration_s"], last_result_s=phases.get("last_result"),
            wait_before_s=wait_before_s,
        )


@dataclass(frozen=True)
class FleetResult:
    plan: FleetPlan
    finished: bool  # the server finished its rounds within the timeout
    reference_calls: int  # bare health checks before registration: the gRPC floor
    reference_server_cpu_s: float
    registration_s: float
    register_latency_s: Spread | None
    idle: Span | None
    window: Span
    rounds: tuple[RoundFigures, ...]
    server_before_rounds: ProcessSample  # N - 1 registered
    server_at_end: ProcessSample
    server_sockets: int
    server_probe_s: Spread | None  # a health check's answer time within the window, each second
    server_probe_failures: dict[str, int]  # health checks without an answer, by status code
    loop_lag_max_s: float
    errors: dict[str, int]  # "Method STATUS" -> calls, up to the window's end
    errors_after_window: dict[str, int]  # the same after it: the server's linger and exit
    error_details: dict[str, str]  # "Method STATUS" -> the first one's details
    model_bytes: int
    update_bytes: int
    server_problems: tuple[str, ...]  # WARNING and ERROR records of the server's log
    load_average_start: tuple[float, float, float]
    load_average_end: tuple[float, float, float]

    @property
    def accepted_updates(self) -> int:
        return sum(r.accepted for r in self.rounds)

    @property
    def cpu_ms_per_update(self) -> float | None:
        return 1000 * self.window.server_cpu_s / self.accepted_updates if self.accepted_updates else None

    @property
    def calls_per_update(self) -> float | None:
        return self.window.total_calls / self.accepted_updates if self.accepted_updates else None

    @property
    def grpc_floor_ms_per_call(self) -> float:
        """Server CPU of one bare gRPC call (a health check over TLS) on this machine, now."""
        return 1000 * self.reference_server_cpu_s / self.reference_calls

    @property
    def grpc_floor_ms_per_update(self) -> float | None:
        """What gRPC alone costs per update: its calls per update at the floor's price."""
        return None if self.calls_per_update is None else self.calls_per_update * self.grpc_floor_ms_per_call

    @property
    def idle_cpu_ms_per_call(self) -> float | None:
        return 1000 * self.idle.server_cpu_s / self.idle.total_calls if self.idle and self.idle.total_calls else None

    @property
    def round_time_s(self) -> Spread | None:
        return Spread.of([r.round_s for r in self.rounds])

    @property
    def wait_between_rounds_s(self) -> Spread | None:
        return Spread.of([r.wait_before_s for r in self.rounds if r.wait_before_s is not None])

    @property
    def errors_by_code(self) -> dict[str, int]:
        return _by_code(self.errors)

    @property
    def every_round_full(self) -> bool:
        """All planned rounds committed, each with every sampled vehicle's update at its first attempt."""
        return len(self.rounds) == self.plan.rounds and all(
            r.selected == r.accepted == self.plan.sampled and r.failed_attempts == 0 for r in self.rounds
        )

    def as_json(self) -> dict[str, Any]:
        derived = (
            "accepted_updates", "cpu_ms_per_update", "calls_per_update", "grpc_floor_ms_per_call", "grpc_floor_ms_per_update",
            "idle_cpu_ms_per_call", "errors_by_code", "every_round_full",
        )
        spreads = {name: getattr(self, name) for name in ("round_time_s", "wait_between_rounds_s")}
        return {
            **asdict(self), **{name: getattr(self, name) for name in derived},
            **{name: None if spread is None else asdict(spread) for name, spread in spreads.items()},
        }


def _by_code(errors: dict[str, int]) -> dict[str, int]:
    by_code: Counter[str] = Counter()
    for key, calls in errors.items():
        by_code[key.split()[1]] += calls
    return dict(by_code)


def _errors_text(errors: dict[str, int]) -> str:
    return ", ".join(f"{code} {calls}" for code, calls in _by_code(errors).items()) or "none"


class BenchmarkError(RuntimeError):
    """Something that makes the figures meaningless: the server did not start or died, a vehicle broke."""


# --- the server process ----------------------------------------------------------------------


def _flag(name: str, value: object) -> str:
    """A setting as the server's command line takes it (booleans are --name / --no-name)."""
    flag = name.replace("_", "-")
    if isinstance(value, bool):
        return f"--{flag}" if value else f"--no-{flag}"
    return f"--{flag}={value}"


class ServerProcess:
    """``python -m fedvru.server`` as a child process, logging to a file."""

    def __init__(self, settings: dict[str, object], log_path: Path) -> None:
        arguments = [_flag(name, value) for name, value in settings.items()]
        # default settings means no FEDVRU_* variable of this shell either
        environment = {k: v for k, v in os.environ.items() if not k.startswith(ENV_PREFIX)}
        self._log_path = log_path
        with log_path.open("wb") as log:
            self.process = subprocess.Popen(
                [sys.executable, "-m", "fedvru.server", *arguments], stdout=log, stderr=subprocess.STDOUT, env=environment
            )

    @property
    def pid(self) -> int:
        return self.process.pid

    def log_text(self) -> str:
        return self._log_path.read_text(errors="replace")

    def failure(self, what: str) -> BenchmarkError:
        tail = "\n".join(self.log_text().splitlines()[-20:])
        return BenchmarkError(f"the server {what} (exit status {self.process.poll()}); its log ends:\n{tail}")

    def wait_serving(self) -> int:
        """The port the server listens on, once it logged it."""
        deadline = time.monotonic() + SERVER_START_TIMEOUT_S
        while time.monotonic() < deadline:
            match = SERVING_LINE.search(self.log_text())
            if match:
                return int(match.group(1))
            if self.process.poll() is not None:
                raise self.failure("exited before serving")
            time.sleep(0.1)
        raise self.failure(f"was not serving after {SERVER_START_TIMEOUT_S:.0f} s")

    def check_alive(self) -> None:
        if self.process.poll() is not None:
            raise self.failure("exited before its rounds were done")

    async def exited(self) -> None:
        while self.process.poll() is None:
            await asyncio.sleep(0.2)

    def problems(self) -> tuple[str, ...]:
        """The log's WARNING and ERROR records, each with the lines (a traceback) that follow it."""
        records: list[str] = []
        keep = False
        for line in self.log_text().splitlines():
            if LOG_RECORD_START.match(line):
                keep = bool(LOGGED_PROBLEM.search(line))
                if keep:
                    records.append(line)
            elif keep:
                records[-1] += "\n" + line
        return tuple(records[:MAX_LOGGED_PROBLEMS])

    def stop(self, grace_s: float) -> None:
        """Give the server ``grace_s`` to exit on its own, then terminate it (this child, by its pid)."""
        try:
            self.process.wait(grace_s)
        except subprocess.TimeoutExpired:
            self.process.terminate()
            try:
                self.process.wait(SERVER_EXIT_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()


# --- the vehicles ----------------------------------------------------------------------------


class CallFailed(Exception):
    """A vehicle's call got no answer but a status (already counted)."""

    def __init__(self, code: grpc.StatusCode, details: str) -> None:
        super().__init__(f"{code.name}: {details}")
        self.code = code
        self.details = details


@dataclass
class Vehicle:
    vehicle_id: str
    metadata: tuple[tuple[str, str], ...]  # its bearer token
    stub: federation_pb2_grpc.FederationStub
    # what the heartbeat rule needs, as FederationConnection keeps it
    last_call_end_s: float = field(default_factory=time.monotonic)
    pulling: bool = False

    def quiet_for_s(self) -> float:
        return 0.0 if self.pulling else time.monotonic() - self.last_call_end_s

    @contextlib.contextmanager
    def calling(self, *, pull: bool = False) -> Iterator[None]:
        self.pulling = self.pulling or pull
        try:
            yield
        finally:
            self.last_call_end_s = time.monotonic()
            if pull:
                self.pulling = False


def update_template() -> tensor_pb2.ModelUpdate:
    """A small delta in the model's shapes, encoded once: every vehicle sends it, with its task's fields set."""
    generator = torch.Generator().manual_seed(0)
    state = build_model(MODEL, HPARAMS).state_dict()
    delta = {name: torch.randn(t.shape, generator=generator, dtype=t.dtype).mul_(DELTA_STD) for name, t in state.items()}
    return tensor_pb2.ModelUpdate(
        kind=tensor_pb2.UPDATE_KIND_DELTA, tensors=encode_state(delta, tensor_pb2.ENCODING_RAW),
        num_examples=EXAMPLES_PER_VEHICLE, local_steps=1, metrics={"train_loss": 1.0},
    )


def update_payload(task: federation_pb2.Task, template: tensor_pb2.ModelUpdate) -> bytes:
    update = tensor_pb2.ModelUpdate()
    update.CopyFrom(template)
    update.round, update.task_id, update.base_model_version = task.round, task.task_id, task.model_version
    return update.SerializeToString()


class Fleet:
    """N vehicles on this process's event loop, ``vehicles_per_channel`` of them per connection."""

    def __init__(self, plan: FleetPlan, server: ServerProcess, port: int, pki: DevPki) -> None:
        self._plan = plan
        self._server = server
        credentials = grpc.ssl_channel_credentials(pki.ca_file.read_bytes())
        options = [("grpc.use_local_subchannel_pool", 1)]  # a connection per channel, as on real vehicles
        self._channels = [
            grpc.aio.secure_channel(f"127.0.0.1:{port}", credentials, options=options) for _ in range(plan.channels)
        ]
        # the health service of the vehicles' server, asked over a connection of its own: how late it answers
        self._probe_channel = grpc.aio.secure_channel(f"127.0.0.1:{port}", credentials, options=options)
        self._probe = health_pb2_grpc.HealthStub(self._probe_channel)
        self.probe_latency_s: list[float] = []  # within the measured window
        self.probe_failures: Counter[str] = Counter()  # by status code, within the measured window
        self._vehicles = [
            Vehicle(
                files.vehicle_id,
                (("authorization", f"Bearer {files.token_file.read_text().strip()}"),),
                federation_pb2_grpc.FederationStub(self._channels[index // plan.vehicles_per_channel]),
            )
            for index, files in enumerate(pki.vehicles)
        ]
        self._update = update_template()
        self.update_bytes = len(update_payload(federation_pb2.Task(task_id="0" * 32, round=1), self._update))
        self.model_bytes = 0
        self.calls: Counter[str] = Counter()
        self.errors: Counter[str] = Counter()
        self.error_details: dict[str, str] = {}  # the first failure's details, per method and code
        self.errors_in_window: dict[str, int] = {}  # the errors when the window ended
        self.register_latency_s: list[float] = []
        self.registration_s = 0.0
        self.idle: Span | None = None
        self.reference_calls = 0
        self.reference_server_cpu_s = 0.0
        self.window_start: Mark | None = None
        self.window_end: Mark | None = None
        self.finished = False  # the window ended with the server's "federation finished"
        self.server_sockets = 0
        self.loop_lag_max_s = 0.0
        self._registering = asyncio.Semaphore(REGISTER_CONCURRENCY)
        self._joined: list[asyncio.Task[None]] = []  # each vehicle's coroutine
        self._broken: BaseException | None = None  # what ended one with an error, if anything did

    async def _counted(self, method: str, call: Awaitable[R]) -> R:
        """Await one call, counting it by method when answered and by status code when not."""
        try:
            result = await call
        except grpc.aio.AioRpcError as error:
            failure = CallFailed(error.code(), error.details() or "")
        except asyncio.CancelledError:
            current = asyncio.current_task()
            if current is not None and current.cancelling():
                raise  # this vehicle is being stopped
            failure = CallFailed(grpc.StatusCode.CANCELLED, "cancelled by gRPC's aio client (a stream whose write failed)")
        else:
            self.calls[method] += 1
            return result
        key = f"{method} {failure.code.name}"
        self.errors[key] += 1
        self.error_details.setdefault(key, failure.details)
        raise failure

    # -- one vehicle ------------------------------------------------------------------

    async def _register(self, vehicle: Vehicle) -> float:
        """Register (retrying failures); returns the heartbeat interval the server asked for."""
        request = federation_pb2.RegisterRequest(
            client_id=vehicle.vehicle_id,
            num_train_examples=EXAMPLES_PER_VEHICLE,
            domain="fleet-scale",
            supported_encodings=[tensor_pb2.ENCODING_RAW],
        )
        async with self._registering:
            while True:
                started = time.perf_counter()
                try:
                    response = await self._counted(
                        "Register", vehicle.stub.Register(request, metadata=vehicle.metadata, timeout=RPC_TIMEOUT_S)
                    )
                except CallFailed as error:
                    if error.code in VEHICLE_REFUSALS:
                        raise BenchmarkError(f"{vehicle.vehicle_id} was refused: {error}") from None
                    await asyncio.sleep(RETRY_S)
                    continue
                self.register_latency_s.append(time.perf_counter() - started)
                return response.heartbeat_interval_ms / 1000.0

    async def _heartbeats(self, vehicle: Vehicle, interval_s: float) -> None:
        """The client's rule: a beat after each interval of quiet, none while a pull is held."""
        request = federation_pb2.HeartbeatRequest(client_id=vehicle.vehicle_id)
        while True:
            await asyncio.sleep(heartbeat_due_in_s(interval_s, vehicle.quiet_for_s()))
            if heartbeat_due_in_s(interval_s, vehicle.quiet_for_s()) > 0:
                continue
            try:
                with vehicle.calling():
                    await self._counted("Heartbeat", vehicle.stub.Heartbeat(request, metadata=vehicle.metadata, timeout=interval_s))
            except CallFailed:
                pass  # counted; a missed beat is harmless and the next one comes soon

    async def _download(self, vehicle: Vehicle, version: int) -> None:
        request = federation_pb2.DownloadModelRequest(client_id=vehicle.vehicle_id, version=version)
        received, total = 0, -1
        async for chunk in vehicle.stub.DownloadModel(request, metadata=vehicle.metadata, timeout=RPC_TIMEOUT_S):
            if chunk.offset != received:
                raise BenchmarkError(f"model chunk at offset {chunk.offset}, expected {received}")
            received, total = received + len(chunk.data), chunk.total_bytes
        if received != total:
            raise BenchmarkError(f"model download ended at {received} of {total} bytes")
        self.model_bytes = received

    async def _fit(self, vehicle: Vehicle, task: federation_pb2.Task) -> None:
        if task.model_payload:  # inline: the model fits in one chunk, as `fedvru client` takes it
            self.model_bytes = len(task.model_payload)
        else:
            with vehicle.calling():
                await self._counted("DownloadModel", self._download(vehicle, task.model_version))
        payload = update_payload(task, self._update)
        chunks = (
            federation_pb2.UpdateChunk(
                header=federation_pb2.UpdateHeader(client_id=vehicle.vehicle_id, task_id=task.task_id, total_bytes=len(payload))
            ),
            federation_pb2.UpdateChunk(data=payload),
        )
        with vehicle.calling():
            await self._counted("UploadUpdate", vehicle.stub.UploadUpdate(chunks, metadata=vehicle.metadata, timeout=RPC_TIMEOUT_S))

    async def _pull(self, vehicle: Vehicle) -> bool:
        """One pull and the task it brings; True once the federation finished."""
        request = federation_pb2.PullTaskRequest(client_id=vehicle.vehicle_id, max_wait_ms=int(LONG_POLL_S * 1000))
        with vehicle.calling(pull=True):
            response = await self._counted(
                "PullTask", vehicle.stub.PullTask(request, metadata=vehicle.metadata, timeout=LONG_POLL_S + RPC_TIMEOUT_S)
            )
        if response.federation_finished:
            self._end_window(finished=True)
            return True
        if response.HasField("task"):
            await self._fit(vehicle, response.task)
        else:
            await asyncio.sleep(response.retry_after_ms / 1000.0)
        return False

    async def _take_part(self, vehicle: Vehicle, interval_s: float) -> None:
        beats = asyncio.create_task(self._heartbeats(vehicle, interval_s))
        try:
            while True:
                try:
                    if await self._pull(vehicle):
                        return
                except CallFailed as error:
                    if error.code in VEHICLE_REFUSALS:
                        return  # counted; no retry helps a vehicle refused as itself
                    await asyncio.sleep(RETRY_S)
        finally:
            beats.cancel()

    async def _join(self, vehicle: Vehicle) -> None:
        await self._take_part(vehicle, await self._register(vehicle))

    # -- the fleet ----------------------------------------------------------------------

    def _mark(self) -> Mark:
        """The server first: what this process does next does not count on either side."""
        server = ProcessSample.read(self._server.pid)
        return Mark(time.perf_counter(), server, _own_cpu_s(), dict(self.calls))

    def _end_window(self, *, finished: bool) -> None:
        if self.window_end is not None:
            return
        self.window_end = self._mark()
        self.errors_in_window = dict(self.errors)
        self.finished = finished
        self.server_sockets = socket_count(self._server.pid)

    def _start(self, vehicle: Vehicle) -> None:
        task = asyncio.create_task(self._join(vehicle))
        task.add_done_callback(self._note_broken)
        self._joined.append(task)

    def _note_broken(self, task: asyncio.Task[None]) -> None:
        if self._broken is None and not task.cancelled():
            self._broken = task.exception()

    async def _until_registered(self, count: int) -> None:
        """Wait for ``count`` registrations; a vehicle that broke or a server that died ends the run."""
        while len(self.register_latency_s) < count:
            if self._broken is not None:
                raise self._broken
            self._server.check_alive()
            await asyncio.sleep(0.05)

    async def _watch_loop(self) -> None:
        """The largest delay of a timer on this loop: how far the fleet process lags behind."""
        while True:
            due = time.perf_counter() + LOOP_TICK_S
            await asyncio.sleep(LOOP_TICK_S)
            self.loop_lag_max_s = max(self.loop_lag_max_s, time.perf_counter() - due)

    async def _probe_server(self) -> None:
        """A health check every second: the server's answer latency, its event loop's backlog included."""
        request = health_pb2.HealthCheckRequest(service="")
        while True:
            started = time.perf_counter()
            in_window = self.window_start is not None and self.window_end is None
            try:
                await self._probe.Check(request, timeout=self._plan.timeout_s)
            except grpc.aio.AioRpcError as error:
                if in_window:
                    self.probe_failures[error.code().name] += 1
            else:
                if in_window:
                    self.probe_latency_s.append(time.perf_counter() - started)
            await asyncio.sleep(max(0.0, PROBE_INTERVAL_S - (time.perf_counter() - started)))

    async def _reference_calls(self) -> None:
        """The gRPC floor: the server's CPU for bare health checks over the vehicles' own connections."""
        stubs = [health_pb2_grpc.HealthStub(channel) for channel in self._channels[:REFERENCE_CHANNELS]]
        request = health_pb2.HealthCheckRequest(service="")
        per_stub = max(1, REFERENCE_CALLS // len(stubs))

        async def check(stub: health_pb2_grpc.HealthStub, calls: int) -> None:
            for _ in range(calls):
                await stub.Check(request, timeout=self._plan.timeout_s)

        await asyncio.gather(*(check(stub, 1) for stub in stubs))  # connections and TLS handshakes first
        start_cpu_s = ProcessSample.read(self._server.pid).cpu_s
        await asyncio.gather(*(check(stub, per_stub) for stub in stubs))
        self.reference_server_cpu_s = ProcessSample.read(self._server.pid).cpu_s - start_cpu_s
        self.reference_calls = per_stub * len(stubs)

    async def _take_part_all(self) -> None:
        """The gRPC floor; register N - 1, idle, open the window, register the last; each vehicle takes part from its
        registration on."""
        await self._reference_calls()
        *first, last = self._vehicles
        started = time.perf_counter()
        for vehicle in first:
            self._start(vehicle)
        await self._until_registered(len(first))
        registered_s = time.perf_counter() - started
        if self._plan.idle_s > 0:
            idle_start = self._mark()
            await asyncio.sleep(self._plan.idle_s)
            self._server.check_alive()
            self.idle = Span.between(idle_start, self._mark())
        self.window_start = self._mark()
        self._start(last)
        await self._until_registered(len(self._vehicles))
        self.registration_s = registered_s + self.register_latency_s[-1]
        await asyncio.gather(*self._joined)

    async def run(self) -> None:
        """Take part until the federation finished or the plan's timeout passed; then close every channel."""
        watcher = asyncio.create_task(self._watch_loop())
        probe = asyncio.create_task(self._probe_server())
        fleet = asyncio.create_task(self._take_part_all())
        server_exit = asyncio.create_task(self._server.exited())
        try:
            done, _ = await asyncio.wait({fleet, server_exit}, timeout=self._plan.timeout_s, return_when=asyncio.FIRST_COMPLETED)
            if fleet in done:
                fleet.result()  # raises what broke a vehicle
            elif server_exit in done:
                if not self.finished:
                    raise self._server.failure("exited before its rounds were done")
                await asyncio.wait({fleet}, timeout=SERVER_EXIT_TIMEOUT_S)  # it told everybody: the vehicles end now
            elif self.window_start is not None:
                self._end_window(finished=False)  # timed out: the window ends now
        finally:
            tasks = (watcher, probe, fleet, server_exit, *self._joined)
            for task in tasks:
                task.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)
            for channel in (self._probe_channel, *self._channels):
                await channel.close()


async def _run_fleet(plan: FleetPlan, server: ServerProcess, port: int, pki: DevPki) -> Fleet:
    fleet = Fleet(plan, server, port, pki)  # gRPC's aio channels belong to the running loop
    await fleet.run()
    return fleet


def _raise_open_file_limit(needed: int) -> None:
    """One descriptor per connection in this process (and in the server, which inherits the limit)."""
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    if soft >= needed:
        return
    if hard != resource.RLIM_INFINITY and hard < needed:
        raise BenchmarkError(f"{needed} open files are needed, the hard limit is {hard}: use --vehicles-per-channel")
    resource.setrlimit(resource.RLIMIT_NOFILE, (needed, hard))


def completed_rounds(state_dir: Path) -> tuple[RoundFigures, ...]:
    """The server's history of its completed rounds, read from its state folder once it stopped."""
    store = StateStore(state_dir)
    try:
        records = store.rounds()
    finally:
        store.close()
    opened_unix = {record.round: record.started_unix for record in records if record.phase == PHASE_DONE}
    rounds: list[RoundFigures] = []
    for entry in round_history(records):
        opened = opened_unix[entry["round"]]
        previous = rounds[-1] if rounds else None
        served = None if previous is None else opened_unix[previous.round] + previous.round_s
        rounds.append(RoundFigures.of(entry, None if served is None else opened - served))
    return tuple(rounds)


def run_fleet(plan: FleetPlan, work_dir: Path) -> FleetResult:
    """Generate the PKI, start the server, run the fleet, read the server's history: the figures of one N."""
    _raise_open_file_limit(plan.channels + FD_MARGIN)
    load_start = os.getloadavg()
    pki = generate_dev_pki(work_dir / "pki", vehicle_ids(plan.vehicles))
    state_dir = work_dir / "state"
    server = ServerProcess(plan.server_settings(pki, state_dir), work_dir / "server.log")
    fleet: Fleet | None = None
    try:
        fleet = asyncio.run(_run_fleet(plan, server, server.wait_serving(), pki))
    finally:
        server.stop(SERVER_EXIT_TIMEOUT_S if fleet is not None and fleet.finished else 0.0)
    start, end = fleet.window_start, fleet.window_end
    if start is None or end is None:
        raise BenchmarkError(f"the fleet of {plan.vehicles} did not register within the timeout of {plan.timeout_s:.0f} s")
    if fleet.finished and server.process.returncode != 0:
        raise server.failure("failed after its rounds")
    return FleetResult(
        plan=plan,
        finished=fleet.finished,
        reference_calls=fleet.reference_calls,
        reference_server_cpu_s=fleet.reference_server_cpu_s,
        registration_s=fleet.registration_s,
        register_latency_s=Spread.of(fleet.register_latency_s),
        idle=fleet.idle,
        window=Span.between(start, end),
        rounds=completed_rounds(state_dir),
        server_before_rounds=start.server,
        server_at_end=end.server,
        server_sockets=fleet.server_sockets,
        server_probe_s=Spread.of(fleet.probe_latency_s),
        server_probe_failures=dict(fleet.probe_failures),
        loop_lag_max_s=fleet.loop_lag_max_s,
        errors=dict(sorted(fleet.errors_in_window.items())),
        errors_after_window=dict(sorted((fleet.errors - Counter(fleet.errors_in_window)).items())),
        error_details=dict(sorted(fleet.error_details.items())),
        model_bytes=fleet.model_bytes,
        update_bytes=fleet.update_bytes,
        server_problems=server.problems(),
        load_average_start=load_start,
        load_average_end=os.getloadavg(),
    )


# --- goals and report ------------------------------------------------------------------------


@dataclass(frozen=True)
class Goal:
    name: str
    passed: bool | None  # None: the fleet sizes it needs were not run
    detail: str

    @property
    def verdict(self) -> str:
        return "NOT RUN" if self.passed is None else "PASS" if self.passed else "FAIL"


def _full_rounds_goal(name: str, result: FleetResult | None) -> Goal:
    if result is None:
        return Goal(name, None, "fleet size not run")
    accepted = [r.accepted for r in result.rounds]
    detail = (
        f"{len(result.rounds)}/{result.plan.rounds} rounds, updates per round {min(accepted, default=0)}"
        f"-{max(accepted, default=0)} of {result.plan.sampled} asked, finished={result.finished}"
    )
    return Goal(name, result.finished and result.every_round_full, detail)


def goals(results: dict[int, FleetResult]) -> list[Goal]:
    full = results.get(GOAL_FULL_ROUNDS_AT)
    connected = results.get(GOAL_CONNECTED)
    cpu = {n: results[n].cpu_ms_per_update if n in results else None for n in (GOAL_CPU_FLAT_FROM, GOAL_CPU_FLAT_TO)}
    low, high = cpu[GOAL_CPU_FLAT_FROM], cpu[GOAL_CPU_FLAT_TO]
    measured = low is not None and high is not None
    cpu_detail = ", ".join(f"N={n}: {'-' if v is None else f'{v:.2f}'} ms" for n, v in cpu.items())
    return [
        _full_rounds_goal(f"N={GOAL_FULL_ROUNDS_AT}: every round completes with every vehicle's update", full),
        Goal(
            f"server CPU <= {GOAL_CPU_MS_PER_UPDATE:g} ms per accepted update at N={GOAL_CPU_FLAT_FROM} and N={GOAL_CPU_FLAT_TO}",
            all(v <= GOAL_CPU_MS_PER_UPDATE for v in (low, high)) if measured else None,  # type: ignore[operator]
            cpu_detail,
        ),
        Goal(
            f"server CPU per update flat: N={GOAL_CPU_FLAT_TO} / N={GOAL_CPU_FLAT_FROM} <= {GOAL_CPU_FLAT_RATIO:g}",
            high / low <= GOAL_CPU_FLAT_RATIO if measured else None,  # type: ignore[operator]
            f"ratio {high / low:.2f}" if measured else "needs both fleet sizes",  # type: ignore[operator]
        ),
        _full_rounds_goal(
            f"N={GOAL_CONNECTED} connected: rounds of {GOAL_SAMPLED} sampled vehicles complete",
            connected if connected is None or connected.plan.sampled == GOAL_SAMPLED else None,
        ),
    ]


def _spread_text(spread: Spread | None, scale: float = 1.0, digits: int = 1) -> str:
    return "-" if spread is None else f"{scale * spread.median:.{digits}f} / {scale * spread.max:.{digits}f}"


def _percent(share: float | None) -> str:
    return "-" if share is None else f"{100 * share:.0f}"


def _probe_text(result: FleetResult) -> str:
    lost = sum(result.server_probe_failures.values())
    return _spread_text(result.server_probe_s, digits=2) + (f" ({lost} unanswered)" if lost else "")


def _updates_per_round(result: FleetResult) -> str:
    accepted = [r.accepted for r in result.rounds] or [0]
    return f"{min(accepted)}-{max(accepted)} of {result.plan.sampled}"


def print_report(results: Sequence[FleetResult], goal_list: Sequence[Goal], out_file: Path) -> None:
    first = results[0]
    print(
        f"\n{MODEL} {json.dumps(HPARAMS)}: update {first.update_bytes:,} bytes, model download {first.model_bytes:,} bytes;"
        f" TLS + a token per vehicle, {first.plan.vehicles_per_channel} vehicle(s) per connection"
    )
    print("\nmeasured rounds (server CPU and calls over the window; % = share of one core)")
    print(
        _table(
            ("N", "sampled", "rounds", "round s med/max", "wait between s med/max", "updates/round", "server CPU ms/update",
             "calls/update", "gRPC floor ms/call, /update", "server CPU %", "server probe s med/max", "fleet CPU %", "fleet loop lag s", "vehicle errors"),
            [
                (
                    f"{r.plan.vehicles:,}", f"{r.plan.sampled:,}", f"{len(r.rounds)}/{r.plan.rounds}",
                    _spread_text(r.round_time_s, digits=2), _spread_text(r.wait_between_rounds_s, digits=2),
                    _updates_per_round(r),
                    "-" if r.cpu_ms_per_update is None else f"{r.cpu_ms_per_update:.2f}",
                    "-" if r.calls_per_update is None else f"{r.calls_per_update:.2f}",
                    f"{r.grpc_floor_ms_per_call:.2f}, "
                    + ("-" if r.grpc_floor_ms_per_update is None else f"{r.grpc_floor_ms_per_update:.2f}"),
                    _percent(r.window.server_core_share), _probe_text(r),
                    _percent(r.window.fleet_core_share), f"{r.loop_lag_max_s:.2f}",
                    _errors_text(r.errors),
                )
                for r in results
            ],
        )
    )
    print("\nthe connected fleet (idle: N - 1 vehicles before round 1; memory in MiB)")
    print(
        _table(
            ("N", "register s", "register ms med/max", "idle s", "idle server CPU %", "idle ms/call", "RSS before rounds",
             "RSS end", "HWM", "sockets", "load avg at start", "vehicle errors after the window"),
            [
                (
                    f"{r.plan.vehicles:,}", f"{r.registration_s:.1f}", _spread_text(r.register_latency_s, 1000.0),
                    "-" if r.idle is None else f"{r.idle.seconds:.0f}",
                    _percent(None if r.idle is None else r.idle.server_core_share),
                    "-" if r.idle_cpu_ms_per_call is None else f"{r.idle_cpu_ms_per_call:.2f}",
                    f"{r.server_before_rounds.rss_kib / 1024:.0f}", f"{r.server_at_end.rss_kib / 1024:.0f}",
                    f"{r.server_at_end.hwm_kib / 1024:.0f}", str(r.server_sockets),
                    " ".join(f"{x:.1f}" for x in r.load_average_start), _errors_text(r.errors_after_window),
                )
                for r in results
            ],
        )
    )
    for r in results:
        for line in r.server_problems:
            print(f"  N={r.plan.vehicles} server log: {line}")
    print()
    for goal in goal_list:
        print(f"{goal.verdict:7}  {goal.name}  ({goal.detail})")
    print(f"wrote {out_file}")


def parse_plans(argv: Sequence[str] | None) -> tuple[list[FleetPlan], Path]:
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument(
        "--fleet-sizes", default=",".join(map(str, DEFAULT_FLEET_SIZES)),
        help="comma-separated numbers of connected vehicles (default: 100,1000,5000)",
    )
    parser.add_argument("--rounds", type=int, default=5, help="measured rounds per fleet size (default: 5)")
    parser.add_argument(
        "--sample", type=int, default=GOAL_SAMPLED, help="vehicles sampled per round of a larger fleet (default: 1000)"
    )
    parser.add_argument("--idle-s", type=float, default=20.0, help="idle span before round 1 (default: 20; 0: none)")
    parser.add_argument("--vehicles-per-channel", type=int, default=1, help="vehicles sharing one connection (default: 1)")
    parser.add_argument("--timeout-s", type=float, default=900.0, help="bound of each fleet size's run (default: 900)")
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT, help=f"folder for {RESULT_FILE} (default: benchmarks/results)")
    parser.add_argument(
        "--quick", action="store_true",
        help=f"smoke test: {QUICK_FLEET_SIZE} vehicles, {QUICK_ROUNDS} rounds, {QUICK_IDLE_S:g} s idle, "
        f"{QUICK_TIMEOUT_S:.0f} s timeout",
    )
    args = parser.parse_args(argv)
    try:
        sizes = [int(size) for size in args.fleet_sizes.split(",") if size]
    except ValueError:
        parser.error(f"--fleet-sizes must be comma-separated integers, got {args.fleet_sizes!r}")
    if args.quick:
        sizes, args.rounds, args.idle_s, args.timeout_s = [QUICK_FLEET_SIZE], QUICK_ROUNDS, QUICK_IDLE_S, QUICK_TIMEOUT_S
    if not sizes or min(sizes) < 2 or min(args.rounds, args.sample, args.vehicles_per_channel) < 1:
        parser.error("fleet sizes must be >= 2, --rounds, --sample and --vehicles-per-channel >= 1")
    if args.idle_s < 0 or args.timeout_s <= 0:
        parser.error("--idle-s must be >= 0 and --timeout-s > 0")
    plans = [
        FleetPlan(n, min(n, args.sample), args.rounds, args.idle_s, args.vehicles_per_channel, args.timeout_s) for n in sizes
    ]
    return plans, args.out


def main(argv: Sequence[str] | None = None) -> int:
    plans, out_dir = parse_plans(argv)
    machine = machine_info()
    started = time.perf_counter()
    results: list[FleetResult] = []
    failures: dict[int, str] = {}
    for plan in plans:
        print(f"N={plan.vehicles:,}: {plan.rounds} rounds of {plan.sampled:,} sampled ...", flush=True)
        with tempfile.TemporaryDirectory(prefix="fedvru-fleet-scale-") as folder:
            try:
                results.append(run_fleet(plan, Path(folder)))
            except BenchmarkError as error:
                failures[plan.vehicles] = str(error)
                print(f"N={plan.vehicles:,}: no figures: {error}", file=sys.stderr, flush=True)
    goal_list = goals({r.plan.vehicles: r for r in results})
    summary = {
        "benchmark": "fleet_scale",
        "command": shlex.join([sys.executable, *sys.argv]),
        "config": {
            "model": MODEL,
            "hparams": HPARAMS,
            "params": sum(p.numel() for p in build_model(MODEL, HPARAMS).parameters()),
            "examples_per_vehicle": EXAMPLES_PER_VEHICLE,
            "delta_std": DELTA_STD,
            "long_poll_s": LONG_POLL_S,
            "register_concurrency": REGISTER_CONCURRENCY,
        },
        "machine": machine,
        "wall_s": time.perf_counter() - started,
        "goals": [{**asdict(goal), "verdict": goal.verdict} for goal in goal_list],
        "results": [r.as_json() for r in results],
        "failures": failures,
    }
    out_dir.mkdir(parents=True, exist_ok=True)
    out_file = out_dir / RESULT_FILE
    out_file.write_text(json.dumps(summary, indent=2) + "\n")
    if results:
        print_report(results, goal_list, out_file)
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
