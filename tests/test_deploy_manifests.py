"""Deployment files agree with each other and with the code: compose, Kubernetes, Prometheus, Grafana.

No Docker engine is needed. Settings in the manifests are fed to the real ``ServerConfig`` and
``ClientConfig``; what a plain ``docker compose up`` starts is built from this repository, and
whatever needs an image registry is behind a profile the README names; every metric the dashboard and the alerts name is checked against what an
in-process server really exports; the image's health probe and the compose slot script run for
real; Debian's Prometheus, when installed, scrapes a server with the project's scrape config.
"""

from __future__ import annotations

import dataclasses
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
from pathlib import Path
from typing import Any

import pytest
import yaml
from prometheus_client.parser import text_string_to_metric_families

from conftest import REPO_ROOT
from fedvru.client.config import ClientConfig
from fedvru.common.config import load_config
from fedvru.server.app import RunningServer
from fedvru.server.config import ServerConfig
from fedvru.server.devcerts import generate_dev_pki

pytestmark = pytest.mark.timeout(120)

DEPLOY = REPO_ROOT / "deploy"
COMPOSE_FILE = REPO_ROOT / "docker-compose.yml"
README = REPO_ROOT / "README.md"
K8S = DEPLOY / "k8s"
PROMETHEUS_DIR = DEPLOY / "prometheus"
GRAFANA = DEPLOY / "grafana"
VEHICLES = [f"vehicle-{index}" for index in range(5)]
# Variables of deploy/vehicle-slot.sh, not settings of the client.
SLOT_SCRIPT_VARIABLES = {"FEDVRU_SLOT_FIRST", "FEDVRU_FLEET_DIR", "FEDVRU_VEHICLE_PKI_DIR"}
INTERPOLATION = re.compile(r"\$\{(\w+)(?::-([^}]*))?\}")
METRIC_NAME = re.compile(r"\bfedvru_[a-z0-9_]+\b")
BUILD_ARGUMENT = re.compile(r"\$\{?(\w+)")
GRPC_PORT, METRICS_PORT = 50051, 9100


def interpolate(value: object, environ: dict[str, str] | None = None) -> str:
    """What Compose makes of ``${VAR:-default}`` with the given (default: an empty) environment."""
    environ = environ or {}
    return INTERPOLATION.sub(lambda m: environ.get(m.group(1)) or (m.group(2) or ""), str(value))


def settings_environment(environment: dict[str, Any], environ: dict[str, str] | None = None) -> dict[str, str]:
    """The FEDVRU_* variables a container gets, after interpolation, unset ones left out."""
    return {k: interpolate(v, environ) for k, v in environment.items() if k.startswith("FEDVRU_") and v is not None}


def setting_names(cls: type) -> set[str]:
    return {f"FEDVRU_{field.name.upper()}" for field in dataclasses.fields(cls)}


@pytest.fixture(scope="module")
def compose() -> dict[str, Any]:
    return yaml.safe_load(COMPOSE_FILE.read_text())


@pytest.fixture(scope="module")
def k8s() -> dict[tuple[str, str], dict[str, Any]]:
    """Every Kubernetes object of the kustomization's resources, by (kind, name)."""
    kustomization = yaml.safe_load((K8S / "kustomization.yaml").read_text())
    objects = {}
    for resource in kustomization["resources"]:
        for document in yaml.safe_load_all((K8S / resource).read_text()):
            objects[(document["kind"], document["metadata"]["name"])] = document
    return objects


def k8s_environment(container: dict[str, Any], shard_index: int = 0) -> dict[str, str]:
    values = {}
    for entry in container["env"]:
        value = entry.get("value")
        if value is None:  # the completion index, from the pod's annotation
            assert "job-completion-index" in entry["valueFrom"]["fieldRef"]["fieldPath"]
            value = str(shard_index)
        values[entry["name"]] = value.replace("$(FEDVRU_SHARD_INDEX)", str(shard_index))
    return values


def pod_container(k8s: dict[tuple[str, str], dict[str, Any]], kind: str, name: str) -> dict[str, Any]:
    (container,) = k8s[(kind, name)]["spec"]["template"]["spec"]["containers"]
    return container


# -- compose ----------------------------------------------------------------------------------


def test_compose_services_volumes_and_health(compose: dict[str, Any]) -> None:
    services = compose["services"]
    assert {"pki", "server", *VEHICLES, "vehicle", "prometheus", "grafana"} <= services.keys()
    server = services["server"]
    assert "state:/var/lib/fedvru/state" in server["volumes"] and "state" in compose["volumes"]
    published = [interpolate(port) for port in server["ports"]]
    assert f"127.0.0.1:{METRICS_PORT}:{METRICS_PORT}" in published and any(p.endswith(f":{GRPC_PORT}") for p in published)
    assert server["healthcheck"]["test"] == ["CMD", "python", "/opt/fedvru/deploy/healthcheck.py"]
    assert server["depends_on"]["pki"]["condition"] == "service_completed_successfully"
    for name in [*VEHICLES, "vehicle"]:
        assert services[name]["depends_on"]["server"]["condition"] == "service_healthy"
        assert services[name]["healthcheck"] == {"disable": True}
    images = {interpolate(s["image"]) for n, s in services.items() if n not in ("prometheus", "grafana")}
    assert images == {"fedvru:dev"}
    assert "profiles" in services["vehicle"] and "profiles" not in services["vehicle-0"]


def build_arguments(service: dict[str, Any]) -> dict[str, str]:
    return dict(argument.split("=", 1) for argument in service["build"]["args"])


def assert_builds_on_its_arguments_alone(dockerfile: Path, arguments: dict[str, str]) -> None:
    """Every FROM names an earlier stage or build arguments that compose passes, never an image of its own."""
    stages: set[str] = set()
    for line in dockerfile.read_text().splitlines():
        words = line.split()
        if not words or words[0].upper() != "FROM":
            continue
        base = words[1]
        assert base in stages or base.startswith("${"), f"{dockerfile}: {line}"
        assert set(BUILD_ARGUMENT.findall(base)) <= arguments.keys(), f"{dockerfile}: {line}"
        if len(words) == 4 and words[2].upper() == "AS":
            stages.add(words[3])


def test_a_plain_up_pulls_nothing_and_the_readme_names_what_needs_a_registry(compose: dict[str, Any]) -> None:
    """Offline, ``docker compose up`` works once the base image is local; the rest waits behind a named profile."""
    deployment = README.read_text().split("\n## Deployment", 1)[1].split("\n## ", 1)[0]
    services = compose["services"]
    for name, service in services.items():
        if "build" not in service:
            assert "profiles" in service, f"a plain up pulls {name} from a registry"
            (profile,) = service["profiles"]
            assert f"--profile {profile}" in deployment and name in deployment.lower(), name
        elif "profiles" not in service:
            context = REPO_ROOT / service["build"]["context"]
            dockerfile = context / service["build"].get("dockerfile", "Dockerfile")
            assert_builds_on_its_arguments_alone(dockerfile, build_arguments(service))
    assert "grafana" in services and "build" not in services["grafana"]
    # one local base image serves every build
    assert build_arguments(services["prometheus"])["BASE_IMAGE"] == build_arguments(services["server"])["BASE_IMAGE"]


def test_compose_settings_are_accepted_by_the_real_configs(compose: dict[str, Any]) -> None:
    services = compose["services"]
    server_env = settings_environment(services["server"]["environment"])
    assert server_env.keys() <= setting_names(ServerConfig)
    config = load_config(ServerConfig, environ=server_env)
    assert config.tls_cert_file is not None and config.tokens_file is not None and not config.insecure
    for name in [*VEHICLES, "vehicle"]:
        # extra vehicles need a fleet larger than the five fixed ones
        environment = settings_environment(services[name]["environment"], {"FEDVRU_FLEET_SIZE": "9"})
        assert environment.keys() - SLOT_SCRIPT_VARIABLES <= setting_names(ClientConfig), name
        if name == "vehicle":  # deploy/vehicle-slot.sh sets the shard and the token
            environment |= {"FEDVRU_SHARD_INDEX": environment["FEDVRU_SLOT_FIRST"], "FEDVRU_TOKEN_FILE": "/t"}
        client = load_config(ClientConfig, environ={k: v for k, v in environment.items() if k not in SLOT_SCRIPT_VARIABLES})
        assert client.tls_ca_file is not None and not client.insecure and client.server_address == "server:50051"


def test_five_vehicles_hold_their_own_shard_token_cpu_and_dropout(compose: dict[str, Any]) -> None:
    services = compose["services"]
    environments = [settings_environment(services[name]["environment"]) for name in VEHICLES]
    assert [int(e["FEDVRU_SHARD_INDEX"]) for e in environments] == list(range(5))
    assert {e["FEDVRU_NUM_SHARDS"] for e in environments} == {"5"}
    assert [e["FEDVRU_TOKEN_FILE"] for e in environments] == [f"/var/lib/fedvru/pki/vehicles/{n}/token" for n in VEHICLES]
    assert len({services[name]["cpus"] for name in VEHICLES}) >= 4
    dropouts = [float(e.get("FEDVRU_DROPOUT_PROBABILITY", "0")) for e in environments]
    assert dropouts[:3] == [0.0, 0.0, 0.0] and min(dropouts[3:]) > 0  # e2e runs the first three exactly
    # real ETH/UCY files instead: one variable and one volume
    ethucy = settings_environment(services["vehicle-0"]["environment"]) | {"FEDVRU_DATASET": "ethucy"}
    assert load_config(ClientConfig, environ=ethucy).data_path == Path("/data/ethucy")
    assert any(volume.endswith(":/data/ethucy:ro") for volume in services["vehicle-0"]["volumes"])


@pytest.mark.parametrize("command", [["docker-compose"], ["docker", "compose"]], ids=["compose-v1", "compose-v2"])
def test_compose_file_is_valid_for_compose(command: list[str]) -> None:
    if shutil.which(command[0]) is None:
        pytest.skip(f"{command[0]} is not installed")
    version = subprocess.run([*command, "version"], capture_output=True, text=True)
    if version.returncode != 0:
        pytest.skip(f"{' '.join(command)} is not available: {(version.stderr.strip().splitlines() or [''])[0][:200]}")
    for profile in ([], ["--profile", "scale"], ["--profile", "grafana"]):
        result = subprocess.run(
            [*command, "-f", str(COMPOSE_FILE), *profile, "config", "--quiet"], capture_output=True, text=True, cwd=REPO_ROOT
        )
        assert result.returncode == 0, result.stderr


# -- Kubernetes ---------------------------------------------------------------------------------


def test_k8s_server_matches_compose(compose: dict[str, Any], k8s: dict[tuple[str, str], dict[str, Any]]) -> None:
    compose_server = compose["services"]["server"]
    container = pod_container(k8s, "Deployment", "fedvru-server")
    assert container["image"] == interpolate(compose_server["image"])
    assert {p["containerPort"] for p in container["ports"]} == {GRPC_PORT, METRICS_PORT}
    service_ports = {p["port"] for p in k8s[("Service", "fedvru-server")]["spec"]["ports"]}
    assert service_ports == {GRPC_PORT, METRICS_PORT}
    environment = k8s_environment(container)
    assert environment.keys() == settings_environment(compose_server["environment"]).keys() - {"FEDVRU_MODEL_HPARAMS_JSON"}
    load_config(ServerConfig, environ=environment)
    annotations = k8s[("Deployment", "fedvru-server")]["spec"]["template"]["metadata"]["annotations"]
    assert annotations["prometheus.io/scrape"] == "true" and int(annotations["prometheus.io/port"]) == METRICS_PORT
    for probe in ("startupProbe", "readinessProbe", "livenessProbe"):
        assert container[probe]["exec"]["command"] == compose_server["healthcheck"]["test"][1:]
    mounts = {m["mountPath"] for m in container["volumeMounts"]}
    assert {"/var/lib/fedvru/state", "/var/lib/fedvru/pki"} <= mounts
    assert k8s[("Deployment", "fedvru-server")]["spec"]["strategy"]["type"] == "Recreate"  # one SQLite writer
    assert ("PersistentVolumeClaim", "fedvru-server-state") in k8s


def test_k8s_vehicles_are_an_indexed_job_whose_index_picks_shard_and_token(
    compose: dict[str, Any], k8s: dict[tuple[str, str], dict[str, Any]]
) -> None:
    job = k8s[("Job", "fedvru-vehicles")]
    assert job["spec"]["completionMode"] == "Indexed"
    completions = job["spec"]["completions"]
    container = pod_container(k8s, "Job", "fedvru-vehicles")
    assert container["image"] == interpolate(compose["services"]["vehicle-0"]["image"])
    compose_keys = settings_environment(compose["services"]["vehicle-0"]["environment"]).keys()
    for index in (0, completions - 1):
        environment = k8s_environment(container, index)
        assert environment.keys() == compose_keys
        config = load_config(ClientConfig, environ=environment)
        assert config.shard_index == index and config.num_shards == completions
        assert config.token_file == Path(f"/var/lib/fedvru/tokens/vehicle-{index}")
        assert config.server_address == f"fedvru-server:{GRPC_PORT}" and config.tls_ca_file is not None
    kustomization = yaml.safe_load((K8S / "kustomization.yaml").read_text())
    generated = {g["name"]: g["files"] for g in kustomization["secretGenerator"]}
    assert [f.split("=")[0] for f in generated["fedvru-vehicle-tokens"]] == [f"vehicle-{i}" for i in range(completions)]
    secret_names = {v["secret"]["secretName"] for v in job["spec"]["template"]["spec"]["volumes"] if "secret" in v}
    server_pod = k8s[("Deployment", "fedvru-server")]["spec"]["template"]["spec"]
    secret_names |= {v["secret"]["secretName"] for v in server_pod["volumes"] if "secret" in v}
    assert secret_names == generated.keys()


# -- Prometheus and Grafana -----------------------------------------------------------------------


def prometheus_expressions() -> list[str]:
    rules = yaml.safe_load((PROMETHEUS_DIR / "alerts.yml").read_text())
    return [rule["expr"] for group in rules["groups"] for rule in group["rules"]]


def dashboard() -> dict[str, Any]:
    return json.loads((GRAFANA / "dashboards" / "fedvru.json").read_text())


def dashboard_expressions() -> list[str]:
    return [t["expr"] for p in dashboard()["panels"] for t in p.get("targets", [])]


def test_prometheus_scrapes_the_compose_server(compose: dict[str, Any]) -> None:
    config = yaml.safe_load((PROMETHEUS_DIR / "prometheus.yml").read_text())
    (job,) = config["scrape_configs"]
    (static,) = job["static_configs"]
    assert static["targets"] == [f"server:{METRICS_PORT}"] and job["metrics_path"] == "/metrics"
    assert "server" in compose["services"]
    for rule_file in config["rule_files"]:
        assert (PROMETHEUS_DIR / rule_file).is_file()
    if shutil.which("promtool"):
        result = subprocess.run(["promtool", "check", "config", str(PROMETHEUS_DIR / "prometheus.yml")], capture_output=True, text=True)
        assert result.returncode == 0, result.stdout + result.stderr


def test_grafana_provisioning_points_at_the_dashboard_and_the_data_source(compose: dict[str, Any]) -> None:
    (source,) = yaml.safe_load((GRAFANA / "provisioning" / "datasources" / "prometheus.yml").read_text())["datasources"]
    assert source["url"] == "http://prometheus:9090" and "prometheus" in compose["services"]
    (provider,) = yaml.safe_load((GRAFANA / "provisioning" / "dashboards" / "fedvru.yml").read_text())["providers"]
    mounts = dict(volume.split(":")[:2] for volume in compose["services"]["grafana"]["volumes"] if volume.startswith("./"))
    assert mounts["./deploy/grafana/dashboards"] == provider["options"]["path"]
    board = dashboard()
    titles = " | ".join(panel["title"] for panel in board["panels"])
    for topic in ("Round progress", "Participation", "Stragglers", "Rejected", "Round duration", "Bytes up / down",
                  "Train loss", "ADE / FDE"):
        assert topic in titles
    for panel in board["panels"]:
        if panel["type"] != "row":
            assert panel["datasource"]["uid"] == source["uid"] and panel["targets"], panel["title"]


@pytest.fixture
def metrics_server(make_server: Callable[..., RunningServer], unused_tcp_port: int) -> RunningServer:
    return make_server(metrics_address="127.0.0.1", metrics_port=unused_tcp_port)


def exported_sample_names(metrics_port: int) -> set[str]:
    """Every series name the server's /metrics page can carry (families without samples included)."""
    text = urllib.request.urlopen(f"http://127.0.0.1:{metrics_port}/metrics", timeout=5).read().decode()
    suffixes = {"counter": ("_total", "_created"), "histogram": ("_bucket", "_sum", "_count", "_created"), "gauge": ("",)}
    return {family.name + suffix for family in text_string_to_metric_families(text) for suffix in suffixes[family.type]}


def test_every_metric_in_dashboard_and_alerts_is_exported(metrics_server: RunningServer) -> None:
    exported = exported_sample_names(metrics_server.metrics_port)
    expressions = dashboard_expressions() + prometheus_expressions()
    referenced = {name for expression in expressions for name in METRIC_NAME.findall(expression)}
    assert len(referenced) >= 15
    assert referenced <= exported, f"not exported: {sorted(referenced - exported)}"


@pytest.fixture
def prometheus_binary() -> str:
    binary = shutil.which("prometheus")
    if binary is None:
        pytest.skip("Debian's prometheus is not installed (apt-get install -y prometheus)")
    return binary


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return int(probe.getsockname()[1])


def query(port: int, promql: str) -> list[dict[str, Any]]:
    url = f"http://127.0.0.1:{port}/api/v1/query?" + urllib.parse.urlencode({"query": promql})
    reply = json.loads(urllib.request.urlopen(url, timeout=5).read())
    assert reply["status"] == "success", reply
    return reply["data"]["result"]


@pytest.fixture
def prometheus(prometheus_binary: str, metrics_server: RunningServer, tmp_path: Path) -> Iterator[int]:
    """Prometheus with the project's scrape config and rules, its target moved to the loopback server."""
    config = yaml.safe_load((PROMETHEUS_DIR / "prometheus.yml").read_text())
    config["global"]["scrape_interval"] = "1s"
    config["scrape_configs"][0]["static_configs"][0]["targets"] = [f"127.0.0.1:{metrics_server.metrics_port}"]
    shutil.copy(PROMETHEUS_DIR / "alerts.yml", tmp_path / "alerts.yml")
    (tmp_path / "prometheus.yml").write_text(yaml.safe_dump(config))
    port = free_port()
    log = (tmp_path / "prometheus.log").open("w")
    process = subprocess.Popen(
        [prometheus_binary, f"--config.file={tmp_path / 'prometheus.yml'}", f"--storage.tsdb.path={tmp_path / 'data'}",
         f"--web.listen-address=127.0.0.1:{port}"],
        stdout=log, stderr=subprocess.STDOUT,
    )
    try:
        yield port
    finally:
        process.terminate()
        process.wait(30)
        log.close()


def test_real_prometheus_scrapes_the_server_and_answers_queries(prometheus: int, tmp_path: Path) -> None:
    deadline = time.monotonic() + 60
    samples: list[dict[str, Any]] = []
    while time.monotonic() < deadline and not samples:
        try:
            samples = query(prometheus, "fedvru_round_current")
        except OSError:  # not listening yet
            pass
        time.sleep(0.5)
    assert samples, (tmp_path / "prometheus.log").read_text()[-2000:]
    (sample,) = samples
    assert sample["metric"]["job"] == "fedvru-server" and sample["metric"]["federation"] == "compose"
    assert float(sample["value"][1]) == 0.0  # no round yet
    assert query(prometheus, 'up{job="fedvru-server"}')[0]["value"][1] == "1"
    rules = json.loads(urllib.request.urlopen(f"http://127.0.0.1:{prometheus}/api/v1/rules", timeout=5).read())
    loaded = [rule for group in rules["data"]["groups"] for rule in group["rules"]]
    assert len(loaded) == len(prometheus_expressions()) and all(rule["health"] != "err" for rule in loaded)


# -- what runs inside the image ---------------------------------------------------------------


def probe(environment: dict[str, str]) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, str(DEPLOY / "healthcheck.py")], env={**os.environ, **environment}, capture_output=True,
        text=True, timeout=30,
    )


def test_health_probe_asks_the_grpc_health_service_over_tls(
    make_server: Callable[..., RunningServer], tmp_path: Path
) -> None:
    pki = generate_dev_pki(tmp_path / "pki", ["vehicle-0"], ["server"])
    server = make_server(
        insecure=False, listen_address="0.0.0.0:0", tls_cert_file=pki.server_cert_file, tls_key_file=pki.server_key_file,
        tokens_file=pki.tokens_file,
    )
    environment = {
        "FEDVRU_LISTEN_ADDRESS": f"0.0.0.0:{server.port}", "FEDVRU_TLS_CERT_FILE": str(pki.server_cert_file),
        "FEDVRU_TLS_KEY_FILE": str(pki.server_key_file), "FEDVRU_TOKENS_FILE": str(pki.tokens_file),
    }
    assert probe(environment).returncode == 0
    plaintext = probe({"FEDVRU_LISTEN_ADDRESS": f"127.0.0.1:{server.port}", "FEDVRU_INSECURE": "true"})
    assert plaintext.returncode == 1 and "unhealthy" in plaintext.stderr
    server.stop(0)
    stopped = probe(environment)
    assert stopped.returncode == 1 and "UNAVAILABLE" in stopped.stderr


def test_health_probe_of_a_plaintext_server(make_server: Callable[..., RunningServer]) -> None:
    server = make_server()
    assert probe({"FEDVRU_LISTEN_ADDRESS": f"127.0.0.1:{server.port}", "FEDVRU_INSECURE": "true"}).returncode == 0


@pytest.fixture
def fake_fedvru(tmp_path: Path) -> Path:
    """A ``fedvru`` on PATH that reports the slot it was given, then waits to be killed."""
    if shutil.which("flock") is None:
        pytest.skip("flock (util-linux) is not installed")
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    fake = bin_dir / "fedvru"
    fake.write_text('#!/bin/sh\necho "$* $FEDVRU_SHARD_INDEX $FEDVRU_STATE_DIR $FEDVRU_TOKEN_FILE"\nexec sleep 60\n')
    fake.chmod(0o755)
    return bin_dir


def test_scaled_vehicles_take_distinct_free_slots(fake_fedvru: Path, tmp_path: Path) -> None:
    environment = {
        **os.environ, "PATH": f"{fake_fedvru}:{os.environ['PATH']}", "FEDVRU_NUM_SHARDS": "4", "FEDVRU_SLOT_FIRST": "2",
        "FEDVRU_FLEET_DIR": str(tmp_path / "fleet"), "FEDVRU_VEHICLE_PKI_DIR": "/pki/vehicles",
    }
    script = str(DEPLOY / "vehicle-slot.sh")

    def replica() -> subprocess.Popen[str]:
        return subprocess.Popen([script], env=environment, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)

    def slot_line(process: subprocess.Popen[str]) -> list[str]:
        assert process.stdout is not None
        return process.stdout.readline().split()

    first, second = replica(), replica()
    try:
        by_process = {first: slot_line(first), second: slot_line(second)}
        fleet = tmp_path / "fleet"
        assert sorted(by_process.values()) == [
            ["client", "2", str(fleet / "vehicle-2"), "/pki/vehicles/vehicle-2/token"],
            ["client", "3", str(fleet / "vehicle-3"), "/pki/vehicles/vehicle-3/token"],
        ]
        full = subprocess.run([script], env=environment, capture_output=True, text=True, timeout=30)
        assert full.returncode == 1 and "all vehicle slots 2..3 are taken" in full.stderr
        first.kill()  # a crashed replica frees its slot by itself, and the next one takes it
        first.wait()
        again = replica()
        try:
            assert slot_line(again) == by_process[first]
        finally:
            again.kill()
            again.wait()
            for stream in (again.stdout, again.stderr):
                if stream is not None:
                    stream.close()
    finally:
        for process in (first, second):
            process.kill()
            process.wait()
            for stream in (process.stdout, process.stderr):
                if stream is not None:
                    stream.close()
