"""Round time and server CPU per federated round, the server's own phase timings beside them,
and update bytes per round, for each update encoding.

Why: the aggregation server must never be what makes a round slow, and the lossy encodings
must actually shrink what vehicles send. With no local training, a round is the federation
machinery alone: the server's work, the transfers and the vehicles' encoding.

Setup. The server runs in a process of its own (``start_server`` on 127.0.0.1, torch on one
thread), so that its CPU time is its own. N client processes (one torch thread each) speak the
real protocol through ``FederationConnection``: register, long-poll for a task, download and
decode the global model as a vehicle does (``decode_model_payload``, which checks its SHA-256; a
version already held is not downloaded again, though every round brings a new one), draw a
seeded Gaussian delta of the model's shapes instead of training, encode it with the round's
encoding, upload it and wait for the acknowledgement. Every round takes all N clients
(min_available = min_fit = min_fit_results = N, fraction_fit 1, no evaluation, a deadline far out
of reach). Each encoding gets a fresh server; its first ``--warmup`` rounds are not measured, and
one unmeasured round runs last so that every measured round has a successor. All processes are
spawned once and serve every encoding.

Definitions, per measured round r:

* round: from the opening of round r to the opening of round r+1, both as the server's store
  records them (``started_unix``): what the fleet waits per round, the next opening included.
* server CPU: utime + stime of the server process (all its threads) from the dispatch of round
  r's tasks to the dispatch of round r+1's, one full cycle. The process samples its own CPU time
  as each dispatch wakes the service's condition; a sample taken after the round's first result
  would move CPU between rounds and is an error instead.
* clients CPU: each client process's CPU time (its gRPC threads included) from receiving its task
  to the acknowledgement of its upload, summed over the round's clients.
* phases: the server's own marks from ``history()``, seconds since round r opened (see
  ``PHASE_DEFINITIONS``); round minus publish is the bookkeeping after publishing and the next opening.
* bytes up / down: ``history()``'s bytes_up / bytes_down of round r.

On a machine with fewer cores than processes the server and the clients share cores: wall times
stretch with the load, CPU times much less, so read the round with the CPU times beside it.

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
from multiprocessing.queues import Queue
from pathlib import Path
from typing import TYPE_CHECKING, Any, get_args

import grpc
import numpy as np
import torch

from fedvru.common.codec import ENCODING_BY_NAME, encode_state
from fedvru.common.models.registry import build_model
from fedvru.proto import federation_pb2, tensor_pb2
from fedvru.server.config import EncodingName, ServerConfig
from fedvru.server.service import PHASE_MARKS, FederationService
from fedvru.server.store import PHASE_DONE

if TYPE_CHECKING:
    from fedvru.client.agent import GlobalModel

# Every spawned process imports this script again: what only the server or only a client runs
# (the client stack pulls in the perception pipeline) is imported by that role's function.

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
LINGER_POLL_S = 0.05
STOP_GRACE_S = 5.0  # lets the last "federation finished" answers reach their clients
DEFINITIONS = {
    "round": "open of round r -> open of round r+1 as the server's store records them",
    "server_cpu": "server process utime + stime, dispatch of round r -> dispatch of round r+1",
    "clients_cpu": "client processes' CPU time from task receipt to ack, summed over the round's clients",
    "bytes_up": "history() bytes_up: the round's accepted updates as uploaded",
    "bytes_down": "history() bytes_down: the round's model downloads",
}
PHASE_DEFINITIONS = {  # history() phases, in PHASE_MARKS order
    "dispatch": "tasks published",
    "first_result": "first update accepted: parsed, decoded, validated, journaled and accumulated",
    "last_result": "last update accepted",
    "close": "close decided",
    "aggregate": "new model computed",
    "commit": "new model durable",
    "publish": "new model served",
}
GOAL_INT8_RATIO = 0.26
DEFAULT_OUT = Path(__file__).resolve().parent / "results"
RESULT_FILE = "round_overhead.json"

Report = dict[str, Any]  # what a worker process sends back: plain values, no pickled classes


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

    @property
    def bounds(self) -> range:
        """The rounds whose openings bound the measured rounds: each measured one and the trailing one."""
        return range(self.warmup + 1, self.total_rounds + 1)


# --- the client processes --------------------------------------------------------------------


@dataclass(frozen=True)
class ClientJob:
    address: str
    index: int
    seed: int


@dataclass(frozen=True)
class ClientTask:
    round: int
    cpu_s: float  # the whole process's CPU time (gRPC threads included) from receipt to ack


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
        tensors=encode_state(delta, settings.update_encoding, topk_fraction=settings.topk_fraction,
                             topk_dense_max_values=settings.topk_dense_max_values),
        num_examples=EXAMPLES_PER_CLIENT,
        local_steps=1,
    ).SerializeToString()


def run_client(job: ClientJob) -> list[ClientTask]:
    """A vehicle that does everything of a fit task except training, until the federation ends."""
    from fedvru.client.agent import decode_model_payload
    from fedvru.client.connection import Backoff, FederationConnection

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
        tasks: list[ClientTask] = []
        while True:
            response = connection.pull_task(client_id, LONG_POLL_S)
            if response.federation_finished:
                return tasks
            if not response.HasField("task"):
                time.sleep(response.retry_after_ms / 1000.0)
                continue
            task = response.task
            cpu_start = time.process_time()
            if model is None or model.version != task.model_version:
                payload = task.model_payload or connection.download_model(client_id, task.model_version)
                model = decode_model_payload(payload, task.model_version, task.model_sha256)
            connection.upload_update(client_id, task.task_id, noise_update(task, model, generator))
            tasks.append(ClientTask(task.round, time.process_time() - cpu_start))
    finally:
        connection.close()


def client_work(job: ClientJob, report: Callable[[Report], None]) -> None:
    report({"tasks": [asdict(task) for task in run_client(job)]})


# --- the server process ----------------------------------------------------------------------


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
class ServerJob:
    plan: Plan
    encoding: str
    state_dir: Path


def cpu_at_dispatch(service: FederationService, round_number: int) -> float:
    """This process's CPU time (utime + stime, every thread) as round ``round_number``'s tasks go out.

    The driver notifies the service's condition when it dispatches (and at every accepted
    update), so the sample follows the dispatch within moments; after the round's first result
    it would be late.
    """

    def opened() -> bool:
        phase = service.open
        return service.completed_rounds >= round_number or (phase is not None and phase.record.round >= round_number)

    with service.lock:
        if not service.lock.wait_for(opened, ENCODING_TIMEOUT_S):
            raise RuntimeError(f"round {round_number} did not open within {ENCODING_TIMEOUT_S:.0f} s")
        phase = service.open
        if phase is None or phase.record.round != round_number or phase.done:
            raise RuntimeError(f"the CPU sample at the opening of round {round_number} came too late")
        return time.process_time()


def server_work(job: ServerJob, report: Callable[[Report], None]) -> None:
    """One fresh server for the job's encoding, in this process, until its federation finished and
    every client heard so; reports its port first, its history and CPU samples last."""
    from fedvru.server.app import start_server

    config = server_config(job.plan, job.encoding, job.state_dir)
    server = start_server(config)
    try:
        report({"port": server.port})
        cpu_s = [cpu_at_dispatch(server.service, r) for r in job.plan.bounds]
        if not server.wait_finished(ENCODING_TIMEOUT_S):
            raise RuntimeError(f"the {job.encoding} federation did not finish")
        linger_until = time.monotonic() + config.max_long_poll_s + STOP_GRACE_S
        while not server.service.all_connected_told_finished() and time.monotonic() < linger_until:
            time.sleep(LINGER_POLL_S)
        history = server.service.history()
        opened = [record.started_unix for record in server.service.store.rounds() if record.phase == PHASE_DONE]
    finally:
        server.stop(STOP_GRACE_S)
    report({"history": history, "opened_unix": opened, "cpu_at_dispatch_s": cpu_s, "topk_fraction": config.topk_fraction})


# --- the worker processes --------------------------------------------------------------------


Work = Callable[[Any, Callable[[Report], None]], None]


def worker_process(work: Work, jobs: Queue[Any], reports: Queue[Report]) -> None:
    """Serve one job per encoding, every report tagged with this process's name."""
    torch.set_num_threads(1)
    name = multiprocessing.current_process().name

    def report(values: Report) -> None:
        reports.put({"worker": name, **values})

    for job in iter(jobs.get, None):
        try:
            work(job, report)
        except Exception as error:  # noqa: BLE001 - any failure must reach the parent, which would wait otherwise
            report({"error": f"{type(error).__name__}: {error}"})


@dataclass(frozen=True)
class FederationRun:
    history: list[dict[str, Any]]
    opened_unix: list[float]  # round r opened at opened_unix[r - 1]
    cpu_at_dispatch_s: list[float]  # the server's CPU time at the dispatch of each round of Plan.bounds
    tasks: list[ClientTask]
    topk_fraction: float


class Workers:
    """The server process and N client processes, spawned once and reused for every encoding so
    that start-up is paid once. All report on one queue, so that any one's failure surfaces at
    once rather than after the others' timeouts."""

    def __init__(self, clients: int) -> None:
        context = multiprocessing.get_context("spawn")
        self._reports: Queue[Report] = context.Queue()
        works: list[tuple[str, Work]] = [("bench-server", server_work)]
        works += [(f"bench-client-{index}", client_work) for index in range(clients)]
        self._jobs: list[Queue[Any]] = [context.Queue() for _ in works]
        self._processes = [
            context.Process(target=worker_process, args=(work, jobs, self._reports), name=name, daemon=True)
            for (name, work), jobs in zip(works, self._jobs, strict=True)
        ]
        for process in self._processes:
            process.start()

    def _report(self) -> Report:
        try:
            report = self._reports.get(timeout=ENCODING_TIMEOUT_S)
        except queue.Empty:
            dead = [process.name for process in self._processes if not process.is_alive()]
            raise RuntimeError(f"no report within {ENCODING_TIMEOUT_S:.0f} s; dead: {dead or 'none'}") from None
        if "error" in report:
            raise RuntimeError(f"{report['worker']} failed: {report['error']}")
        return report

    def run(self, plan: Plan, encoding: str) -> FederationRun:
        """One federation of ``encoding``: a fresh server, every client taking part until it finishes."""
        server_jobs, *client_jobs = self._jobs
        with tempfile.TemporaryDirectory(prefix="fedvru-round-overhead-") as folder:
            server_jobs.put(ServerJob(plan, encoding, Path(folder) / "state"))
            address = f"127.0.0.1:{self._report()['port']}"
            seed = ENCODINGS.index(encoding)
            for index, jobs in enumerate(client_jobs):
                jobs.put(ClientJob(address, index, seed * 1000 + index))
            reports = [self._report() for _ in self._jobs]
        server = next(report for report in reports if "history" in report)
        tasks = [ClientTask(**task) for report in reports for task in report.get("tasks", ())]
        return FederationRun(server["history"], server["opened_unix"], server["cpu_at_dispatch_s"], tasks, server["topk_fraction"])

    def close(self) -> None:
        """Ask every process to exit; terminate those still running after a shared deadline
        (after a failure, clients may be stuck retrying against a stopped server)."""
        for jobs in self._jobs:
            jobs.put(None)
        deadline = time.monotonic() + WORKER_EXIT_TIMEOUT_S
        for process in self._processes:
            process.join(max(0.0, deadline - time.monotonic()))
            if process.is_alive():
                process.terminate()
                process.join()


@contextmanager
def workers(clients: int) -> Iterator[Workers]:
    pool = Workers(clients)
    try:
        yield pool
    finally:
        pool.close()


# --- analysis --------------------------------------------------------------------------------


@dataclass(frozen=True)
class RoundMeasurement:
    round: int
    round_s: float
    server_cpu_s: float
    clients_cpu_s: float
    phases_s: dict[str, float]  # PHASE_MARKS -> seconds since the round opened
    bytes_up: int
    bytes_down: int


def measure_rounds(plan: Plan, run: FederationRun) -> list[RoundMeasurement]:
    if [entry["round"] for entry in run.history] != list(range(1, plan.total_rounds + 1)):
        raise RuntimeError(f"unexpected rounds in history: {[entry['round'] for entry in run.history]}")
    cpu_at = dict(zip(plan.bounds, run.cpu_at_dispatch_s, strict=True))
    measurements = []
    for r in plan.measured:
        entry = run.history[r - 1]
        tasks = [t for t in run.tasks if t.round == r]
        if entry["completed"] != plan.clients or len(tasks) != plan.clients or entry["failed_attempts"]:
            raise RuntimeError(f"round {r} did not complete cleanly: {entry}, {len(tasks)} client reports")
        phases = entry["phases"]
        if set(phases) != set(PHASE_MARKS):
            raise RuntimeError(f"round {r}: the server marked phases {sorted(phases)}, not {list(PHASE_MARKS)}")
        measurements.append(
            RoundMeasurement(
                round=r,
                round_s=run.opened_unix[r] - run.opened_unix[r - 1],
                server_cpu_s=cpu_at[r + 1] - cpu_at[r],
                clients_cpu_s=sum(t.cpu_s for t in tasks),
                phases_s={step: float(phases[step]) for step in PHASE_MARKS},
                bytes_up=int(entry["bytes_up"]),
                bytes_down=int(entry["bytes_down"]),
            )
        )
    return measurements


def _ms(values: Sequence[float]) -> dict[str, float]:
    return {"median": 1000 * float(np.median(values)), "p90": 1000 * float(np.percentile(values, 90))}


def summarize(plan: Plan, encoding: str, params: int, run: FederationRun) -> dict[str, Any]:
    rounds = measure_rounds(plan, run)
    return {
        "encoding": encoding,
        "params": params,
        "topk_fraction": run.topk_fraction if encoding == "topk" else None,
        "rounds_measured": len(rounds),
        "round_ms": _ms([m.round_s for m in rounds]),
        "server_cpu_ms": _ms([m.server_cpu_s for m in rounds]),
        "clients_cpu_ms": _ms([m.clients_cpu_s for m in rounds]),
        # medians of each step keep the steps' order: it holds in every round
        "phases_ms": {step: 1000 * float(np.median([m.phases_s[step] for m in rounds])) for step in PHASE_MARKS},
        "bytes_up_per_round": float(np.median([m.bytes_up for m in rounds])),
        "bytes_down_per_round": float(np.median([m.bytes_down for m in rounds])),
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
        "int8_ratio_at_most": GOAL_INT8_RATIO,
        "int8_ratio": int8_ratio,
        "int8_ratio_met": None if int8_ratio is None else int8_ratio <= GOAL_INT8_RATIO,
    }


# --- report ----------------------------------------------------------------------------------


def _table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    widths = [max(len(cell) for cell in column) for column in zip(header, *rows, strict=True)]
    return "\n".join("  ".join(cell.rjust(width) for cell, width in zip(line, widths, strict=True)) for line in (header, *rows))


def _print_definitions(definitions: dict[str, str]) -> None:
    width = max(len(name) for name in definitions)
    for name, text in definitions.items():
        print(f"  {name:<{width}} = {text}")
    print()


def print_report(plan: Plan, summary: dict[str, Any], out_file: Path) -> None:
    results, goal = summary["results"], summary["goals"]

    def pair(value: dict[str, float]) -> str:
        return f"{value['median']:.1f} / {value['p90']:.1f}"

    print(
        f"{plan.clients} clients, {MODEL} {json.dumps(plan.hparams)} = {results[0]['params']:,} parameters, "
        f"{plan.rounds} measured rounds after {plan.warmup} warm-up; median / p90 over rounds"
    )
    _print_definitions(DEFINITIONS)
    print(
        _table(
            ("encoding", "round ms", "server cpu ms", "clients cpu ms", "bytes up/round", "bytes down/round", "up/raw"),
            [
                (
                    r["encoding"], pair(r["round_ms"]), pair(r["server_cpu_ms"]), pair(r["clients_cpu_ms"]),
                    f"{r['bytes_up_per_round']:,.0f}", f"{r['bytes_down_per_round']:,.0f}",
                    "-" if r["bytes_up_ratio_to_raw"] is None else f"{100 * r['bytes_up_ratio_to_raw']:.2f} %",
                )
                for r in results
            ],
        )
    )
    print("\nThe server's phases: ms since the round opened, median over rounds (round: the next round's opening)")
    _print_definitions(PHASE_DEFINITIONS)
    print(
        _table(
            ("encoding", *PHASE_MARKS, "round"),
            [(r["encoding"], *(f"{r['phases_ms'][step]:.1f}" for step in PHASE_MARKS), f"{r['round_ms']['median']:.1f}") for r in results],
        )
    )
    if goal["int8_ratio"] is not None:
        print(
            f"\ngoal int8 <= {100 * GOAL_INT8_RATIO:.0f} % of raw bytes: {100 * goal['int8_ratio']:.2f} % "
            f"({'yes' if goal['int8_ratio_met'] else 'NO'})"
        )
    loads = (summary["machine"]["load_average_at_start"], summary["load_average_at_end"])
    print("load average (1, 5, 15 min) at the start {}, at the end {}".format(*(" ".join(f"{v:.1f}" for v in load) for load in loads)))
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
    torch.set_num_threads(1)  # as in every worker process, which machine_info reports
    params = sum(p.numel() for p in build_model(MODEL, plan.hparams).parameters())
    machine = machine_info()
    started = time.perf_counter()
    results = []
    with workers(plan.clients) as pool:
        for encoding in plan.encodings:
            results.append(summarize(plan, encoding, params, pool.run(plan, encoding)))
    add_ratios(results)
    summary = {
        "benchmark": "round_overhead",
        "command": shlex.join([sys.executable, *sys.argv]),
        "definitions": {**DEFINITIONS, "phases": PHASE_DEFINITIONS},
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
        "load_average_at_end": list(os.getloadavg()),
        "wall_s": time.perf_counter() - started,
        "goals": goals(results),
        "results": results,
    }
    out_dir.mkdir(parents=True, exist_ok=True)
    out_file = out_dir / RESULT_FILE
    out_file.write_text(json.dumps(summary, indent=2) + "\n")
    print_report(plan, summary, out_file)
    return 0


if __name__ == "__main__":
    sys.exit(main())
