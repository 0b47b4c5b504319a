"""fedvru against Flower: the full round's wall time and CPU for the same work, in alternating runs.

Why: fedvru's aggregation server is meant to cost at most half of what Flower's costs per
round, in wall time and in CPU. Only a side-by-side run on the same machine, with the same
work and in alternation (the machine's speed drifts), can say whether it does (issue 11).

Work, the same for every system: N client processes; a 1,053,954-parameter model (round_overhead's
``lstm-ed``; Flower gets the very tensors of fedvru's seeded version 0 as float32 arrays); no
training: a client takes the global model and answers at once with a seeded Gaussian delta
(std ``DELTA_STD``) in the model's shapes, fedvru's as a raw DELTA update, Flower's as the
received weights plus that delta; FedAvg; every client in every round; no evaluation.

Systems, all real processes on 127.0.0.1:

* ``fedvru``: ``python -m fedvru.server`` (plaintext, fedavg; as deployed, so its round journal
  fdatasyncs every update) and N processes running round_overhead's ``run_client``.
* ``flower-legacy``: ``flwr.server.start_server`` (gRPC bidi streams) and N
  ``flwr.client.start_client`` with a NumPyClient, deprecated since Flower 1.13, present in 1.42.
* ``flower-current``: Flower's deployment runtime: ``flower-superlink --insecure``, N
  ``flower-supernode --insecure`` and the ServerApp/ClientApp below, submitted with ``flwr run``.
  Flower itself starts a SuperExec for the SuperLink and for each SuperNode, one ServerApp
  process per run and one ClientApp process per message, all counted. The FAB holds only its
  pyproject.toml: the components are this module's, found on PYTHONPATH; nothing is installed at
  run time. Flower's usage telemetry and update check are off (``FLOWER_ENV``) for every Flower process.

Figures per measured round r: the round time is from the opening of round r to the opening of
round r+1 (fedvru: as its round journal records them; Flower: when its FedAvg configures the
round's training), so it holds dispatch, downloads, client work, uploads, aggregation and
publishing; the CPU is the user + system time that every process of the system (server, clients
and all their descendants, from /proc/<pid>/stat) spent between the same two openings, sampled
every ``SAMPLE_S`` and interpolated, in total and apart for the server's processes (Flower
current: the SuperLink's) and the clients' (the SuperNodes'). The first rounds are warm-up; one trailing round's opening
ends the last measured round. Systems alternate (A B C A B C ...) for ``--repetitions``, and
each system's medians and p90s pool its measured rounds of all repetitions.

Goal: fedvru's median round time and median CPU per round at most ``GOAL_RATIO`` of Flower
legacy's (PASS/FAIL); ratios against Flower's current runtime are reported too.

This file is also the Flower App's module: Flower imports it in every ClientApp process, one per
message, so its module level imports only the standard library, numpy and flwr (whose import the
ClientApp pays anyway), and what needs torch or fedvru (about 5 s of CPU to import) is imported
where it is used. For the same reason the current runtime's ClientApp draws its delta with numpy,
a few ms slower than torch per update, immaterial against that runtime's seconds per round.

Exit status: 0 when the benchmark ran (PASS or FAIL is in the report), ``EXIT_NO_FLOWER`` when
flwr is not installed (the ``bench`` extra, then ``pip install --no-deps flwr==1.42.0``), 1 on a failure.

    python benchmarks/vs_flower.py [--clients 10] [--repetitions 3] [--rounds 10] [--warmup 2]
        [--current-rounds 3] [--current-warmup 1] [--systems fedvru,flower-legacy,flower-current]
        [--out DIR] [--quick]
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import shlex
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass, fields, replace
from importlib import metadata
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

EXIT_NO_FLOWER = 3
try:
    import tomli_w  # a requirement of flwr
    from flwr.app import ArrayRecord, ConfigRecord, Context, Message, MetricRecord, RecordDict
    from flwr.client import NumPyClient, start_client
    from flwr.clientapp import ClientApp
    from flwr.common import FitIns, FitRes, NDArrays, Parameters, Scalar, ndarrays_to_parameters
    from flwr.server import ClientManager, start_server
    from flwr.server import ServerConfig as LegacyServerConfig
    from flwr.server.client_proxy import ClientProxy
    from flwr.server.strategy import FedAvg as LegacyFedAvg
    from flwr.serverapp import Grid, ServerApp
    from flwr.serverapp.strategy import FedAvg
except ModuleNotFoundError as missing:
    print(
        f"vs_flower: Flower is not installed ({missing.name} cannot be imported). Install the bench extra, then flwr "
        "itself: pip install -e '.[bench]' && pip install --no-deps flwr==1.42.0",
        file=sys.stderr,
    )
    raise SystemExit(EXIT_NO_FLOWER) from None

if TYPE_CHECKING:
    from _typeshed import DataclassInstance
    from round_overhead import ClientJob, Plan

FEDVRU, LEGACY, CURRENT = "fedvru", "flower-legacy", "flower-current"
SYSTEMS = (FEDVRU, LEGACY, CURRENT)
BENCH_DIR = Path(__file__).resolve().parent
MODULE = Path(__file__).stem  # what Flower imports, from PYTHONPATH, for the App's components
VENV_BIN = Path(sys.executable).parent  # flwr's commands, and flower-superexec that the SuperLink runs by name
DEFAULT_OUT = BENCH_DIR / "results"
RESULT_FILE = "vs_flower.json"
# Loopback only: no usage telemetry, no update check.
FLOWER_ENV = {"FLWR_TELEMETRY_ENABLED": "0", "FLWR_DISABLE_UPDATE_CHECK": "1"}
SERVER, CLIENTS = "server", "clients"  # the parts of a system whose CPU is reported apart
SAMPLE_S = 0.02
TREE_REFRESH_SAMPLES = 10  # descendants are looked up every 10th sample; a process's own reading every sample
CLOCK_TICKS = os.sysconf("SC_CLK_TCK")
RUN_TIMEOUT_S = {FEDVRU: 600.0, LEGACY: 600.0, CURRENT: 1800.0}
STOP_GRACE_S = 10.0
POLL_S = 0.2
GOAL_RATIO = 0.5
LOG_TAIL_LINES = 20


# --- what a Flower server and its clients are told --------------------------------------------


@dataclass(frozen=True)
class FlowerRun:
    """One Flower federation's settings; also the Flower App's run config, hence only scalars."""

    clients: int
    rounds: int
    initial_state: str  # .npz of the global model's version 0, in state order
    round_log: str  # where the server writes its RoundLog
    delta_std: float
    examples: int  # each update's weight in FedAvg


@dataclass(frozen=True)
class LegacyJob:
    address: str
    seed: int  # a client's delta; unused by the server
    run: FlowerRun

    @classmethod
    def from_json(cls, job: dict[str, Any]) -> LegacyJob:
        return cls(job["address"], job["seed"], FlowerRun(**job["run"]))


def load_state(path: str) -> NDArrays:
    with np.load(path) as arrays:
        return [arrays[name] for name in arrays.files]


def plus_delta(arrays: NDArrays, draw: Callable[[tuple[int, ...]], np.ndarray]) -> NDArrays:
    """A Flower client's answer instead of training: the received weights plus a drawn delta."""
    return [array + draw(array.shape) for array in arrays]


class RoundLog:
    """A Flower server's round openings and aggregated update counts, as JSON lines for the benchmark."""

    def __init__(self, path: str) -> None:
        self._path = Path(path)

    def _write(self, **entry: object) -> None:
        with self._path.open("a") as log:
            log.write(json.dumps(entry) + "\n")

    def opened(self, server_round: int) -> None:
        self._write(round=server_round, opened_unix=time.time())

    def aggregated(self, server_round: int, updates: int) -> None:
        self._write(round=server_round, updates=updates)

    def finished(self) -> None:
        self._write(finished=True)


@dataclass(frozen=True)
class RoundTimes:
    """Any system's rounds in order: when each opened and how many updates it aggregated."""

    opened_unix: list[float]  # round r opened at opened_unix[r - 1]
    updates: list[int]
    finished: bool  # the federation ended after its last round


def read_round_log(path: Path) -> RoundTimes:
    entries = [json.loads(line) for line in path.read_text().splitlines()] if path.exists() else []
    opened = {entry["round"]: entry["opened_unix"] for entry in entries if "opened_unix" in entry}
    updates = {entry["round"]: entry["updates"] for entry in entries if "updates" in entry}
    return RoundTimes(
        [opened[r] for r in sorted(opened)], [updates[r] for r in sorted(updates)], any("finished" in e for e in entries)
    )


# --- Flower legacy: start_server / start_client -----------------------------------------------


class TimedLegacyFedAvg(LegacyFedAvg):
    """Flower's legacy FedAvg over every client, no evaluation, noting each round in a RoundLog."""

    def __init__(self, run: FlowerRun) -> None:
        super().__init__(
            fraction_fit=1.0,
            fraction_evaluate=0.0,
            min_fit_clients=run.clients,
            min_available_clients=run.clients,
            initial_parameters=ndarrays_to_parameters(load_state(run.initial_state)),
        )
        self._log = RoundLog(run.round_log)

    def configure_fit(
        self, server_round: int, parameters: Parameters, client_manager: ClientManager
    ) -> list[tuple[ClientProxy, FitIns]]:
        self._log.opened(server_round)
        return super().configure_fit(server_round, parameters, client_manager)

    def aggregate_fit(
        self,
        server_round: int,
        results: list[tuple[ClientProxy, FitRes]],
        failures: list[tuple[ClientProxy, FitRes] | BaseException],
    ) -> tuple[Parameters | None, dict[str, Scalar]]:
        aggregated = super().aggregate_fit(server_round, results, failures)
        self._log.aggregated(server_round, len(results))
        return aggregated


class DeltaClient(NumPyClient):
    """A legacy Flower client that answers every fit at once (``plus_delta``)."""

    def __init__(self, draw: Callable[[tuple[int, ...]], np.ndarray], examples: int) -> None:
        self._draw = draw
        self._examples = examples

    def fit(self, parameters: NDArrays, config: dict[str, Scalar]) -> tuple[NDArrays, int, dict[str, Scalar]]:
        return plus_delta(parameters, self._draw), self._examples, {}


def legacy_server_role(job: dict[str, Any]) -> None:
    legacy = LegacyJob.from_json(job)
    start_server(
        server_address=legacy.address,
        config=LegacyServerConfig(num_rounds=legacy.run.rounds),
        strategy=TimedLegacyFedAvg(legacy.run),
    )
    RoundLog(legacy.run.round_log).finished()


def legacy_client_role(job: dict[str, Any]) -> None:
    """Draws with torch, as fedvru's clients do: this process lives for the whole run, like theirs."""
    import torch

    legacy = LegacyJob.from_json(job)
    torch.set_num_threads(1)
    generator = torch.Generator().manual_seed(legacy.seed)

    def draw(shape: tuple[int, ...]) -> np.ndarray:
        return torch.randn(shape, generator=generator).mul_(legacy.run.delta_std).numpy()

    start_client(server_address=legacy.address, client=DeltaClient(draw, legacy.run.examples).to_client(), insecure=True)


# --- Flower's current runtime: the ServerApp and ClientApp that ``flwr run`` submits ----------


class TimedFedAvg(FedAvg):
    """Flower's FedAvg over every SuperNode, no evaluation, noting each round in a RoundLog."""

    def __init__(self, run: FlowerRun) -> None:
        super().__init__(
            fraction_train=1.0, fraction_evaluate=0.0, min_train_nodes=run.clients, min_available_nodes=run.clients
        )
        self._log = RoundLog(run.round_log)

    def configure_train(self, server_round: int, arrays: ArrayRecord, config: ConfigRecord, grid: Grid) -> Iterable[Message]:
        self._log.opened(server_round)
        return super().configure_train(server_round, arrays, config, grid)

    def aggregate_train(
        self, server_round: int, replies: Iterable[Message]
    ) -> tuple[ArrayRecord | None, MetricRecord | None]:
        replies = list(replies)
        aggregated = super().aggregate_train(server_round, replies)
        self._log.aggregated(server_round, sum(not reply.has_error() for reply in replies))
        return aggregated


server_app = ServerApp()
client_app = ClientApp()


@server_app.main()
def flower_server_main(grid: Grid, context: Context) -> None:
    run = FlowerRun(**context.run_config)  # type: ignore[arg-type]  # the keys and types that FlowerRun wrote
    TimedFedAvg(run).start(
        grid=grid, initial_arrays=ArrayRecord(numpy_ndarrays=load_state(run.initial_state)), num_rounds=run.rounds
    )
    RoundLog(run.round_log).finished()


@client_app.train()
def flower_client_train(message: Message, context: Context) -> Message:
    run = FlowerRun(**context.run_config)  # type: ignore[arg-type]
    rng = np.random.default_rng([context.node_id, int(message.content["config"]["server-round"])])

    def draw(shape: tuple[int, ...]) -> np.ndarray:
        return rng.standard_normal(shape, dtype=np.float32) * np.float32(run.delta_std)

    arrays = plus_delta(message.content["arrays"].to_numpy_ndarrays(), draw)
    reply = {"arrays": ArrayRecord(numpy_ndarrays=arrays), "metrics": MetricRecord({"num-examples": run.examples})}
    return Message(RecordDict(reply), reply_to=message)


# --- fedvru's client ----------------------------------------------------------------------------


def fedvru_client_role(job: dict[str, Any]) -> None:
    import torch
    from round_overhead import ClientJob, run_client

    torch.set_num_threads(1)
    run_client(ClientJob(**job))


ROLES: dict[str, Callable[[dict[str, Any]], None]] = {
    "fedvru-client": fedvru_client_role,
    "flower-legacy-server": legacy_server_role,
    "flower-legacy-client": legacy_client_role,
}


def role_command(role: str, job: DataclassInstance) -> list[str]:
    return [sys.executable, str(Path(__file__).resolve()), "--role", role, "--job", json.dumps(asdict(job))]


# --- processes and their CPU ------------------------------------------------------------------


class Processes:
    """One run's processes, each in a session of its own with its output in a log file; all
    process groups still alive are ended when the run ends, the descendants Flower started too."""

    def __init__(self, folder: Path) -> None:
        self._folder = folder
        self._started: list[tuple[str, subprocess.Popen[bytes]]] = []
        self._counted: dict[int, str] = {}

    def __enter__(self) -> Processes:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self._signal_all(signal.SIGTERM)
        deadline = time.monotonic() + STOP_GRACE_S
        for _, process in self._started:
            try:
                process.wait(max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                pass
        self._signal_all(signal.SIGKILL)
        for _, process in self._started:
            process.wait()

    def _signal_all(self, signum: int) -> None:
        for _, process in self._started:
            try:
                os.killpg(process.pid, signum)  # its own session: the group's id is its pid
            except ProcessLookupError:
                pass

    def start(self, name: str, part: str | None, command: Sequence[str | Path], env: dict[str, str]) -> subprocess.Popen[bytes]:
        """``part`` (SERVER or CLIENTS) counts its CPU, and its descendants', as that part's; None does not count it."""
        with (self._folder / f"{name}.log").open("wb") as log:
            process = subprocess.Popen(
                [str(piece) for piece in command], stdout=log, stderr=subprocess.STDOUT, env={**os.environ, **env},
                start_new_session=True,
            )
        self._started.append((name, process))
        if part is not None:
            self._counted[process.pid] = part
        return process

    def counted(self) -> dict[int, str]:
        return dict(self._counted)

    def failure(self, name: str, what: str) -> RuntimeError:
        log = self._folder / f"{name}.log"
        tail = "\n".join(log.read_text(errors="replace").splitlines()[-LOG_TAIL_LINES:])
        return RuntimeError(f"{name} {what}; the end of {log}:\n{tail}")

    def wait(self, name: str, process: subprocess.Popen[bytes], deadline: float) -> None:
        """Wait until ``process`` exits, by ``deadline`` (monotonic), with status 0."""
        try:
            code = process.wait(max(0.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            raise self.failure(name, "did not finish in time") from None
        if code != 0:
            raise self.failure(name, f"exited with status {code}")


def cpu_s(pid: int) -> float | None:
    """User + system time of ``pid`` and of the children it waited for; None once it is gone."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    after_name = stat[stat.rindex(")") + 2 :].split()  # the name may hold spaces; fields from the 3rd on follow it
    return sum(int(ticks) for ticks in after_name[11:15]) / CLOCK_TICKS  # utime, stime, cutime, cstime


def descendants(pid: int) -> list[int]:
    found: list[int] = []
    pending = [pid]
    while pending:
        parent = pending.pop()
        try:
            threads = os.listdir(f"/proc/{parent}/task")
        except OSError:
            continue
        for thread in threads:  # each thread lists the children it started
            try:
                children = [int(child) for child in Path(f"/proc/{parent}/task/{thread}/children").read_text().split()]
            except OSError:
                continue
            found.extend(children)
            pending.extend(children)
    return found


class CpuSampler:
    """The CPU time of a run's counted processes with all their descendants, summed per part
    every ``SAMPLE_S``.

    A reading includes the children a process waited for, so a ClientApp process that ended
    still counts, once, through its parent; a counted process, which this benchmark reaps
    itself, keeps its last reading once it is gone.
    """

    def __init__(self, counted: Callable[[], dict[int, str]]) -> None:
        self._counted = counted
        self._last: dict[int, float] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._sample, name="vs-flower-cpu", daemon=True)
        self.times_unix: list[float] = []
        self.totals_s: dict[str, list[float]] = {SERVER: [], CLIENTS: []}

    def __enter__(self) -> CpuSampler:
        self._thread.start()
        return self

    def __exit__(self, *exc_info: object) -> None:
        self._stop.set()
        self._thread.join()

    def _sample(self) -> None:
        roots: dict[int, str] = {}
        below: dict[int, list[int]] = {}
        for sample in itertools.count():
            if sample % TREE_REFRESH_SAMPLES == 0:
                roots = self._counted()
                below = {root: descendants(root) for root in roots}
            totals = dict.fromkeys(self.totals_s, 0.0)
            for root, part in roots.items():
                if (reading := cpu_s(root)) is not None:
                    self._last[root] = reading
                totals[part] += self._last.get(root, 0.0) + sum(
                    reading for pid in below[root] if (reading := cpu_s(pid)) is not None
                )
            self.times_unix.append(time.time())
            for part, total in totals.items():
                self.totals_s[part].append(total)
            if self._stop.wait(SAMPLE_S):
                return

    def between(self, part: str, start_unix: float, end_unix: float) -> float:
        if not self.times_unix or not self.times_unix[0] <= start_unix < end_unix <= self.times_unix[-1]:
            raise RuntimeError("a round lies outside the CPU samples")
        return float(np.diff(np.interp([start_unix, end_unix], self.times_unix, self.totals_s[part]))[0])


# --- the three systems ------------------------------------------------------------------------


@dataclass(frozen=True)
class Workload:
    initial_state: Path  # fedvru's version 0, for Flower
    delta_std: float
    examples: int
    seed: int


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return int(probe.getsockname()[1])


def wait_for_port(port: int, deadline: float) -> None:
    while time.monotonic() < deadline:
        with socket.socket() as probe:
            if probe.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(POLL_S)
    raise RuntimeError(f"nothing listens on 127.0.0.1:{port}")


def run_fedvru(plan: Plan, folder: Path, processes: Processes, work: Workload, deadline: float) -> RoundTimes:
    from fedvru.common.config import ENV_PREFIX
    from fedvru.server.service import round_history
    from fedvru.server.store import PHASE_DONE, StateStore
    from round_overhead import ClientJob, server_config

    port = free_port()
    config = replace(server_config(plan, "raw", folder / "state"), listen_address=f"127.0.0.1:{port}", strategy="fedavg")
    # every setting, so that no FEDVRU_* variable of the caller's environment changes the server
    settings = {ENV_PREFIX + field.name.upper(): str(getattr(config, field.name)) for field in fields(config)}
    server = processes.start("server", SERVER, [sys.executable, "-m", "fedvru.server"], settings)
    jobs = {f"client-{index}": ClientJob(f"127.0.0.1:{port}", index, work.seed + index) for index in range(plan.clients)}
    clients = [(name, processes.start(name, CLIENTS, role_command("fedvru-client", job), {})) for name, job in jobs.items()]
    for name, process in [*clients, ("server", server)]:
        processes.wait(name, process, deadline)
    store = StateStore(config.state_dir)
    try:
        records = store.rounds()
    finally:
        store.close()
    history = round_history(records)
    return RoundTimes(
        [record.started_unix for record in records if record.phase == PHASE_DONE],
        [int(entry["completed"]) for entry in history],  # type: ignore[call-overload]
        finished=len(history) == plan.total_rounds,
    )


def flower_run(plan: Plan, folder: Path, work: Workload) -> FlowerRun:
    return FlowerRun(
        plan.clients, plan.total_rounds, str(work.initial_state), str(folder / "rounds.jsonl"), work.delta_std, work.examples
    )


def run_flower_legacy(plan: Plan, folder: Path, processes: Processes, work: Workload, deadline: float) -> RoundTimes:
    address = f"127.0.0.1:{free_port()}"
    run = flower_run(plan, folder, work)
    server = processes.start("server", SERVER, role_command("flower-legacy-server", LegacyJob(address, 0, run)), FLOWER_ENV)
    jobs = {f"client-{index}": LegacyJob(address, work.seed + index, run) for index in range(plan.clients)}
    clients = [
        (name, processes.start(name, CLIENTS, role_command("flower-legacy-client", job), FLOWER_ENV)) for name, job in jobs.items()
    ]
    for name, process in [("server", server), *clients]:
        processes.wait(name, process, deadline)
    return read_round_log(Path(run.round_log))


def run_flower_current(plan: Plan, folder: Path, processes: Processes, work: Workload, deadline: float) -> RoundTimes:
    run = flower_run(plan, folder, work)
    home, app = folder / "flwr-home", folder / "app"
    home.mkdir()
    app.mkdir()
    link_port = free_port()
    (home / "config.toml").write_text(
        tomli_w.dumps({"superlink": {"default": "bench", "bench": {"address": f"127.0.0.1:{link_port}", "insecure": True}}})
    )
    # The FAB holds only this project file: its components live in this module, on PYTHONPATH.
    project = {
        "project": {"name": "fedvru-vs-flower", "version": "1.0.0", "description": "benchmarks/vs_flower.py",
                    "license": "Apache-2.0", "dependencies": [f"flwr>={metadata.version('flwr')}"]},
        "tool": {"flwr": {"app": {
            "publisher": "fedvru",
            "components": {"serverapp": f"{MODULE}:server_app", "clientapp": f"{MODULE}:client_app"},
            "config": asdict(run),
        }}},
    }
    (app / "pyproject.toml").write_text(tomli_w.dumps(project))
    env = {
        **FLOWER_ENV,
        "FLWR_HOME": str(home),
        "PATH": os.pathsep.join([str(VENV_BIN), os.environ.get("PATH", "")]),
        "PYTHONPATH": os.pathsep.join([str(BENCH_DIR), *filter(None, [os.environ.get("PYTHONPATH")])]),
    }
    processes.start(
        "superlink",
        SERVER,
        [VENV_BIN / "flower-superlink", "--insecure", "--disable-runtime-dependency-installation", "--host", "127.0.0.1",
         "--port", str(link_port)],
        env,
    )
    wait_for_port(link_port, deadline)
    for index in range(plan.clients):
        processes.start(
            f"supernode-{index}",
            CLIENTS,
            [VENV_BIN / "flower-supernode", "--insecure", "--superlink", f"127.0.0.1:{link_port}", "--port", str(free_port())],
            env,
        )
    submit = processes.start("flwr-run", None, [VENV_BIN / "flwr", "run", app, "bench"], env)  # gone before round 1
    processes.wait("flwr-run", submit, deadline)
    while not (times := read_round_log(Path(run.round_log))).finished:
        if time.monotonic() > deadline:
            raise processes.failure("superlink", "did not finish the run in time")
        time.sleep(POLL_S)
    return times


RUNNERS: dict[str, Callable[[Plan, Path, Processes, Workload, float], RoundTimes]] = {
    FEDVRU: run_fedvru,
    LEGACY: run_flower_legacy,
    CURRENT: run_flower_current,
}


# --- measurement ----------------------------------------------------------------------------


@dataclass(frozen=True)
class RoundFigure:
    round: int
    wall_s: float
    server_cpu_s: float  # the server's processes (Flower current: the SuperLink's)
    clients_cpu_s: float  # the clients' (Flower current: the SuperNodes')

    @property
    def cpu_s(self) -> float:
        return self.server_cpu_s + self.clients_cpu_s


@dataclass(frozen=True)
class SystemRun:
    system: str
    repetition: int
    load_average_at_start: tuple[float, float, float]
    rounds: list[RoundFigure]


def measure(plan: Plan, times: RoundTimes, sampler: CpuSampler) -> list[RoundFigure]:
    expected = [plan.clients] * plan.total_rounds
    if not times.finished or len(times.opened_unix) != plan.total_rounds or times.updates != expected:
        raise RuntimeError(
            f"expected a finished federation of {plan.total_rounds} rounds of {plan.clients} updates, got "
            f"{len(times.opened_unix)} openings, updates {times.updates}, finished {times.finished}"
        )
    opened = times.opened_unix
    return [
        RoundFigure(
            r, opened[r] - opened[r - 1], *(sampler.between(part, opened[r - 1], opened[r]) for part in (SERVER, CLIENTS))
        )
        for r in plan.measured
    ]


def run_system(system: str, repetition: int, plan: Plan, work: Workload, folder: Path) -> SystemRun:
    folder.mkdir(parents=True)
    load = os.getloadavg()
    deadline = time.monotonic() + RUN_TIMEOUT_S[system]
    with Processes(folder) as processes, CpuSampler(processes.counted) as sampler:
        times = RUNNERS[system](plan, folder, processes, replace(work, seed=work.seed + 1000 * repetition), deadline)
    return SystemRun(system, repetition, load, measure(plan, times, sampler))


def _spread(values: Sequence[float]) -> dict[str, float]:
    return {"median": float(np.median(values)), "p90": float(np.percentile(values, 90)), "mean": float(np.mean(values))}


def summarize(system: str, plan: Plan, runs: list[SystemRun]) -> dict[str, Any]:
    mine = [run for run in runs if run.system == system]
    rounds = [figure for run in mine for figure in run.rounds]
    return {
        "system": system,
        "clients": plan.clients,
        "warmup": plan.warmup,
        "rounds_per_repetition": plan.rounds,
        "rounds_measured": len(rounds),
        "round_s": _spread([figure.wall_s for figure in rounds]),
        "cpu_s_per_round": _spread([figure.cpu_s for figure in rounds]),
        "server_cpu_s_per_round": _spread([figure.server_cpu_s for figure in rounds]),
        "clients_cpu_s_per_round": _spread([figure.clients_cpu_s for figure in rounds]),
        "repetitions": [
            {
                "repetition": run.repetition,
                "load_average_at_start": list(run.load_average_at_start),
                "round_s_median": float(np.median([figure.wall_s for figure in run.rounds])),
                "cpu_s_per_round_median": float(np.median([figure.cpu_s for figure in run.rounds])),
                "rounds": [{**asdict(figure), "cpu_s": figure.cpu_s} for figure in run.rounds],
            }
            for run in mine
        ],
    }


def ratios(results: dict[str, dict[str, Any]]) -> dict[str, dict[str, float]]:
    """fedvru's figure over each Flower system's."""
    fedvru = results[FEDVRU]
    return {
        system: {
            "round_median": fedvru["round_s"]["median"] / result["round_s"]["median"],
            "round_p90": fedvru["round_s"]["p90"] / result["round_s"]["p90"],
            "cpu_median": fedvru["cpu_s_per_round"]["median"] / result["cpu_s_per_round"]["median"],
        }
        for system, result in results.items()
        if system != FEDVRU
    }


def goal(ratio: dict[str, dict[str, float]]) -> dict[str, Any] | None:
    if LEGACY not in ratio:
        return None
    round_ok = ratio[LEGACY]["round_median"] <= GOAL_RATIO
    cpu_ok = ratio[LEGACY]["cpu_median"] <= GOAL_RATIO
    return {"against": LEGACY, "ratio_at_most": GOAL_RATIO, "round_met": round_ok, "cpu_met": cpu_ok,
            "verdict": "PASS" if round_ok and cpu_ok else "FAIL"}


# --- report ----------------------------------------------------------------------------------


def print_report(summary: dict[str, Any], out_file: Path) -> None:
    from round_overhead import _table

    results: dict[str, dict[str, Any]] = summary["results"]
    ratio: dict[str, dict[str, float]] = summary["ratios"]
    config = summary["config"]
    print(
        f"{config['clients']} clients, {config['model']} = {config['params']:,} parameters, no training, "
        f"{config['repetitions']} alternating repetitions; median / p90 over the measured rounds of all repetitions"
    )
    print(
        _table(
            ("system", "rounds", "round s", "CPU-s / round", "server CPU-s", "clients CPU-s", "fedvru/it round",
             "fedvru/it CPU"),
            [
                (
                    system, str(result["rounds_measured"]),
                    *(f"{result[name]['median']:.3f} / {result[name]['p90']:.3f}" for name in ("round_s", "cpu_s_per_round")),
                    *(f"{result[name]['median']:.3f}" for name in ("server_cpu_s_per_round", "clients_cpu_s_per_round")),
                    f"{ratio[system]['round_median']:.3f}" if system in ratio else "-",
                    f"{ratio[system]['cpu_median']:.3f}" if system in ratio else "-",
                )
                for system, result in results.items()
            ],
        )
    )
    print("\nper repetition (round s median, CPU-s / round median, load average at start):")
    for system, result in results.items():
        cells = [
            f"{rep['round_s_median']:.3f} s, {rep['cpu_s_per_round_median']:.3f} CPU-s, "
            f"load {rep['load_average_at_start'][0]:.1f}"
            for rep in result["repetitions"]
        ]
        print(f"  {system:<15} " + " | ".join(cells))
    verdict = summary["goal"]
    if verdict is not None:
        print(
            f"\ngoal fedvru <= {GOAL_RATIO} x {LEGACY} (median round and CPU per round): {verdict['verdict']} "
            f"(round {'met' if verdict['round_met'] else 'missed'}, CPU {'met' if verdict['cpu_met'] else 'missed'})"
        )
    machine = summary["machine"]
    print(f"load average before {machine['load_average_at_start']}, after {machine['load_average_at_end']}")
    print(f"versions {summary['versions']}")
    print(f"wrote {out_file}")


def versions() -> dict[str, str]:
    return {name: metadata.version(name) for name in ("fedvru", "flwr", "torch", "numpy", "grpcio", "protobuf")}


# --- command line ------------------------------------------------------------------------------


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--clients", type=int, default=10, help="client processes per system, all in every round (default: 10)")
    parser.add_argument("--repetitions", type=int, default=3, help="alternating runs of every system (default: 3)")
    parser.add_argument(
        "--rounds", type=int, default=10, help="measured rounds per run of fedvru and Flower legacy (default: 10)"
    )
    parser.add_argument("--warmup", type=int, default=2, help="their unmeasured rounds first (default: 2)")
    parser.add_argument(
        "--current-rounds", type=int, default=3, help="measured rounds per run of Flower's current runtime (default: 3)"
    )
    parser.add_argument("--current-warmup", type=int, default=1, help="its unmeasured rounds first (default: 1)")
    parser.add_argument("--systems", default=",".join(SYSTEMS), help=f"comma-separated, fedvru first: {','.join(SYSTEMS)}")
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT, help=f"folder for {RESULT_FILE} (default: benchmarks/results)")
    parser.add_argument(
        "--quick", action="store_true",
        help="smoke test: 1 repetition of 3 clients and the 50k-parameter model, 1 measured round "
        "(after 1 warm-up; none for the current runtime)",
    )
    parser.add_argument("--role", choices=sorted(ROLES), help=argparse.SUPPRESS)  # a process this benchmark starts
    parser.add_argument("--job", type=json.loads, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    systems = tuple(name for name in args.systems.split(",") if name)
    if not systems or systems[0] != FEDVRU or len(systems) < 2 or not set(systems) <= set(SYSTEMS):
        parser.error(f"--systems must be fedvru and one or both of {LEGACY},{CURRENT}, got {args.systems!r}")
    args.systems = systems
    if min(args.clients, args.repetitions, args.rounds, args.current_rounds) < 1 or min(args.warmup, args.current_warmup) < 0:
        parser.error("--clients, --repetitions and the rounds must be >= 1, the warm-ups >= 0")
    return args


def _stop(signum: int, frame: object) -> None:
    raise SystemExit(128 + signum)


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    if args.role is not None:
        ROLES[args.role](args.job)
        return 0
    signal.signal(signal.SIGTERM, _stop)  # unwinds, so that every run still ends the processes it started
    import torch
    from fedvru.server.app import initial_model_state
    from round_overhead import (
        DELTA_STD, EXAMPLES_PER_CLIENT, FULL_HPARAMS, MODEL, QUICK_HPARAMS, Plan, machine_info, server_config,
    )

    torch.set_num_threads(1)
    if args.quick:
        args.clients, args.repetitions, args.rounds, args.warmup, args.current_rounds, args.current_warmup = 3, 1, 1, 1, 1, 0
    hparams = QUICK_HPARAMS if args.quick else FULL_HPARAMS
    plans = {
        FEDVRU: Plan(args.clients, args.rounds, args.warmup, hparams, ("raw",)),
        LEGACY: Plan(args.clients, args.rounds, args.warmup, hparams, ("raw",)),
        CURRENT: Plan(args.clients, args.current_rounds, args.current_warmup, hparams, ("raw",)),
    }
    machine = machine_info()
    started = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="fedvru-vs-flower-") as scratch:
        folder = Path(scratch)
        state = initial_model_state(server_config(plans[FEDVRU], "raw", folder / "unused"))
        np.savez(folder / "initial.npz", *[tensor.numpy() for tensor in state.values()])
        work = Workload(folder / "initial.npz", DELTA_STD, EXAMPLES_PER_CLIENT, seed=0)
        runs = [
            run_system(system, repetition, plans[system], work, folder / f"{repetition}-{system}")
            for repetition in range(args.repetitions)
            for system in args.systems
        ]
    machine["load_average_at_end"] = list(os.getloadavg())
    results = {system: summarize(system, plans[system], runs) for system in args.systems}
    ratio = ratios(results)
    summary = {
        "benchmark": "vs_flower",
        "command": shlex.join([sys.executable, *sys.argv]),
        "config": {
            "clients": args.clients, "repetitions": args.repetitions, "model": MODEL, "hparams": hparams,
            "params": sum(tensor.numel() for tensor in state.values()), "delta_std": DELTA_STD,
            "examples_per_client": EXAMPLES_PER_CLIENT, "cpu_sample_s": SAMPLE_S, "order": list(args.systems),
        },
        "versions": versions(),
        "machine": machine,
        "wall_s": time.perf_counter() - started,
        "results": results,
        "ratios": ratio,
        "goal": goal(ratio),
    }
    args.out.mkdir(parents=True, exist_ok=True)
    out_file = args.out / RESULT_FILE
    out_file.write_text(json.dumps(summary, indent=2) + "\n")
    print_report(summary, out_file)
    return 0


if __name__ == "__main__":
    sys.exit(main())
