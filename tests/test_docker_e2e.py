"""The image and docker compose for real: a TLS federation of containers, read through its metrics endpoint.

deploy/ci-docker.sh first makes the machine ready - it starts a Docker engine if none runs
(installing docker.io where needed), builds the base image locally with debootstrap (no
registry is reachable here) and collects the wheels, so that the image builds without network.
The test then builds the images from this tree and runs a plain ``up`` - every default service,
so none of them may need an image registry - less vehicles 3 and 4, which drop tasks: the server
and vehicles 0-2 (TLS and vehicle tokens, as compose always runs) and the Prometheus built here.
It checks rounds and participants on the server's published metrics port and through
Prometheus' query API.
Afterwards ``fedvru fleet up`` adds a vehicle container and ``fedvru fleet chaos`` kills and
restarts vehicles while the rounds go on. Where no engine can run, the tests skip with the reason.

The server runs with ``num_rounds=0`` (until stopped): a server that finishes exits at once,
taking its metrics endpoint along, so a finished run could not be read there.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import socket
import subprocess
import sys
import time
import urllib.parse
import urllib.request
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

import pytest
from prometheus_client.parser import text_string_to_metric_families

from conftest import REPO_ROOT

pytestmark = [pytest.mark.slow, pytest.mark.timeout(2400)]

VEHICLES = ("vehicle-0", "vehicle-1", "vehicle-2")
DROPPING_VEHICLES = ("vehicle-3", "vehicle-4")  # the compose vehicles that drop tasks, left out
ROUNDS = 3
SETUP_TIMEOUT_S = 1800
BUILD_TIMEOUT_S = 1200
ROUNDS_TIMEOUT_S = 600
SCRAPE_TIMEOUT_S = 60  # a few of deploy/prometheus/prometheus.yml's 5 s scrape intervals
NO_ENGINE_EXIT_CODE = 3  # deploy/ci-docker.sh: no Docker engine can run here


@dataclass(frozen=True)
class Federation:
    project: str
    compose: list[str]
    environment: dict[str, str]
    metrics_port: int
    prometheus_port: int

    def run(self, *args: str, timeout_s: float = 300, check: bool = True) -> subprocess.CompletedProcess[str]:
        result = subprocess.run(
            [*self.compose, "-p", self.project, *args], env=self.environment, cwd=REPO_ROOT, capture_output=True,
            text=True, timeout=timeout_s,
        )
        if check and result.returncode != 0:
            raise AssertionError(f"compose {' '.join(args)} failed:\n{result.stdout[-3000:]}\n{result.stderr[-3000:]}")
        return result

    def logs(self, *services: str) -> str:
        return self.run("logs", "--no-color", *services).stdout

    def fedvru(self, *args: str, timeout_s: float = 300) -> subprocess.CompletedProcess[str]:
        result = subprocess.run(
            [sys.executable, "-m", "fedvru.common.cli", *args], env=self.environment, capture_output=True, text=True,
            timeout=timeout_s,
        )
        assert result.returncode == 0, result.stdout + result.stderr
        return result


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return int(probe.getsockname()[1])


def compose_command() -> list[str] | None:
    """Compose v2 (the docker plugin) where there is one, else v1's docker-compose."""
    if shutil.which("docker") and subprocess.run(["docker", "compose", "version"], capture_output=True).returncode == 0:
        return ["docker", "compose"]
    if shutil.which("docker-compose"):
        return ["docker-compose"]
    return None


@pytest.fixture(scope="module")
def docker_ready() -> list[str]:
    setup = subprocess.run(
        ["bash", str(REPO_ROOT / "deploy" / "ci-docker.sh")], capture_output=True, text=True, timeout=SETUP_TIMEOUT_S
    )
    if setup.returncode == NO_ENGINE_EXIT_CODE:
        pytest.skip(setup.stderr.strip().splitlines()[-1])
    assert setup.returncode == 0, setup.stdout[-3000:] + setup.stderr[-3000:]
    command = compose_command()
    assert command is not None, "deploy/ci-docker.sh left no Compose behind"
    return command


@pytest.fixture(scope="module")
def federation(docker_ready: list[str]) -> Iterator[Federation]:
    project = f"fedvru-e2e-{os.getpid()}"
    environment = {
        **os.environ,
        # the image, built from this tree without network (deploy/ci-docker.sh prepared both)
        "FEDVRU_TAG": "e2e",
        "FEDVRU_BASE_IMAGE": "fedvru-base:bookworm",
        "FEDVRU_WHEELS_DIR": "build/docker-wheels",
        "FEDVRU_OFFLINE": "1",
        # a small model and no end, so that rounds take about a second and the endpoint stays
        "FEDVRU_NUM_ROUNDS": "0",
        "FEDVRU_MIN_AVAILABLE_CLIENTS": str(len(VEHICLES)),
        "FEDVRU_MODEL_HPARAMS_JSON": '{"hidden_dim": 16, "embedding_dim": 8}',
        # loopback only, on ports nobody else uses
        "FEDVRU_GRPC_BIND": "127.0.0.1",
        "FEDVRU_GRPC_HOST_PORT": str(free_port()),
        "FEDVRU_METRICS_HOST_PORT": str(free_port()),
        "FEDVRU_PROMETHEUS_HOST_PORT": str(free_port()),
    }
    federation = Federation(
        project, docker_ready, environment, int(environment["FEDVRU_METRICS_HOST_PORT"]),
        int(environment["FEDVRU_PROMETHEUS_HOST_PORT"]),
    )
    try:
        federation.run("build", "server", "prometheus", timeout_s=BUILD_TIMEOUT_S)
        # no services named: a pull of anything a plain `up` starts would fail here, where no registry answers
        left_out = [flag for name in DROPPING_VEHICLES for flag in ("--scale", f"{name}=0")]
        federation.run("up", "-d", *left_out, timeout_s=600)
        yield federation
    finally:
        subprocess.run(
            [sys.executable, "-m", "fedvru.common.cli", "fleet", "down", "--fleet", f"{project}-fleet"],
            env=environment, capture_output=True, timeout=120,
        )
        federation.run("down", "--volumes", "--remove-orphans", timeout_s=300, check=False)


def scrape(port: int) -> dict[str, float]:
    """Every sample of the metrics page, labelled ones summed over their labels."""
    text = urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=5).read().decode()
    values: dict[str, float] = {}
    for family in text_string_to_metric_families(text):
        for sample in family.samples:
            values[sample.name] = values.get(sample.name, 0.0) + sample.value
    return values


def wait_for(
    federation: Federation, condition: Callable[[dict[str, float]], bool], what: str, timeout_s: float = ROUNDS_TIMEOUT_S
) -> dict[str, float]:
    deadline = time.monotonic() + timeout_s
    metrics: dict[str, float] = {}
    while time.monotonic() < deadline:
        try:
            metrics = scrape(federation.metrics_port)
        except OSError:  # the server is (re)starting
            metrics = {}
        if metrics and condition(metrics):
            return metrics
        time.sleep(0.5)
    raise AssertionError(f"timed out waiting for {what}; last metrics {metrics}\n{federation.logs('server')[-4000:]}")


def test_compose_federation_trains_with_all_three_vehicles_over_tls(federation: Federation) -> None:
    metrics = wait_for(federation, lambda m: m["fedvru_rounds_completed_total"] >= ROUNDS, f"{ROUNDS} rounds")
    completed = metrics["fedvru_rounds_completed_total"]
    participants = len(VEHICLES)
    assert metrics["fedvru_rounds_failed_total"] == 0
    assert metrics["fedvru_stragglers_total"] == 0
    assert metrics.get("fedvru_updates_rejected_total", 0.0) == 0
    assert metrics.get("fedvru_requests_rejected_total", 0.0) == 0  # every vehicle's token was accepted
    # every completed round took one update from each vehicle; the open one may hold some already
    assert participants * completed <= metrics["fedvru_updates_accepted_total"] < participants * (completed + 1)
    assert metrics["fedvru_clients_connected"] == participants
    assert metrics["fedvru_bytes_up_total"] > 0 and metrics["fedvru_bytes_down_total"] > 0
    assert metrics["fedvru_eval_ade_meters"] > 0 and metrics["fedvru_model_version"] >= completed

    server_log = federation.logs("server")
    assert "(TLS, vehicles authenticated by tokens;" in server_log
    for round_number in range(1, ROUNDS + 1):
        assert re.search(rf"round {round_number} closed: {participants}/{participants} updates", server_log), server_log
    (server_id,) = federation.run("ps", "-q", "server").stdout.split()
    health = subprocess.run(["docker", "inspect", "--format", "{{.State.Health.Status}}", server_id], capture_output=True, text=True)
    assert health.stdout.strip() == "healthy", health.stdout + health.stderr
    token = federation.run("exec", "-T", "server", "cat", "/var/lib/fedvru/pki/vehicles/vehicle-0/token").stdout.strip()
    assert len(token) > 20 and token not in federation.logs()


def prometheus_query(port: int, promql: str) -> list[dict[str, Any]]:
    url = f"http://127.0.0.1:{port}/api/v1/query?" + urllib.parse.urlencode({"query": promql})
    return json.loads(urllib.request.urlopen(url, timeout=5).read())["data"]["result"]


def test_prometheus_built_here_scrapes_the_server_and_loads_the_alerts(federation: Federation) -> None:
    deadline = time.monotonic() + SCRAPE_TIMEOUT_S
    rounds: list[dict[str, Any]] = []
    while time.monotonic() < deadline and not rounds:
        try:
            rounds = prometheus_query(federation.prometheus_port, f"fedvru_rounds_completed_total >= {ROUNDS}")
        except OSError:  # not answering yet
            pass
        time.sleep(1)
    assert rounds, federation.logs("prometheus")[-3000:]
    (sample,) = rounds
    assert sample["metric"]["job"] == "fedvru-server" and sample["metric"]["federation"] == "compose"
    (up,) = prometheus_query(federation.prometheus_port, 'up{job="fedvru-server"}')
    assert up["value"][1] == "1"
    url = f"http://127.0.0.1:{federation.prometheus_port}/api/v1/rules"
    groups = json.loads(urllib.request.urlopen(url, timeout=5).read())["data"]["groups"]
    rules = [rule for group in groups for rule in group["rules"]]
    assert rules and all(rule["health"] != "err" for rule in rules)


def test_fleet_adds_a_vehicle_and_chaos_kills_and_restarts_vehicles(federation: Federation) -> None:
    fleet = f"{federation.project}-fleet"
    started = federation.fedvru("fleet", "up", "--clients", "1", "--fleet", fleet, "--max-cpus", "0.5", "--dropout", "0")
    assert f"{fleet}-vehicle-{len(VEHICLES)}" in started.stdout  # the first index no compose vehicle holds
    wait_for(federation, lambda m: m["fedvru_clients_connected"] == len(VEHICLES) + 1, "the fleet vehicle to connect")
    chaos = federation.fedvru(
        "fleet", "chaos", "--rate", "20", "--duration-s", "15", "--downtime-s", "3", "--project", federation.project,
        "--seed", "7",
    )
    summary = re.search(r"chaos: (\d+) kills, (\d+) restarts", chaos.stdout)
    assert summary is not None, chaos.stdout
    assert int(summary[1]) >= 1 and int(summary[2]) == int(summary[1])
    after_chaos = scrape(federation.metrics_port)["fedvru_rounds_completed_total"]
    wait_for(
        federation,
        lambda m: m["fedvru_rounds_completed_total"] >= after_chaos + 2 and m["fedvru_clients_connected"] == len(VEHICLES) + 1,
        "rounds with every vehicle back after the chaos",
    )
