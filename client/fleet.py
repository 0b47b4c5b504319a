"""Fleet drills on a Docker engine: start vehicle containers against a running server, kill and restart them.

``fedvru fleet up --clients N`` starts N vehicle containers next to a running fedvru server
container (found by the ``fedvru.role=server`` label that docker-compose.yml sets): on the
server's network, with the server's image, and - when the server runs TLS - the CA and one
development token per vehicle from the server's PKI volume. Each vehicle gets its own shard and
its own CPU limit and slowdown, spread from the fastest to the slowest, so stragglers show.
``fedvru fleet chaos`` kills random vehicles (optionally the server too) at a set rate for a
bounded time and restarts each after a downtime: the durability and reconnection drill of a
laptop. ``fedvru fleet down`` removes the containers ``up`` started.

The Docker SDK (``pip install docker``) is imported only by these commands, so the rest of
fedvru - and the image, which has no Docker - does not need it.
"""

from __future__ import annotations

import argparse
import logging
import random
import sys
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Protocol

if TYPE_CHECKING:
    from docker import DockerClient
    from docker.models.containers import Container

log = logging.getLogger(__name__)

ROLE_LABEL = "fedvru.role"
FLEET_LABEL = "fedvru.fleet"
SLOT_LABEL = "fedvru.slot"
PROJECT_LABEL = "fedvru.project"  # the compose project of the server a fleet was started against
COMPOSE_PROJECT_LABEL = "com.docker.compose.project"
COMPOSE_SERVICE_LABEL = "com.docker.compose.service"
# Where the image, compose and these commands expect the development PKI (fedvru.server.devcerts).
PKI_DIR = "/var/lib/fedvru/pki"
DATA_DIR = "/data/ethucy"  # the folder name is the domain the server logs
DEFAULT_GRPC_PORT = "50051"
NANO_CPUS_PER_CPU = 1_000_000_000


class FleetError(ValueError):
    """A fleet command cannot do what was asked; the message says why and what to do."""


def docker_client() -> DockerClient:
    """The engine of DOCKER_HOST (or the local socket), with an error that says what is missing."""
    try:
        import docker
        from docker.errors import DockerException
    except ImportError:
        raise FleetError("fedvru fleet needs the Docker SDK for Python: pip install 'docker>=7'") from None
    try:
        client = docker.from_env()
        client.ping()
    except DockerException as error:
        raise FleetError(f"no Docker engine answers ({error}); start dockerd or set DOCKER_HOST") from None
    return client


def container_environment(container: Container) -> dict[str, str]:
    entries: list[str] = container.attrs["Config"].get("Env") or []
    return dict(entry.split("=", 1) for entry in entries if "=" in entry)


# -- up -------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ServerTarget:
    """What vehicles need to know of a running server container to join its federation."""

    container_name: str
    image: str
    network: str
    address: str
    pki_source: str | None  # volume name or host folder mounted at PKI_DIR; None: plaintext server
    project: str | None


@dataclass(frozen=True)
class VehicleSpec:
    index: int
    cpus: float
    slowdown: float
    dropout_probability: float


def plan_vehicles(
    count: int, first_index: int, max_cpus: float, min_cpus: float, max_slowdown: float, dropout_probability: float
) -> list[VehicleSpec]:
    """Vehicles ``first_index..first_index+count-1``, CPU limits falling and slowdowns rising evenly."""
    if count < 1 or first_index < 0:
        raise FleetError("need --clients >= 1 and --first-index >= 0")
    if not 0 < min_cpus <= max_cpus or max_slowdown < 1 or not 0 <= dropout_probability <= 1:
        raise FleetError("need 0 < --min-cpus <= --max-cpus, --max-slowdown >= 1 and --dropout in [0, 1]")
    specs = []
    for position in range(count):
        spread = position / (count - 1) if count > 1 else 0.0
        specs.append(
            VehicleSpec(
                index=first_index + position,
                cpus=round(max_cpus - (max_cpus - min_cpus) * spread, 3),
                slowdown=round(1.0 + (max_slowdown - 1.0) * spread, 3),
                dropout_probability=dropout_probability,
            )
        )
    return specs


def find_server(client: DockerClient, name: str | None) -> Container:
    if name is not None:
        return client.containers.get(name)
    servers = client.containers.list(filters={"label": f"{ROLE_LABEL}=server", "status": "running"})
    if len(servers) != 1:
        found = ", ".join(sorted(c.name for c in servers)) or "none"
        raise FleetError(f"expected one running container labelled {ROLE_LABEL}=server, found {found}; pass --server")
    return servers[0]


def server_target(server: Container) -> ServerTarget:
    """Network, address, image and PKI of ``server``, read from its container configuration."""
    environment = container_environment(server)
    networks = sorted(server.attrs["NetworkSettings"]["Networks"])
    if not networks:
        raise FleetError(f"server container {server.name} is on no network")
    port = environment.get("FEDVRU_LISTEN_ADDRESS", f"0.0.0.0:{DEFAULT_GRPC_PORT}").rpartition(":")[2]
    # compose makes the service name an alias on the project network, and the dev certificate names it
    host = server.labels.get(COMPOSE_SERVICE_LABEL) or server.name
    pki_source = None
    if environment.get("FEDVRU_TLS_CERT_FILE"):
        mounts = [m for m in server.attrs["Mounts"] if m["Destination"] == PKI_DIR]
        if not mounts:
            raise FleetError(f"server {server.name} runs TLS but mounts nothing at {PKI_DIR}; pass --pki-volume")
        pki_source = mounts[0]["Name"] if mounts[0]["Type"] == "volume" else mounts[0]["Source"]
    image = server.attrs["Config"]["Image"]
    return ServerTarget(server.name, image, networks[0], f"{host}:{port}", pki_source, server.labels.get(COMPOSE_PROJECT_LABEL))


def used_vehicle_indices(containers: Iterable[Container]) -> set[int]:
    """Shard indices that vehicle containers already hold or may take (a slot service's whole range)."""
    used: set[int] = set()
    for container in containers:
        environment = container_environment(container)
        if SLOT_LABEL in container.labels:
            used.add(int(container.labels[SLOT_LABEL]))
        elif "FEDVRU_SLOT_FIRST" in environment:  # deploy/vehicle-slot.sh takes any slot of its range
            used.update(range(int(environment["FEDVRU_SLOT_FIRST"]), int(environment.get("FEDVRU_NUM_SHARDS", "0"))))
        elif "FEDVRU_SHARD_INDEX" in environment:
            used.add(int(environment["FEDVRU_SHARD_INDEX"]))
    return used


def vehicle_environment(
    spec: VehicleSpec, target: ServerTarget, num_shards: int, data_dir: Path | None, tls_server_name: str | None
) -> dict[str, str]:
    environment = {
        "FEDVRU_SERVER_ADDRESS": target.address,
        "FEDVRU_SHARD_INDEX": str(spec.index),
        "FEDVRU_NUM_SHARDS": str(num_shards),
        "FEDVRU_SLOWDOWN": str(spec.slowdown),
        "FEDVRU_DROPOUT_PROBABILITY": str(spec.dropout_probability),
    }
    if data_dir is not None:
        environment |= {"FEDVRU_DATASET": "ethucy", "FEDVRU_DATA_PATH": DATA_DIR}
    if target.pki_source is None:
        environment["FEDVRU_INSECURE"] = "true"
    else:
        environment |= {
            "FEDVRU_TLS_CA_FILE": f"{PKI_DIR}/ca.pem",
            "FEDVRU_TOKEN_FILE": f"{PKI_DIR}/vehicles/vehicle-{spec.index}/token",
        }
        if tls_server_name:
            environment["FEDVRU_TLS_SERVER_NAME"] = tls_server_name
    return environment


def start_vehicles(
    client: DockerClient,
    target: ServerTarget,
    specs: Sequence[VehicleSpec],
    *,
    fleet: str,
    num_shards: int,
    data_dir: Path | None,
    tls_server_name: str | None,
) -> list[Container]:
    """Start one container per spec; none is started if any of their names is taken."""
    names = {spec.index: f"{fleet}-vehicle-{spec.index}" for spec in specs}
    taken = sorted(c.name for c in client.containers.list(all=True) if c.name in names.values())
    if taken:
        raise FleetError(f"containers {', '.join(taken)} exist; remove them with: fedvru fleet down --fleet {fleet}")
    volumes: dict[str, dict[str, str]] = {}
    if target.pki_source is not None:
        volumes[target.pki_source] = {"bind": PKI_DIR, "mode": "ro"}
    if data_dir is not None:
        volumes[str(data_dir.resolve())] = {"bind": DATA_DIR, "mode": "ro"}
    labels = {ROLE_LABEL: "vehicle", FLEET_LABEL: fleet}
    if target.project:
        labels[PROJECT_LABEL] = target.project
    started = []
    for spec in specs:
        container = client.containers.run(
            target.image,
            command=["client"],
            name=names[spec.index],
            detach=True,
            environment=vehicle_environment(spec, target, num_shards, data_dir, tls_server_name),
            labels={**labels, SLOT_LABEL: str(spec.index)},
            network=target.network,
            nano_cpus=int(spec.cpus * NANO_CPUS_PER_CPU),
            volumes=volumes,
            healthcheck={"test": ["NONE"]},  # the image's check asks for a gRPC server
            restart_policy={"Name": "on-failure"},
        )
        log.info(
            "started %s: shard %d of %d, %.2f CPUs, slowdown %.2f, dropout %.2f",
            container.name, spec.index, num_shards, spec.cpus, spec.slowdown, spec.dropout_probability,
        )
        started.append(container)
    return started


def fleet_containers(client: DockerClient, fleet: str) -> list[Container]:
    return client.containers.list(all=True, filters={"label": f"{FLEET_LABEL}={fleet}"})


# -- chaos ----------------------------------------------------------------------------------------


class Target(Protocol):
    """The part of a Docker SDK container that a chaos drill uses."""

    name: str

    def kill(self) -> None: ...

    def start(self) -> None: ...


@dataclass
class ChaosReport:
    killed: list[str] = field(default_factory=list)
    restarted: list[str] = field(default_factory=list)


@dataclass(frozen=True)
class ChaosPlan:
    kills_per_minute: float
    duration_s: float
    downtime_s: float

    def __post_init__(self) -> None:
        if self.kills_per_minute <= 0 or self.duration_s <= 0 or self.downtime_s < 0:
            raise FleetError("need --rate > 0, --duration-s > 0 and --downtime-s >= 0")


def run_chaos(
    plan: ChaosPlan,
    targets: Callable[[], Sequence[Target]],
    rng: random.Random,
    clock: Callable[[], float] = time.monotonic,
    sleep: Callable[[float], None] = time.sleep,
) -> ChaosReport:
    """Kill a random running target at exponential intervals until ``duration_s``; restart each after ``downtime_s``.

    Targets are listed afresh before each kill, so scaled or restarted fleets are seen as they
    are. Whatever is still down when the time is up (or on Ctrl-C) is restarted before returning:
    a drill never leaves the fleet broken.
    """
    report = ChaosReport()
    down: list[tuple[float, Target]] = []
    start = clock()
    deadline = start + plan.duration_s
    rate_per_s = plan.kills_per_minute / 60.0
    next_kill = start + rng.expovariate(rate_per_s)

    def restart(target: Target) -> None:
        target.start()
        report.restarted.append(target.name)
        log.info("restarted %s", target.name)

    try:
        while (now := clock()) < deadline:
            for entry in [entry for entry in down if entry[0] <= now]:
                down.remove(entry)
                restart(entry[1])
            if now >= next_kill:
                next_kill += rng.expovariate(rate_per_s)
                resting = {target.name for _, target in down}
                candidates = sorted((t for t in targets() if t.name not in resting), key=lambda t: t.name)
                if candidates:
                    victim = rng.choice(candidates)
                    victim.kill()
                    report.killed.append(victim.name)
                    down.append((now + plan.downtime_s, victim))
                    log.info("killed %s (down for %.1f s)", victim.name, plan.downtime_s)
                else:
                    log.info("nothing to kill: no running target")
            wake = min([next_kill, deadline, *(when for when, _ in down)])
            sleep(max(0.0, min(wake - clock(), 1.0)))
    finally:
        for _, target in down:
            restart(target)
    return report


def chaos_targets(client: DockerClient, include_server: bool, project: str | None) -> Callable[[], list[Container]]:
    roles = ["vehicle", "server"] if include_server else ["vehicle"]

    def listing() -> list[Container]:
        found = []
        for role in roles:
            filters: dict[str, object] = {"label": [f"{ROLE_LABEL}={role}"], "status": "running"}
            for container in client.containers.list(filters=filters):
                labels = container.labels
                if project is None or project in (labels.get(COMPOSE_PROJECT_LABEL), labels.get(PROJECT_LABEL)):
                    found.append(container)
        return found

    return listing


# -- command line ---------------------------------------------------------------------------------


def add_arguments(parser: argparse.ArgumentParser) -> None:
    actions = parser.add_subparsers(dest="fleet_action", required=True, metavar="ACTION")
    up = actions.add_parser("up", help="start vehicle containers against a running server container")
    up.add_argument("--clients", type=int, required=True, help="number of vehicle containers")
    up.add_argument("--server", default=None, help="server container (default: the one labelled fedvru.role=server)")
    up.add_argument("--fleet", default="fedvru-fleet", help="name of this fleet: container prefix and label (default: fedvru-fleet)")
    up.add_argument("--first-index", type=int, default=None, help="first shard/vehicle index (default: after every running vehicle's)")
    up.add_argument("--num-shards", type=int, default=None, help="shards the data is split into (default: last index + 1)")
    up.add_argument("--max-cpus", type=float, default=1.0, help="CPU limit of the fastest vehicle (default: 1)")
    up.add_argument("--min-cpus", type=float, default=0.25, help="CPU limit of the slowest vehicle (default: 0.25)")
    up.add_argument("--max-slowdown", type=float, default=3.0, help="slowdown of the slowest vehicle (default: 3)")
    up.add_argument("--dropout", type=float, default=0.1, help="probability a vehicle drops a task (default: 0.1)")
    up.add_argument("--data-dir", type=Path, default=None, help="folder of ETH/UCY files on this host instead of synthetic crowds")
    up.add_argument("--image", default=None, help="image of the vehicles (default: the server's)")
    up.add_argument("--pki-volume", default=None, help="volume or host folder holding the dev PKI (default: the server's)")
    up.add_argument("--tls-server-name", default=None, help="name the server certificate carries, if not its compose service name")
    chaos = actions.add_parser("chaos", help="kill and restart random vehicles (and the server) for a bounded time")
    chaos.add_argument("--rate", type=float, default=6.0, help="kills per minute (default: 6)")
    chaos.add_argument("--duration-s", type=float, default=60.0, help="how long the drill lasts (default: 60)")
    chaos.add_argument("--downtime-s", type=float, default=5.0, help="how long a killed container stays down (default: 5)")
    chaos.add_argument("--include-server", action="store_true", help="the server may be killed too")
    chaos.add_argument("--project", default=None, help="only containers of this compose project (and fleets started against it)")
    chaos.add_argument("--seed", type=int, default=None, help="seed of the choice of victims and intervals")
    down = actions.add_parser("down", help="remove the vehicle containers of a fleet")
    down.add_argument("--fleet", default="fedvru-fleet", help="name given to fleet up (default: fedvru-fleet)")


def _up(args: argparse.Namespace, client: DockerClient) -> int:
    server = find_server(client, args.server)
    target = server_target(server)
    if args.image is not None:
        target = replace(target, image=args.image)
    if args.pki_volume is not None:
        target = replace(target, pki_source=args.pki_volume)
    running = client.containers.list(filters={"label": f"{ROLE_LABEL}=vehicle"})
    first = args.first_index if args.first_index is not None else max(used_vehicle_indices(running), default=-1) + 1
    specs = plan_vehicles(args.clients, first, args.max_cpus, args.min_cpus, args.max_slowdown, args.dropout)
    num_shards = args.num_shards if args.num_shards is not None else specs[-1].index + 1
    if num_shards <= specs[-1].index:
        raise FleetError(f"--num-shards {num_shards} leaves vehicle {specs[-1].index} without a shard")
    started = start_vehicles(
        client, target, specs, fleet=args.fleet, num_shards=num_shards, data_dir=args.data_dir,
        tls_server_name=args.tls_server_name,
    )
    sys.stdout.write(
        f"started {len(started)} vehicles ({', '.join(c.name for c in started)}) against {target.address} "
        f"on network {target.network}{'' if target.pki_source else ' (plaintext)'}\n"
    )
    return 0


def _chaos(args: argparse.Namespace, client: DockerClient) -> int:
    plan = ChaosPlan(args.rate, args.duration_s, args.downtime_s)
    report = run_chaos(plan, chaos_targets(client, args.include_server, args.project), random.Random(args.seed))
    sys.stdout.write(f"chaos: {len(report.killed)} kills, {len(report.restarted)} restarts: {', '.join(report.killed) or '-'}\n")
    return 0


def _down(args: argparse.Namespace, client: DockerClient) -> int:
    containers = fleet_containers(client, args.fleet)
    for container in containers:
        container.remove(force=True)
    sys.stdout.write(f"removed {len(containers)} containers of fleet {args.fleet}\n")
    return 0


def run(args: argparse.Namespace) -> int:
    from docker.errors import DockerException

    client = docker_client()
    try:
        return {"up": _up, "chaos": _chaos, "down": _down}[args.fleet_action](args, client)
    except DockerException as error:  # e.g. no such server container, image or volume
        raise FleetError(f"the Docker engine refused: {error}") from None
    finally:
        client.close()
