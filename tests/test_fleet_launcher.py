"""``fedvru fleet``'s decisions without a Docker engine: vehicle plans, server discovery, chaos schedule.

The same commands run against a real engine in tests/test_docker_e2e.py.
"""

from __future__ import annotations

import random
from dataclasses import dataclass, field
from typing import Any

import pytest

from fedvru.client.config import ClientConfig
from fedvru.client.fleet import (
    PKI_DIR,
    ChaosPlan,
    FleetError,
    ServerTarget,
    plan_vehicles,
    run_chaos,
    server_target,
    used_vehicle_indices,
    vehicle_environment,
)
from fedvru.common.cli import build_parser
from fedvru.common.config import load_config


@dataclass
class FakeContainer:
    """The attributes of a Docker SDK container that fleet reads, and a log of what was done to it."""

    name: str
    env: dict[str, str] = field(default_factory=dict)
    labels: dict[str, str] = field(default_factory=dict)
    mounts: list[dict[str, str]] = field(default_factory=list)
    networks: tuple[str, ...] = ("fedvru_default",)
    running: bool = True
    actions: list[str] = field(default_factory=list)

    @property
    def attrs(self) -> dict[str, Any]:
        return {
            "Config": {"Env": [f"{k}={v}" for k, v in self.env.items()], "Image": "fedvru:dev"},
            "NetworkSettings": {"Networks": {network: {} for network in self.networks}},
            "Mounts": self.mounts,
        }

    def kill(self) -> None:
        assert self.running, f"{self.name} killed twice"
        self.running = False
        self.actions.append("kill")

    def start(self) -> None:
        assert not self.running, f"{self.name} started while running"
        self.running = True
        self.actions.append("start")


class FakeClock:
    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now

    def sleep(self, seconds: float) -> None:
        self.now += max(seconds, 0.01)


def test_plan_spreads_cpus_down_and_slowdowns_up() -> None:
    specs = plan_vehicles(3, 5, max_cpus=1.0, min_cpus=0.25, max_slowdown=3.0, dropout_probability=0.1)
    assert [s.index for s in specs] == [5, 6, 7]
    assert [s.cpus for s in specs] == [1.0, 0.625, 0.25]
    assert [s.slowdown for s in specs] == [1.0, 2.0, 3.0]
    (single,) = plan_vehicles(1, 0, 1.0, 0.25, 3.0, 0.0)
    assert single.cpus == 1.0 and single.slowdown == 1.0
    with pytest.raises(FleetError):
        plan_vehicles(2, 0, 0.25, 1.0, 3.0, 0.0)


def test_server_discovery_reads_network_port_and_pki_volume() -> None:
    server = FakeContainer(
        "proj_server_1",
        env={"FEDVRU_LISTEN_ADDRESS": "0.0.0.0:50051", "FEDVRU_TLS_CERT_FILE": f"{PKI_DIR}/server.pem"},
        labels={"com.docker.compose.service": "server", "com.docker.compose.project": "proj"},
        mounts=[{"Destination": PKI_DIR, "Type": "volume", "Name": "proj_pki", "Source": "/var/lib/docker/volumes/proj_pki"}],
    )
    target = server_target(server)
    assert target == ServerTarget("proj_server_1", "fedvru:dev", "fedvru_default", "server:50051", "proj_pki", "proj")
    no_pki = FakeContainer("s", env={"FEDVRU_TLS_CERT_FILE": "/elsewhere/server.pem"})
    with pytest.raises(FleetError, match="--pki-volume"):
        server_target(no_pki)
    plaintext = server_target(FakeContainer("plain", env={"FEDVRU_INSECURE": "true"}))
    assert plaintext.pki_source is None and plaintext.address == "plain:50051"


def test_new_vehicles_start_after_every_index_in_use() -> None:
    running = [
        FakeContainer("v0", env={"FEDVRU_SHARD_INDEX": "0"}),
        FakeContainer("v1", labels={"fedvru.slot": "3"}),
        FakeContainer("scaled", env={"FEDVRU_SLOT_FIRST": "5", "FEDVRU_NUM_SHARDS": "8"}),
    ]
    assert used_vehicle_indices(running) == {0, 3, 5, 6, 7}


def test_vehicle_environment_is_a_valid_client_config() -> None:
    (spec,) = plan_vehicles(1, 6, 1.0, 0.5, 2.0, 0.2)
    tls = ServerTarget("s", "fedvru:dev", "net", "server:50051", "pki", None)
    environment = vehicle_environment(spec, tls, 7, None, None)
    config = load_config(ClientConfig, environ=environment)
    assert (config.shard_index, config.num_shards, config.dropout_probability) == (6, 7, 0.2)
    assert str(config.token_file) == f"{PKI_DIR}/vehicles/vehicle-6/token" and config.tls_ca_file is not None
    plaintext = ServerTarget("s", "fedvru:dev", "net", "s:50051", None, None)
    assert load_config(ClientConfig, environ=vehicle_environment(spec, plaintext, 7, None, None)).insecure


def test_chaos_kills_at_the_rate_for_the_duration_and_restarts_everything() -> None:
    fleet = [FakeContainer(f"vehicle-{i}") for i in range(4)]
    clock = FakeClock()
    plan = ChaosPlan(kills_per_minute=30, duration_s=60, downtime_s=5)
    report = run_chaos(plan, lambda: [c for c in fleet if c.running], random.Random(3), clock, clock.sleep)
    assert 15 <= len(report.killed) <= 50  # 30 expected
    assert sorted(report.killed) == sorted(report.restarted)
    assert all(c.running for c in fleet)  # nothing is left down
    assert all(c.actions == ["kill", "start"] * (len(c.actions) // 2) for c in fleet)
    assert 60 <= clock.now < 62


def test_chaos_never_kills_a_container_that_is_still_down() -> None:
    lone = FakeContainer("vehicle-0")
    clock = FakeClock()
    report = run_chaos(ChaosPlan(600, 10, 4), lambda: [lone] if lone.running else [], random.Random(0), clock, clock.sleep)
    assert 1 <= len(report.killed) <= 3 and lone.running  # at most one kill per downtime window


def test_chaos_plan_is_bounded() -> None:
    with pytest.raises(FleetError):
        ChaosPlan(kills_per_minute=6, duration_s=0, downtime_s=1)


def test_fleet_is_a_fedvru_command() -> None:
    args = build_parser("fleet").parse_args(["fleet", "chaos", "--rate", "3", "--duration-s", "10", "--include-server"])
    assert (args.fleet_action, args.rate, args.duration_s, args.include_server) == ("chaos", 3.0, 10.0, True)
