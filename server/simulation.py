"""Simulate a fleet on this machine: one server and N vehicle processes over real gRPC on loopback.

Each vehicle holds its own non-IID shard (one synthetic domain each, or a slice of a folder of
ETH/UCY files). With ``--perceive-shards`` each vehicle trains on its shard as its perception
chain would have delivered it (emulated detections → SORT → trajectories), not on the
annotations. Slow vehicles and dropouts can be configured so that stragglers and partial
participation show in the per-round table and in ``history.json``.

The fleet runs the way real vehicles do, with TLS and a bearer token per vehicle: a development
PKI (``fedvru.server.devcerts``) is generated into ``OUT/pki`` first, which takes milliseconds.
"""

from __future__ import annotations

import argparse
import json
import logging
import socket
import subprocess
import sys
import time
import typing
from dataclasses import dataclass, field
from pathlib import Path

import grpc
from grpc_health.v1 import health_pb2, health_pb2_grpc
from tqdm import tqdm

from fedvru.client.cli import dataset_provider
from fedvru.client.config import ClientConfig
from fedvru.common.config import add_setting_argument
from fedvru.server.config import PRIVACY_SETTINGS, ServerConfig
from fedvru.server.devcerts import DevPki, generate_dev_pki, vehicle_ids
from fedvru.server.memory_fleet import VirtualVehicle, run_in_memory
from fedvru.server.service import round_history
from fedvru.server.store import StateStore

log = logging.getLogger(__name__)

SERVER_READY_TIMEOUT_S = 120.0
CLIENT_EXIT_TIMEOUT_S = 60.0
OPTIMISATION_SETTINGS = (
    "model", "model_hparams_json", "proximal_mode", "learning_rate", "lr_schedule", "lr_min_fraction", "lr_step_rounds", "lr_step_gamma", "client_optimizer",
    "client_optimizer_state", "server_optimizer", "server_learning_rate", "server_momentum", "server_beta1",
    "server_beta2", "server_tau", "topk_fraction", "topk_dense_max_values", "topk_error_feedback",
)
"""ServerConfig settings (the model and its optimisation) ``simulate`` takes as flags of the same name, help and
default, and hands to its server."""
TABLE_COLUMNS = (
    ("round", "{:>5}"), ("selected", "{:>8}"), ("completed", "{:>9}"), ("stragglers", "{:>10}"), ("late", "{:>4}"),
    ("train_loss", "{:>10}"),
    ("ade", "{:>6}"), ("fde", "{:>6}"), ("duration_s", "{:>10}"), ("bytes_up", "{:>10}"), ("bytes_down", "{:>10}"),
    ("epsilon", "{:>7}"),
)


@dataclass(frozen=True)
class SimulationPlan:
    clients: int
    rounds: int
    out_dir: Path
    data: Path | None
    dataset: str  # what --data holds: ethucy, sdd or nuscenes
    seed: int
    strategy: str
    proximal_mu: float
    trim_fraction: float
    krum_byzantine: int
    krum_select: int
    fraction_fit: float
    round_timeout_s: float
    local_epochs: int
    update_encoding: str
    max_slowdown: float
    dropout_probability: float
    eval_every: int
    perceive_shards: bool
    optimisation: dict[str, object] = field(default_factory=dict)  # of OPTIMISATION_SETTINGS, as ServerConfig takes them
    privacy: dict[str, object] = field(default_factory=dict)  # of PRIVACY_SETTINGS, as ServerConfig takes them

    def slowdown_of(self, index: int) -> float:
        """Vehicles get evenly spread slowdowns from 1 (the fastest) to ``max_slowdown``."""
        if self.clients == 1:
            return 1.0
        return 1.0 + (self.max_slowdown - 1.0) * index / (self.clients - 1)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--clients", type=int, default=5, help="number of vehicle processes (default: 5)")
    parser.add_argument("--rounds", type=int, default=10, help="federated rounds to run (default: 10)")
    parser.add_argument("--out", type=Path, default=Path("fedvru-sim"), help="output folder (default: fedvru-sim)")
    parser.add_argument("--data", type=Path, default=None, help="dataset folder (see --dataset) instead of synthetic crowds")
    parser.add_argument(
        "--dataset", choices=["ethucy", "sdd", "nuscenes"], default="ethucy",
        help="what --data holds: ETH/UCY-format files, an SDD root (with estimated_scales.yaml), "
        "or nuScenes tables <dataroot>/<version> (default: ethucy)",
    )
    parser.add_argument("--seed", type=int, default=0, help="seed of data, sampling and model (default: 0)")
    parser.add_argument(
        "--strategy", choices=typing.get_args(typing.get_type_hints(ServerConfig)["strategy"]), default="fedprox",
        help="default: fedprox",
    )
    parser.add_argument("--proximal-mu", type=float, default=0.01, help="FedProx mu (default: 0.01)")
    parser.add_argument(
        "--trim-fraction", type=float, default=0.1, help="trimmed-mean: fraction trimmed at each end (default: 0.1)"
    )
    parser.add_argument("--krum-byzantine", type=int, default=1, help="krum: hostile updates assumed per round (default: 1)")
    parser.add_argument("--krum-select", type=int, default=1, help="krum: best updates averaged, 1 = Krum (default: 1)")
    parser.add_argument("--fraction-fit", type=float, default=1.0, help="fraction of vehicles sampled per round (default: 1)")
    parser.add_argument("--round-timeout-s", type=float, default=30.0, help="round deadline in seconds (default: 30)")
    parser.add_argument("--local-epochs", type=int, default=1, help="local epochs per round (default: 1)")
    parser.add_argument("--update-encoding", choices=["raw", "fp16", "int8", "topk"], default="raw", help="default: raw")
    parser.add_argument("--max-slowdown", type=float, default=1.0, help="slowest vehicle is this many times slower (default: 1)")
    parser.add_argument("--dropout", type=float, default=0.0, help="probability a vehicle drops a task (default: 0)")
    parser.add_argument("--eval-every", type=int, default=1, help="federated evaluation every N rounds (default: 1)")
    parser.add_argument(
        "--in-memory",
        action="store_true",
        help="run the vehicles as virtual vehicles in this process through the same round driver (no network): "
        "for fleets of hundreds or thousands",
    )
    parser.add_argument("--workers", type=int, default=2, help="--in-memory: threads training vehicles (default: 2)")
    parser.add_argument(
        "--perceive-shards",
        action="store_true",
        help="vehicles train on their shards run through emulated detections, SORT and trajectory building",
    )
    for name in (*OPTIMISATION_SETTINGS, *PRIVACY_SETTINGS):
        add_setting_argument(parser, ServerConfig, name)


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return int(probe.getsockname()[1])


def _wait_until_serving(address: str, ca_file: Path, server: subprocess.Popen, log_path: Path) -> None:
    """Poll the health service (open without a token, as for orchestrators) over TLS."""
    deadline = time.monotonic() + SERVER_READY_TIMEOUT_S
    with grpc.secure_channel(address, grpc.ssl_channel_credentials(ca_file.read_bytes())) as channel:
        stub = health_pb2_grpc.HealthStub(channel)
        while time.monotonic() < deadline:
            if server.poll() is not None:
                raise RuntimeError(f"the server exited with code {server.returncode}; see {log_path}")
            try:
                reply = stub.Check(health_pb2.HealthCheckRequest(service=""), timeout=1.0)
                if reply.status == health_pb2.HealthCheckResponse.SERVING:
                    return
            except grpc.RpcError:
                time.sleep(0.2)
    raise RuntimeError(f"the server did not become ready within {SERVER_READY_TIMEOUT_S:.0f} s; see {log_path}")


def _format_cell(name: str, value: object) -> str:
    if value is None:
        return "-"
    if name in ("train_loss", "ade", "fde"):
        return f"{value:.3f}"
    if name == "duration_s":
        return f"{value:.1f}"
    if name == "epsilon":
        return f"{value:.2f}"
    return str(value)


def format_row(entry: dict[str, object]) -> str:
    return " ".join(fmt.format(_format_cell(name, entry.get(name))) for name, fmt in TABLE_COLUMNS)


def format_header() -> str:
    return " ".join(fmt.format(name) for name, fmt in TABLE_COLUMNS)


def server_settings(plan: SimulationPlan) -> dict[str, object]:
    """The server's settings for a plan, whichever way its fleet runs."""
    return {
        "state_dir": plan.out_dir / "server-state",
        "num_rounds": plan.rounds,
        "seed": plan.seed,
        "strategy": plan.strategy,
        "proximal_mu": plan.proximal_mu,
        "trim_fraction": plan.trim_fraction,
        "krum_byzantine": plan.krum_byzantine,
        "krum_select": plan.krum_select,
        "fraction_fit": plan.fraction_fit,
        "min_available_clients": plan.clients,
        "min_fit_clients": 1,
        "min_fit_results": 1,
        "round_timeout_s": plan.round_timeout_s,
        "eval_timeout_s": plan.round_timeout_s,
        "local_epochs": plan.local_epochs,
        "update_encoding": plan.update_encoding,
        "eval_every": plan.eval_every,
        "heartbeat_interval_s": 2.0,
        "max_long_poll_s": 5.0,
        **plan.optimisation,
        **plan.privacy,
    }


def server_command(plan: SimulationPlan, address: str, metrics_port: int, pki: DevPki) -> list[str]:
    settings = {
        **server_settings(plan),
        "listen_address": address,
        "metrics_port": metrics_port,
        "tls_cert_file": pki.server_cert_file,
        "tls_key_file": pki.server_key_file,
        "tokens_file": pki.tokens_file,
    }
    flags = [
        (f"--{name.replace('_', '-')}" if value else f"--no-{name.replace('_', '-')}")
        if isinstance(value, bool)
        else f"--{name.replace('_', '-')}={value}"
        for name, value in settings.items()
    ]
    return [sys.executable, "-m", "fedvru.server", *flags]


def vehicle_config(plan: SimulationPlan, index: int) -> ClientConfig:
    """Vehicle ``index``'s settings (its shard, seeds, speed and dropout); the network ones are the caller's."""
    return ClientConfig(
        insecure=True,
        state_dir=plan.out_dir / "clients" / f"vehicle-{index}",
        shard_index=index,
        num_shards=plan.clients,
        data_seed=plan.seed,
        train_seed=plan.seed * 1000 + index,
        slowdown=plan.slowdown_of(index),
        dropout_probability=plan.dropout_probability,
        dataset=plan.dataset if plan.data is not None else "synthetic",
        data_path=plan.data,
        perceive_shard=plan.perceive_shards,
    )


def client_command(plan: SimulationPlan, index: int, address: str, pki: DevPki) -> list[str]:
    """``fedvru client`` with vehicle ``index``'s settings, over TLS with its own token."""
    config = vehicle_config(plan, index)
    defaults = ClientConfig(insecure=True)
    settings: dict[str, object] = {
        "server_address": address,
        "tls_ca_file": pki.ca_file,
        "token_file": pki.vehicles[index].token_file,
        "long_poll_s": 5.0,
        **{
            field: value
            for field, value in config.__dict__.items()
            if field != "insecure" and value != getattr(defaults, field)
        },
    }
    flags = [
        f"--{name.replace('_', '-')}" if value is True else f"--{name.replace('_', '-')}={value}" for name, value in settings.items()
    ]
    return [sys.executable, "-m", "fedvru.client", *flags]


def simulate(plan: SimulationPlan) -> list[dict[str, object]]:
    """Run the whole fleet to completion and return the per-round history."""
    state_dir = plan.out_dir / "server-state"
    if state_dir.exists():
        raise ValueError(f"{plan.out_dir} already holds a simulation; choose another --out")
    if plan.data is not None and not plan.data.exists():
        raise FileNotFoundError(f"--data {plan.data} does not exist")
    logs = plan.out_dir / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    pki = generate_dev_pki(plan.out_dir / "pki", vehicle_ids(plan.clients))
    address = f"127.0.0.1:{_free_port()}"
    metrics_port = _free_port()
    processes: list[subprocess.Popen] = []
    log_files = []

    def spawn(command: list[str], name: str) -> subprocess.Popen:
        handle = (logs / f"{name}.log").open("w")
        log_files.append(handle)
        process = subprocess.Popen(command, stdout=handle, stderr=subprocess.STDOUT)
        processes.append(process)
        return process

    try:
        server = spawn(server_command(plan, address, metrics_port, pki), "server")
        _wait_until_serving(address, pki.ca_file, server, logs / "server.log")
        for index in range(plan.clients):
            spawn(client_command(plan, index, address, pki), f"vehicle-{index}")
        sys.stdout.write(
            f"fleet of {plan.clients} vehicles on {address} (TLS, tokens from {pki.ca_file.parent}); "
            f"metrics on http://127.0.0.1:{metrics_port}/metrics; "
            f"logs in {logs}\n{format_header()}\n"
        )
        store = StateStore(state_dir)
        shown = 0
        with tqdm(total=plan.rounds, desc="rounds", unit="round", file=sys.stderr, leave=False) as progress:
            while True:
                history = round_history(store.rounds())
                for entry in history[shown:]:
                    tqdm.write(format_row(entry), file=sys.stdout)
                progress.update(len(history) - shown)
                shown = len(history)
                if server.poll() is not None:
                    break
                time.sleep(0.5)
        history = round_history(store.rounds())
        store.close()
        if server.returncode != 0:
            raise RuntimeError(f"the server exited with code {server.returncode}; see {logs / 'server.log'}")
        for client in processes[1:]:
            try:
                client.wait(CLIENT_EXIT_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                log.warning("a vehicle did not exit after the federation finished; terminating it")
    finally:
        for process in processes:
            if process.poll() is None:
                process.terminate()
        for process in processes:
            process.wait()
        for handle in log_files:
            handle.close()
    (plan.out_dir / "history.json").write_text(json.dumps(history, indent=2) + "\n")
    sys.stdout.write(f"wrote {plan.out_dir / 'history.json'}\n")
    return history


def virtual_vehicles(plan: SimulationPlan) -> list[VirtualVehicle]:
    """The plan's vehicles as virtual vehicles; each builds its shard's windows on first use and keeps them,
    so one fleet can take part in several federations."""
    vehicles = []
    for index in range(plan.clients):
        config = vehicle_config(plan, index)
        vehicles.append(
            VirtualVehicle(f"vehicle-{index}", dataset_provider(config), config.train_seed, config.slowdown, config.dropout_probability)
        )
    return vehicles


def simulate_in_memory(plan: SimulationPlan, workers: int) -> list[dict[str, object]]:
    """The same federation with its vehicles as virtual vehicles in this process (no network, no TLS).

    The server side is the one round driver, service and store; ``workers`` threads run the
    vehicles' training, so thousands of vehicles cost memory, not threads.
    """
    if (plan.out_dir / "server-state").exists():
        raise ValueError(f"{plan.out_dir} already holds a simulation; choose another --out")
    vehicles = virtual_vehicles(plan)
    sys.stdout.write(f"fleet of {plan.clients} virtual vehicles in memory, {workers} worker thread(s)\n{format_header()}\n")
    config = ServerConfig(**{**server_settings(plan), "insecure": True, "metrics_port": 0})  # type: ignore[arg-type]
    with tqdm(total=plan.rounds, desc="rounds", unit="round", file=sys.stderr, leave=False) as progress:
        run = run_in_memory(config, vehicles, workers=workers, state_dir=plan.out_dir, on_commit=lambda *_: progress.update(1))
    for entry in run.history:
        sys.stdout.write(format_row(entry) + "\n")
    (plan.out_dir / "history.json").write_text(json.dumps(run.history, indent=2) + "\n")
    sys.stdout.write(f"wrote {plan.out_dir / 'history.json'}\n")
    return run.history


def plan_from_args(args: argparse.Namespace) -> SimulationPlan:
    if args.clients < 1 or args.rounds < 1:
        raise ValueError("--clients and --rounds must be >= 1")
    return SimulationPlan(
        clients=args.clients,
        rounds=args.rounds,
        out_dir=args.out,
        data=args.data,
        dataset=args.dataset,
        seed=args.seed,
        strategy=args.strategy,
        proximal_mu=args.proximal_mu,
        trim_fraction=args.trim_fraction,
        krum_byzantine=args.krum_byzantine,
        krum_select=args.krum_select,
        fraction_fit=args.fraction_fit,
        round_timeout_s=args.round_timeout_s,
        local_epochs=args.local_epochs,
        update_encoding=args.update_encoding,
        max_slowdown=args.max_slowdown,
        dropout_probability=args.dropout,
        eval_every=args.eval_every,
        perceive_shards=args.perceive_shards,
        optimisation={name: getattr(args, name) for name in OPTIMISATION_SETTINGS},
        privacy={name: getattr(args, name) for name in PRIVACY_SETTINGS},
    )


def run(args: argparse.Namespace) -> int:
    plan = plan_from_args(args)
    history = simulate_in_memory(plan, args.workers) if args.in_memory else simulate(plan)
    return 0 if len(history) == plan.rounds else 1
