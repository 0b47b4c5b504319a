"""Operator mistakes at start-up: one line naming the problem, exit status 2, and nothing created.

Each case runs ``python -m fedvru.server`` (or ``fedvru.client``) as a real process on loopback
and checks its whole stderr: log lines, then the error line last, with no traceback and none of
gRPC's own log lines. A server refused for its addresses, ports, credentials or model must leave
no state folder behind, so that fixing the setting and starting again is all there is to it.
"""

from __future__ import annotations

import os
import re
import socket
import sqlite3
import subprocess
import sys
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from fedvru.common.cli import main
from fedvru.common.config import ConfigError
from fedvru.server import app
from fedvru.server.app import RunningServer, start_server
from fedvru.server.config import ServerConfig
from fedvru.server.devcerts import generate_dev_pki

from conftest import TEST_SERVER_SETTINGS

pytestmark = pytest.mark.timeout(120)

LOG_LINE = re.compile(r"^\d{4}-\d\d-\d\d \d\d:\d\d:\d\d,\d{3} (INFO|WARNING) fedvru\.")
# every start below would succeed but for the one setting a test breaks
GOOD_FLAGS = ["--insecure", "--listen-address", "127.0.0.1:0", "--metrics-port", "0"]


def run_fedvru(role: str, cwd: Path, *flags: str) -> subprocess.CompletedProcess[str]:
    """``python -m fedvru.<role>`` with no FEDVRU_* settings from the caller's environment."""
    environment = {k: v for k, v in os.environ.items() if not k.startswith("FEDVRU_")}
    return subprocess.run(
        [sys.executable, "-m", f"fedvru.{role}", *flags], cwd=cwd, env=environment, capture_output=True, text=True,
        timeout=90,
    )


def assert_one_line_error(result: subprocess.CompletedProcess[str], role: str, *expected: str) -> None:
    lines = result.stderr.splitlines()
    assert result.returncode == 2, result.stderr
    assert lines and lines[-1].startswith(f"fedvru {role}: error: "), result.stderr
    assert all(LOG_LINE.match(line) for line in lines[:-1]), result.stderr  # no traceback, no gRPC log line
    for text in expected:
        assert text in lines[-1]


@pytest.fixture
def server_in(tmp_path: Path) -> Callable[..., subprocess.CompletedProcess[str]]:
    """Run a server whose state folder is tmp_path/state, check that it was refused, and that the folder is absent."""

    def refused(*flags: str, expected: tuple[str, ...]) -> subprocess.CompletedProcess[str]:
        result = run_fedvru("server", tmp_path, *GOOD_FLAGS, "--state-dir", str(tmp_path / "state"), *flags)
        assert_one_line_error(result, "server", *expected)
        assert not (tmp_path / "state").exists()
        return result

    return refused


@pytest.fixture
def listening_port() -> Iterator[int]:
    """A loopback port some other program listens on."""
    with socket.create_server(("127.0.0.1", 0)) as listener:
        yield int(listener.getsockname()[1])


@pytest.mark.parametrize(
    ("flags", "expected"),
    [
        (["--listen-address", "127.0.0.1:notaport"], ("listen_address '127.0.0.1:notaport': port 'notaport' is not a number",)),
        (["--listen-address", "127.0.0.1:70000"], ("listen_address '127.0.0.1:70000'", "above 65535")),
        (["--listen-address", "50051"], ("listen_address '50051' is not HOST:PORT",)),
        (["--metrics-address", "127.0.0.1:9100"], ("metrics_address '127.0.0.1:9100' names a port",)),
    ],
    ids=["port-not-a-number", "port-too-large", "no-host", "metrics-address-with-port"],
)
def test_a_bad_address_is_one_line(server_in: Callable[..., object], flags: list[str], expected: tuple[str, ...]) -> None:
    server_in(*flags, expected=expected)


def test_a_busy_grpc_port_is_named_as_in_use(server_in: Callable[..., object], listening_port: int) -> None:
    server_in(
        "--listen-address", f"127.0.0.1:{listening_port}",
        expected=(f"listen_address '127.0.0.1:{listening_port}' is in use", "another fedvru server", "another port"),
    )


def test_a_busy_metrics_port_is_named_as_in_use(server_in: Callable[..., object], listening_port: int) -> None:
    server_in(
        "--metrics-port", str(listening_port), "--metrics-address", "127.0.0.1",
        expected=(f"metrics_port {listening_port} on metrics_address '127.0.0.1' is in use", "another metrics_port"),
    )


def test_a_second_server_on_the_same_port_is_refused(
    make_server: Callable[..., RunningServer], tmp_path: Path
) -> None:
    """gRPC's default SO_REUSEPORT would let both listen and split the vehicles between them."""
    first = make_server()
    second_state = tmp_path / "second"
    result = run_fedvru(
        "server", tmp_path, *GOOD_FLAGS, "--listen-address", f"127.0.0.1:{first.port}", "--state-dir", str(second_state)
    )
    assert_one_line_error(result, "server", f"listen_address '127.0.0.1:{first.port}' is in use")
    assert not second_state.exists()


def test_unreadable_tls_and_tokens_files_are_one_line(server_in: Callable[..., object], tmp_path: Path) -> None:
    pki = generate_dev_pki(tmp_path / "pki", ["vehicle-0"], ["localhost"])
    tls = ["--no-insecure", "--tls-cert-file", str(pki.server_cert_file), "--tls-key-file", str(pki.server_key_file)]
    server_in(
        *tls, "--tokens-file", str(tmp_path / "absent-tokens"),
        expected=("cannot read the vehicle tokens file (tokens_file)", "absent-tokens", "No such file or directory"),
    )
    server_in(
        "--no-insecure", "--tls-cert-file", str(tmp_path / "absent.pem"), "--tls-key-file", str(pki.server_key_file),
        "--tokens-file", str(pki.tokens_file),
        expected=("cannot read the TLS certificate (tls_cert_file)", "absent.pem"),
    )


def test_impossible_model_hyper_parameters_are_one_line(server_in: Callable[..., object]) -> None:
    server_in(
        "--model-hparams-json", '{"hidden_dim": 0}', expected=("model 'lstm-ed' with model_hparams_json", "hidden_size")
    )


def test_a_state_folder_of_an_old_schema_is_one_line(tmp_path: Path) -> None:
    state = tmp_path / "state"
    state.mkdir()
    with sqlite3.connect(state / "federation.sqlite3") as db:  # a folder from before schema versions
        db.execute("CREATE TABLE meta (key TEXT PRIMARY KEY, value TEXT NOT NULL)")
    result = run_fedvru("server", tmp_path, *GOOD_FLAGS, "--state-dir", str(state))
    assert_one_line_error(result, "server", f"state folder {state} has schema version 0", "use another state_dir")


def test_a_client_settings_mistake_is_one_line(tmp_path: Path) -> None:
    result = run_fedvru(
        "client", tmp_path, "--tls-ca-file", str(tmp_path / "ca.pem"), "--token-file", str(tmp_path / "absent-token"),
        "--state-dir", str(tmp_path / "client"),
    )
    assert_one_line_error(result, "client", "cannot read the token file (token_file)", "absent-token")


def test_a_failed_start_frees_the_grpc_port_it_had_bound(
    tmp_path: Path, listening_port: int, unused_tcp_port: int
) -> None:
    config = ServerConfig(
        **{
            **TEST_SERVER_SETTINGS, "state_dir": tmp_path / "state", "listen_address": f"127.0.0.1:{unused_tcp_port}",
            "metrics_port": listening_port,
        }
    )
    with pytest.raises(ConfigError, match=f"metrics_port {listening_port} .* is in use"):
        start_server(config)
    with socket.create_server(("127.0.0.1", unused_tcp_port)):
        pass
    assert not (tmp_path / "state").exists()


def test_a_bug_keeps_its_traceback(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    """Only the errors raised on purpose become one line; anything else must stay debuggable."""

    def broken(config: ServerConfig) -> RunningServer:
        raise RuntimeError("a bug")

    monkeypatch.setattr(app, "start_server", broken)
    with pytest.raises(RuntimeError, match="a bug"):
        main(["server", *GOOD_FLAGS, "--state-dir", str(tmp_path / "state")])
