"""Server overhead per federated round, and update bytes per round for each update encoding.

Why: the aggregation server must never be what makes a round slow, and the lossy encodings
must actually shrink what vehicles send. With no local training, whatever a round costs beyond
the clients' own computation is the federation machinery itself.

Setup. One real server runs in this process (``start_server`` on 127.0.0.1, torch on one
thread). N client processes (multiprocessing ``spawn``, one torch thread each) speak the real
protocol through ``FederationConnection``: register, long-poll for a task, download and decode
the global model as a vehicle does (``decode_model_payload``, which checks its SHA-256; a version
already held is not downloaded again, though every round brings a new one), draw a seeded
Gaussian delta of the model's shapes instead of training, encode it with the round's encoding,
upload it and wait for the acknowledgement. Every round takes all N clients (min_available = min_fit = min_fit_results = N,
fraction_fit 1, no evaluation, a deadline far out of reach). Each encoding gets a fresh server;
its first ``--warmup`` rounds are not measured.

Definitions, per measured round r (every timestamp is this machine's wall clock, shared by all
processes):

* round time: from the opening of round r to the opening of round r+1, both as the server
  records them. That is the fit phase, which ``history()`` reports as ``duration_s`` (open until
  the driver decides to close), plus the close work ``duration_s`` leaves out (aggregate, commit
  and reload the new model). One unmeasured round runs last so that every measured round has a
  successor.
* a client's compute: its own local work on the task, i.e. decode the model, draw the delta,
  encode and serialize the update.
* a client's own work: from receiving its task until gRPC has taken the last chunk of its
  upload, i.e. download + compute + sending the update: everything the vehicle does for the task.
* a client's end-to-end time: from receiving its task to its upload being acknowledged; the
  acknowledgement also waits until the server has parsed, validated, journaled and accumulated
  the update.
* overhead (c), the headline and the goal's "round time minus the slowest client's work": round
  time minus the slowest client's own work. What remains is the server's: task dispatch, its
  processing of the last update (parse, decode, validate, journal flushed to disk,
  accumulate), close detection, aggregation, commit and publishing the new model.
* overhead (a), strict: round time minus the slowest client's compute alone, so the model and
  update transfers count as overhead too (server-side that is the server serving them).
* overhead (b), lenient: round time minus the slowest client's end-to-end time. It credits even
  the per-update work the acknowledgement waits for to the clients: a lower bound.

On a machine with fewer cores than processes the clients and the server share cores, so wall
times stretch; (a) and (c) count a client's stretched compute and transfers as the client's,
which flatters the server. Each client's CPU time of its compute is recorded next to its wall time for that reason.

Server phases are the server's own figures, read from its telemetry registry rather than by
reaching into its objects, so that the benchmark measures the server as deployed and survives
refactors of its internals: ``fedvru_update_processing_seconds`` (per accepted update: decode,
validate, journal and accumulate, waits for the lock and the group commit included) and
``fedvru_round_close_seconds`` (per close: aggregate and commit). The histograms accumulate over
the whole federation, so a watcher thread snapshots their sums and counts at the end of the
warm-up and of the measured rounds, and the report covers the measured rounds only (see
``PhaseSnapshots``: it polls finely only during the last warm-up round, and the clients hold the
trailing round's task until the last snapshot is taken, which that round's timing does not feed).

    python benchmarks/round_overhead.py [--clients 10] [--rounds 10] [--warmup 2]
        [--encodings raw,fp16,int8,topk] [--out DIR] [--quick]
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import platform
import queue
import random
import shlex
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from multiprocessing.context import SpawnProcess
from multiprocessing.queues import Queue
from multiprocessing.synchronize import Event as EventType
from pathlib import Path
from typing import Any, get_args

import grpc
import numpy as np
import torch
from prometheus_client import CollectorRegistry

from fedvru.client.agent import GlobalModel, decode_model_payload
from fedvru.client.connection import Backoff, FederationConnection
from fedvru.common.codec import ENCODING_BY_NAME, encode_state
from fedvru.common.models import build_model
from fedvru.proto import federation_pb2, tensor_pb2
from fedvru.server.app import RunningServer, start_server
from fedvru.server.config import EncodingName, ServerConfig
from fedvru.server.store import PHASE_DONE, StateStore

ENCODINGS: tuple[str, ...] = get_args(EncodingName)
MODEL = "lstm-ed"
FULL_HPARAMS = {"embedding_dim": 256, "hidden_dim": 256}  # 1,053,954 parameters
QUICK_HPARAMS: dict[str, int] = {}  # the registry defaults: 50,402 parameters
EXAMPLES_PER_CLIENT = 100
DELTA_STD = 1e-3
LONG_POLL_S = 20.0
RPC_TIMEOUT_S = 120.0
CHUNK_BYTES = 1 << 20
ROUND_TIMEOUT_S = 3600.0
ENCODING_TIMEOUT_S = 900.0
WORKER_EXIT_TIMEOUT_S = 30.0
UPDATE_METRIC = "fedvru_update_processing_seconds"
CLOSE_METRIC = "fedvru_round_close_seconds"
COARSE_POLL_S = 0.05
FINE_POLL_S = 0.001
DEFINITIONS = {
    "overhead_c": "round - slowest client's own work  [the server's own overhead: the goal]",
    "overhead_a": "round - slowest client's compute  [strict: transfers count as overhead too]",
    "overhead_b": "round - slowest client's end_to_end  [lenient: the ack wait counts as the client's]",
    "round": "open of round r -> open of round r+1 as the server records them (fit + close)",
    "fit": "history() duration_s: open until the driver decides to close",
    "close": "round - fit: aggregate, commit and reload the new model",
    "compute": "a client's decode + delta + encode/serialize, wall time (compute_cpu: its thread's CPU time)",
    "own_work": "a client's task received -> its last upload chunk taken by gRPC: download + compute + upload send",
    "end_to_end": "a client's task received -> upload acknowledged",
    "last_dispatch": "open -> the last client received its task",
    "last_ack_to_close": "the last acknowledgement reached its client -> the driver closed (< 0: closed first)",
    "clients_cpu": "CPU time of the client processes from task receipt to ack, summed over the round's clients",
    "server_cpu": "CPU time of the server process over the whole federation, divided by its rounds",
    "update_processing": "server telemetry fedvru_update_processing_seconds over the measured rounds: "
    "decode + validate + journal + accumulate per accepted update (mean, count)",
    "round_close": "server telemetry fedvru_round_close_seconds over the measured rounds: aggregate + commit per close (mean, count)",
}
HEADER_DEFINITIONS = ("overhead_c", "overhead_a", "overhead_b", "round", "compute", "own_work", "end_to_end")
GOAL_OVERHEAD_MS = 100.0
GOAL_INT8_RATIO = 0.26
DEFAULT_OUT = Path(__file__).resolve().parent / "results"
RESULT_FILE = "round_overhead.json"


@dataclass(frozen=True)
class Plan:
    clients: int
    rounds: int
    warmup: int
    hparams: dict[str, int]
    encodings: tuple[str, ...]

    @property
    def total_rounds(self) -> int:
        """Warm-up, measured, and one trailing round whose opening ends the last measured round."""
        return self.warmup + self.rounds + 1

    @property
    def measured(self) -> range:
        return range(self.warmup + 1, self.warmup + self.rounds + 1)


# --- the client processes --------------------------------------------------------------------


@dataclass(frozen=True)
class ClientJob:
    address: str
    index: int
    seed: int
    hold_round: int  # its task waits for the pool's release before any work (see PhaseSnapshots)


@dataclass(frozen=True)
class TaskTiming:
    """One client's fit task; wall-clock timestamps so that they compare with the server's."""

    round: int
    received_unix: float
    downloaded_unix: float
    encoded_unix: float
    sent_unix: float  # gRPC took the last upload chunk
    acked_unix: float
    compute_cpu_s: float  # this thread's CPU time during the compute
    task_cpu_s: float  # the whole process's CPU time (gRPC threads included) from receipt to ack
    update_bytes: int

    @property
    def compute_s(self) -> float:
        return self.encoded_unix - self.downloaded_unix

    @property
    def own_work_s(self) -> float:
        return self.sent_unix - self.received_unix

    @property
    def end_to_end_s(self) -> float:
        return self.acked_unix - self.received_unix


def noise_update(task: federation_pb2.Task, model: GlobalModel, generator: torch.Generator) -> bytes:
    """A serialized DELTA update of seeded Gaussian noise in the model's shapes.

    Noise instead of training keeps client work minimal while the values still spread like a
    real delta, so int8 ranges and top-k selections are not degenerate.
    """
    delta = {
        name: torch.randn(tensor.shape, generator=generator, dtype=tensor.dtype).mul_(DELTA_STD)
        for name, tensor in model.state.items()
    }
    settings = task.config
    return tensor_pb2.ModelUpdate(
        round=task.round,
        task_id=task.task_id,
        base_model_version=task.model_version,
        kind=tensor_pb2.UPDATE_KIND_DELTA,
        tensors=encode_state(delta, settings.update_encoding, topk_fraction=settings.topk_fraction),
        num_examples=EXAMPLES_PER_CLIENT,
    ).SerializeToString()


def run_client(job: ClientJob, release: EventType) -> list[TaskTiming]:
    """A vehicle that does everything of a fit task except training, until the federation ends."""
    connection = FederationConnection(
        job.address,
        rpc_timeout_s=RPC_TIMEOUT_S,
        backoff=Backoff(0.1, 1.0, random.Random(job.seed)),
        stop=threading.Event(),
        chunk_bytes=CHUNK_BYTES,
    )
    try:
        client_id = connection.register(
            federation_pb2.RegisterRequest(
                client_id=f"bench-{job.index:03d}",
                num_train_examples=EXAMPLES_PER_CLIENT,
                domain="benchmark",
                supported_encodings=list(ENCODING_BY_NAME.values()),
            )
        ).client_id
        generator = torch.Generator().manual_seed(job.seed)
        model: GlobalModel | None = None
        timings: list[TaskTiming] = []
        while True:
            response = connection.pull_task(client_id, LONG_POLL_S)
            if response.federation_finished:
                return timings
            if not response.HasField("task"):
                time.sleep(response.retry_after_ms / 1000.0)
                continue
            task = response.task
            if task.round == job.hold_round and not release.wait(ENCODING_TIMEOUT_S):
                raise RuntimeError(f"round {task.round} was never released")
            received_unix, task_cpu_start = time.time(), time.process_time()
            if model is None or model.version != task.model_version:
                payload = connection.download_model(client_id, task.model_version)
                downloaded_unix, cpu_start = time.time(), time.thread_time()
                model = decode_model_payload(payload, task.model_version, task.model_sha256)
            else:
                downloaded_unix, cpu_start = received_unix, time.thread_time()
            update = noise_update(task, model, generator)
            compute_cpu_s = time.thread_time() - cpu_start
            encoded_unix = time.time()
            sent_unix: list[float] = []  # the last attempt's, should the upload be retried
            connection.upload_update(client_id, task.task_id, update, on_sent=lambda: sent_unix.append(time.time()))
            timings.append(
                TaskTiming(
                    task.round, received_unix, downloaded_unix, encoded_unix, sent_unix[-1], time.time(), compute_cpu_s,
                    time.process_time() - task_cpu_start, len(update),
                )
            )
    finally:
        connection.close()


def client_process(jobs: Queue[ClientJob | None], reports: Queue[dict[str, Any]], release: EventType) -> None:
    """Serve one job per encoding; plain dicts go back so that nothing depends on pickled classes."""
    torch.set_num_threads(1)
    for job in iter(jobs.get, None):
        try:
            reports.put({"client": job.index, "tasks": [asdict(t) for t in run_client(job, release)]})
        except Exception as error:  # noqa: BLE001 - any failure must reach the parent, which would wait otherwise
            reports.put({"client": job.index, "error": f"{type(error).__name__}: {error}"})


class ClientPool:
    """N long-lived client processes, reused for every encoding so that start-up is paid once."""

    def __init__(self, clients: int) -> None:
        context = multiprocessing.get_context("spawn")
        self._reports: Queue[dict[str, Any]] = context.Queue()
        self._release: EventType = context.Event()
        self._jobs: list[Queue[ClientJob | None]] = [context.Queue() for _ in range(clients)]
        self._processes: list[SpawnProcess] = [
            context.Process(
                target=client_process, args=(jobs, self._reports, self._release), name=f"bench-client-{index}", daemon=True
            )
            for index, jobs in enumerate(self._jobs)
        ]
        for process in self._processes:
            process.start()

    def run(self, address: str, seed: int, hold_round: int) -> list[TaskTiming]:
        """Let every client take part in the federation at ``address`` until it finishes, holding
        its task of ``hold_round`` until ``release_held``."""
        self._release.clear()  # set by the previous federation; nothing can release this one yet
        for index, jobs in enumerate(self._jobs):
            jobs.put(ClientJob(address, index, seed * 1000 + index, hold_round))
        timings: list[TaskTiming] = []
        for _ in self._jobs:
            try:
                report = self._reports.get(timeout=ENCODING_TIMEOUT_S)
            except queue.Empty:
                raise RuntimeError(f"clients did not finish within {ENCODING_TIMEOUT_S:.0f} s") from None
            if "error" in report:
                raise RuntimeError(f"client {report['client']} failed: {report['error']}")
            timings.extend(TaskTiming(**task) for task in report["tasks"])
        return timings

    def release_held(self) -> None:
        self._release.set()

    def close(self) -> None:
        """Ask every client process to exit; terminate those still running after a shared deadline
        (after a failure, the others may be stuck retrying against a stopped server)."""
        for jobs in self._jobs:
            jobs.put(None)
        deadline = time.monotonic() + WORKER_EXIT_TIMEOUT_S
        for process in self._processes:
            process.join(max(0.0, deadline - time.monotonic()))
            if process.is_alive():
                process.terminate()
                process.join()


@contextmanager
def client_pool(clients: int) -> Iterator[ClientPool]:
    pool = ClientPool(clients)
    try:
        yield pool
    finally:
        pool.close()


# --- the server and its phases ---------------------------------------------------------------


@dataclass(frozen=True)
class PhaseTotals:
    """Sums and counts of the server's two phase histograms at one moment; differences of two
    snapshots cover exactly the rounds between them."""

    update_sum_s: float  # fedvru_update_processing_seconds
    update_count: int
    close_sum_s: float  # fedvru_round_close_seconds
    close_count: int

    def __sub__(self, earlier: PhaseTotals) -> PhaseTotals:
        return PhaseTotals(
            self.update_sum_s - earlier.update_sum_s,
            self.update_count - earlier.update_count,
            self.close_sum_s - earlier.close_sum_s,
            self.close_count - earlier.close_count,
        )


def _sample(registry: CollectorRegistry, name: str) -> float:
    value = registry.get_sample_value(name)
    if value is None:
        raise RuntimeError(f"the server no longer exports {name}")
    return value


class SnapshotError(RuntimeError):
    """A phase snapshot could not be taken at its boundary; the figures would be wrong."""


class PhaseSnapshots:
    """The phase histograms' sums and counts at the end of the warm-up and of the measured rounds,
    taken by a watcher thread in the server's process.

    There is no public hook at a round's close, so the thread polls the registry. A snapshot at
    the end of round b must see all updates and closes of rounds <= b and none of round b + 1,
    and every snapshot is checked for exactly that, so a miss is an error, never a shifted figure.
    At the end of the warm-up the window is the close of round b plus the next round's dispatch,
    download, client compute and upload: the updates are polled finely during round b (a warm-up
    round, whose timing does not count) and snapshot as soon as the last one is counted, the
    closes right after. At the end of the measured rounds the clients hold the trailing
    (unmeasured) round until ``release`` is called, so that snapshot cannot race at all and the
    measured rounds are never polled finely.
    """

    def __init__(self, server: RunningServer, plan: Plan, release: Callable[[], None]) -> None:
        self._service = server.service
        self._registry = server.telemetry.registry
        self._plan = plan
        self._release = release
        self._stop = threading.Event()
        self._snapshots: list[PhaseTotals] = []
        self._error: str | None = None
        self._thread = threading.Thread(target=self._watch, name="bench-phase-snapshots", daemon=True)

    def __enter__(self) -> PhaseSnapshots:
        self._thread.start()
        return self

    def __exit__(self, *exc_info: object) -> None:
        self._stop.set()
        self._thread.join()

    def _await(self, metric: str, expected: int, poll_s: float) -> tuple[float, int]:
        """Poll until ``metric`` counts ``expected`` observations; then its sum and count, checked
        not to have moved past ``expected`` while they were read."""
        while (count := int(_sample(self._registry, f"{metric}_count"))) < expected:
            if self._stop.wait(poll_s):
                raise SnapshotError(f"the federation ended before {metric} counted {expected}")
        total = _sample(self._registry, f"{metric}_sum")
        recount = int(_sample(self._registry, f"{metric}_count"))
        if count != expected or recount != expected:
            raise SnapshotError(f"the snapshot came too late: {metric} counted {max(count, recount)}, expected {expected}")
        return total, count

    def _snapshot(self, boundary: int, poll_s: float) -> PhaseTotals:
        update_sum, update_count = self._await(UPDATE_METRIC, self._plan.clients * boundary, poll_s)
        close_sum, close_count = self._await(CLOSE_METRIC, boundary, poll_s)
        return PhaseTotals(update_sum, update_count, close_sum, close_count)

    def _watch(self) -> None:
        warmup = self._plan.warmup
        try:
            while self._service.completed_rounds < warmup - 1:  # until the last warm-up round opened
                if self._stop.wait(COARSE_POLL_S):
                    raise SnapshotError("the federation ended during the warm-up")
            self._snapshots.append(self._snapshot(warmup, FINE_POLL_S))
            self._snapshots.append(self._snapshot(warmup + self._plan.rounds, COARSE_POLL_S))
        except SnapshotError as error:
            self._error = str(error)
        finally:
            self._release()

    def measured(self) -> PhaseTotals:
        """The figures of the measured rounds alone; call once the watcher stopped."""
        if self._error is not None:
            raise RuntimeError(f"phase telemetry: {self._error}")
        warmed_up, measured_end = self._snapshots
        return measured_end - warmed_up


def server_config(plan: Plan, encoding: str, state_dir: Path) -> ServerConfig:
    return ServerConfig(
        listen_address="127.0.0.1:0",
        metrics_port=0,
        insecure=True,  # loopback only: plaintext and no vehicle authentication, as FederationConnection speaks
        state_dir=state_dir,
        num_rounds=plan.total_rounds,
        model=MODEL,
        model_hparams_json=json.dumps(plan.hparams, sort_keys=True),
        update_encoding=encoding,  # validated against ENCODINGS by parse_plan
        min_available_clients=plan.clients,
        fraction_fit=1.0,
        min_fit_clients=plan.clients,
        min_fit_results=plan.clients,
        round_timeout_s=ROUND_TIMEOUT_S,
        eval_every=0,
    )


@dataclass(frozen=True)
class ServerRun:
    history: list[dict[str, Any]]
    opened_unix: list[float]  # round r opened at opened_unix[r - 1]
    phases: PhaseTotals  # the server's own phase figures over the measured rounds only
    timings: list[TaskTiming]
    server_cpu_s: float  # this process's CPU time while the federation ran
    topk_fraction: float


def run_encoding(plan: Plan, encoding: str, pool: ClientPool) -> ServerRun:
    """One fresh server for ``encoding``, its federation run to the end by the client pool."""
    with tempfile.TemporaryDirectory(prefix="fedvru-round-overhead-") as folder:
        config = server_config(plan, encoding, Path(folder) / "state")
        server = start_server(config)
        try:
            with PhaseSnapshots(server, plan, pool.release_held) as snapshots:
                cpu_start = time.process_time()
                timings = pool.run(
                    f"127.0.0.1:{server.port}", seed=ENCODINGS.index(encoding), hold_round=plan.total_rounds
                )
                if not server.wait_finished(ENCODING_TIMEOUT_S):
                    raise RuntimeError(f"the {encoding} federation did not finish")
                server_cpu_s = time.process_time() - cpu_start
            phases = snapshots.measured()
            history = server.service.history()
        finally:
            server.stop(0)
        store = StateStore(config.state_dir)
        try:
            opened = [record.started_unix for record in store.rounds() if record.phase == PHASE_DONE]
        finally:
            store.close()
    return ServerRun(history, opened, phases, timings, server_cpu_s, config.topk_fraction)


# --- analysis --------------------------------------------------------------------------------


@dataclass(frozen=True)
class RoundMeasurement:
    round: int
    round_s: float
    fit_s: float
    close_s: float
    compute_max_s: float
    compute_cpu_max_s: float
    clients_cpu_s: float  # summed over the round's clients, receipt to ack
    own_work_max_s: float
    end_to_end_max_s: float
    overhead_c_s: float
    overhead_a_s: float
    overhead_b_s: float
    last_dispatch_s: float  # open -> the last client received its task
    last_ack_to_close_s: float  # the last acknowledgement -> the driver closed the round
    bytes_up: int
    bytes_down: int


def measure_rounds(plan: Plan, run: ServerRun) -> list[RoundMeasurement]:
    if [entry["round"] for entry in run.history] != list(range(1, plan.total_rounds + 1)):
        raise RuntimeError(f"unexpected rounds in history: {[entry['round'] for entry in run.history]}")
    measurements = []
    for r in plan.measured:
        entry = run.history[r - 1]
        tasks = [t for t in run.timings if t.round == r]
        if entry["completed"] != plan.clients or len(tasks) != plan.clients or entry["failed_attempts"]:
            raise RuntimeError(f"round {r} did not complete cleanly: {entry}, {len(tasks)} client reports")
        opened = run.opened_unix[r - 1]
        round_s = run.opened_unix[r] - opened
        fit_s = float(entry["duration_s"])
        compute_max_s = max(t.compute_s for t in tasks)
        own_work_max_s = max(t.own_work_s for t in tasks)
        end_to_end_max_s = max(t.end_to_end_s for t in tasks)
        measurements.append(
            RoundMeasurement(
                round=r,
                round_s=round_s,
                fit_s=fit_s,
                close_s=round_s - fit_s,
                compute_max_s=compute_max_s,
                compute_cpu_max_s=max(t.compute_cpu_s for t in tasks),
                clients_cpu_s=sum(t.task_cpu_s for t in tasks),
                own_work_max_s=own_work_max_s,
                end_to_end_max_s=end_to_end_max_s,
                overhead_c_s=round_s - own_work_max_s,
                overhead_a_s=round_s - compute_max_s,
                overhead_b_s=round_s - end_to_end_max_s,
                last_dispatch_s=max(t.received_unix for t in tasks) - opened,
                last_ack_to_close_s=opened + fit_s - max(t.acked_unix for t in tasks),
                bytes_up=int(entry["bytes_up"]),
                bytes_down=int(entry["bytes_down"]),
            )
        )
    return measurements


def _ms(values: Sequence[float]) -> dict[str, float]:
    return {"median": 1000 * float(np.median(values)), "p90": 1000 * float(np.percentile(values, 90))}


def _mean_ms(sum_s: float, count: int) -> dict[str, float]:
    """Mean of a histogram over the measured rounds; count >= 1, as the snapshots checked."""
    return {"mean_ms": 1000 * sum_s / count, "count": count}


def summarize(plan: Plan, encoding: str, params: int, run: ServerRun) -> dict[str, Any]:
    rounds = measure_rounds(plan, run)

    def median(name: str) -> float:
        return float(np.median([getattr(m, name) for m in rounds]))

    return {
        "encoding": encoding,
        "params": params,
        "topk_fraction": run.topk_fraction if encoding == "topk" else None,
        "rounds_measured": len(rounds),
        "overhead_c_ms": _ms([m.overhead_c_s for m in rounds]),
        "overhead_a_ms": _ms([m.overhead_a_s for m in rounds]),
        "overhead_b_ms": _ms([m.overhead_b_s for m in rounds]),
        "round_ms": _ms([m.round_s for m in rounds]),
        "fit_ms": _ms([m.fit_s for m in rounds]),
        "close_ms": _ms([m.close_s for m in rounds]),
        "compute_max_ms": _ms([m.compute_max_s for m in rounds]),
        "compute_cpu_max_ms": _ms([m.compute_cpu_max_s for m in rounds]),
        "clients_cpu_ms_per_round": _ms([m.clients_cpu_s for m in rounds]),
        "server_cpu_ms_per_round_mean": 1000 * run.server_cpu_s / plan.total_rounds,
        "own_work_max_ms": _ms([m.own_work_max_s for m in rounds]),
        "end_to_end_max_ms": _ms([m.end_to_end_max_s for m in rounds]),
        "last_dispatch_ms": _ms([m.last_dispatch_s for m in rounds]),
        "last_ack_to_close_ms": _ms([m.last_ack_to_close_s for m in rounds]),
        "bytes_up_per_round": median("bytes_up"),
        "bytes_down_per_round": median("bytes_down"),
        "update_processing": _mean_ms(run.phases.update_sum_s, run.phases.update_count),
        "round_close": _mean_ms(run.phases.close_sum_s, run.phases.close_count),
        "rounds": [asdict(m) for m in rounds],
    }


def add_ratios(results: list[dict[str, Any]]) -> None:
    raw = next((r["bytes_up_per_round"] for r in results if r["encoding"] == "raw"), None)
    for result in results:
        result["bytes_up_ratio_to_raw"] = None if raw is None else result["bytes_up_per_round"] / raw


def goals(results: list[dict[str, Any]]) -> dict[str, Any]:
    by_encoding = {r["encoding"]: r for r in results}
    int8_ratio = by_encoding["int8"]["bytes_up_ratio_to_raw"] if "int8" in by_encoding else None
    return {
        "overhead_c_median_below_ms": GOAL_OVERHEAD_MS,
        "overhead_met": {r["encoding"]: r["overhead_c_ms"]["median"] < GOAL_OVERHEAD_MS for r in results},
        "strict_overhead_a_met": {r["encoding"]: r["overhead_a_ms"]["median"] < GOAL_OVERHEAD_MS for r in results},
        "int8_ratio_at_most": GOAL_INT8_RATIO,
        "int8_ratio": int8_ratio,
        "int8_ratio_met": None if int8_ratio is None else int8_ratio <= GOAL_INT8_RATIO,
    }


# --- report ----------------------------------------------------------------------------------


def _table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    widths = [max(len(cell) for cell in column) for column in zip(header, *rows, strict=True)]
    return "\n".join("  ".join(cell.rjust(width) for cell, width in zip(line, widths, strict=True)) for line in (header, *rows))


def print_report(plan: Plan, results: list[dict[str, Any]], goal: dict[str, Any], out_file: Path) -> None:
    def pair(value: dict[str, float]) -> str:
        return f"{value['median']:.1f} / {value['p90']:.1f}"

    print(
        f"{plan.clients} clients, {MODEL} {json.dumps(plan.hparams)} = {results[0]['params']:,} parameters, "
        f"{plan.rounds} measured rounds after {plan.warmup} warm-up; median / p90 over rounds"
    )
    for name in HEADER_DEFINITIONS:
        print(f"  {name:<10} = {DEFINITIONS[name]}")
    print()
    print(
        _table(
            ("encoding", "params", "overhead(c) ms", "overhead(a) ms", "overhead(b) ms", "round ms", "fit ms",
             "close ms", "slowest compute ms", "slowest own work ms", "bytes up/round", "bytes down/round", "up/raw"),
            [
                (
                    r["encoding"], f"{r['params']:,}", pair(r["overhead_c_ms"]), pair(r["overhead_a_ms"]),
                    pair(r["overhead_b_ms"]), f"{r['round_ms']['median']:.1f}", f"{r['fit_ms']['median']:.1f}",
                    f"{r['close_ms']['median']:.1f}", f"{r['compute_max_ms']['median']:.1f}",
                    f"{r['own_work_max_ms']['median']:.1f}", f"{r['bytes_up_per_round']:,.0f}",
                    f"{r['bytes_down_per_round']:,.0f}",
                    "-" if r["bytes_up_ratio_to_raw"] is None else f"{100 * r['bytes_up_ratio_to_raw']:.2f} %",
                )
                for r in results
            ],
        )
    )
    print(
        "\nCPU ms per round (server: mean over the run; clients: median of the sum over clients) and the server's"
        "\nown phase telemetry over the measured rounds (wall ms, mean x count)"
    )
    print(
        _table(
            ("encoding", "server cpu", "clients cpu", "update processing", "round close"),
            [
                (
                    r["encoding"], f"{r['server_cpu_ms_per_round_mean']:.0f}", f"{r['clients_cpu_ms_per_round']['median']:.0f}",
                    *(f"{r[name]['mean_ms']:.1f} x {r[name]['count']}" for name in ("update_processing", "round_close")),
                )
                for r in results
            ],
        )
    )
    met = ", ".join(f"{name} {'yes' if ok else 'NO'}" for name, ok in goal["overhead_met"].items())
    print(f"\ngoal overhead (c) < {GOAL_OVERHEAD_MS:.0f} ms: {met}")
    if goal["int8_ratio"] is not None:
        print(
            f"goal int8 <= {100 * GOAL_INT8_RATIO:.0f} % of raw bytes: {100 * goal['int8_ratio']:.2f} % "
            f"({'yes' if goal['int8_ratio_met'] else 'NO'})"
        )
    print(f"wrote {out_file}")


def machine_info() -> dict[str, Any]:
    return {
        "cpu_count": os.cpu_count(),
        "platform": platform.platform(),
        "machine": platform.machine(),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "grpc": grpc.__version__,
        "torch_threads_per_process": torch.get_num_threads(),
        "load_average_at_start": list(os.getloadavg()),
        "state_dir_parent": tempfile.gettempdir(),
    }


def parse_plan(argv: Sequence[str] | None) -> tuple[Plan, Path]:
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--clients", type=int, default=10, help="client processes, all selected every round (default: 10)")
    parser.add_argument("--rounds", type=int, default=10, help="measured rounds per encoding (default: 10)")
    parser.add_argument("--warmup", type=int, default=2, help="unmeasured rounds first (default: 2)")
    parser.add_argument("--encodings", default=",".join(ENCODINGS), help=f"comma-separated subset of {','.join(ENCODINGS)}")
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT, help=f"folder for {RESULT_FILE} (default: benchmarks/results)")
    parser.add_argument(
        "--quick", action="store_true", help="smoke test: 3 clients, 2 rounds after 1 warm-up, the 50k-parameter default model"
    )
    args = parser.parse_args(argv)
    encodings = tuple(name for name in args.encodings.split(",") if name)
    unknown = sorted(set(encodings) - set(ENCODINGS))
    if unknown or not encodings:
        parser.error(f"--encodings must name some of {', '.join(ENCODINGS)}, got {args.encodings!r}")
    if args.quick:
        return Plan(clients=3, rounds=2, warmup=1, hparams=QUICK_HPARAMS, encodings=encodings), args.out
    if args.clients < 1 or args.rounds < 1 or args.warmup < 0:
        parser.error("--clients and --rounds must be >= 1, --warmup >= 0")
    return Plan(args.clients, args.rounds, args.warmup, FULL_HPARAMS, encodings), args.out


def main(argv: Sequence[str] | None = None) -> int:
    plan, out_dir = parse_plan(argv)
    torch.set_num_threads(1)  # the server's codec and aggregation; more threads oversubscribe the cores
    params = sum(p.numel() for p in build_model(MODEL, plan.hparams).parameters())
    machine = machine_info()
    started = time.perf_counter()
    results = []
    with client_pool(plan.clients) as pool:
        for encoding in plan.encodings:
            run = run_encoding(plan, encoding, pool)
            results.append(summarize(plan, encoding, params, run))
    add_ratios(results)
    goal = goals(results)
    summary = {
        "benchmark": "round_overhead",
        "command": shlex.join([sys.executable, *sys.argv]),
        "definitions": DEFINITIONS,
        "config": {
            "clients": plan.clients,
            "rounds": plan.rounds,
            "warmup": plan.warmup,
            "model": MODEL,
            "hparams": plan.hparams,
            "params": params,
            "delta_std": DELTA_STD,
            "examples_per_client": EXAMPLES_PER_CLIENT,
        },
        "machine": machine,
        "wall_s": time.perf_counter() - started,
        "goals": goal,
        "results": results,
    }
    out_dir.mkdir(parents=True, exist_ok=True)
    out_file = out_dir / RESULT_FILE
    out_file.write_text(json.dumps(summary, indent=2) + "\n")
    print_report(plan, results, goal, out_file)
    return 0


if __name__ == "__main__":
    sys.exit(main())
