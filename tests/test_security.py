"""TLS, vehicle tokens and mutual TLS on a real server over loopback; insecure only by explicit opt-in."""

from __future__ import annotations

import logging
import random
import threading
from collections.abc import Callable
from pathlib import Path

import grpc
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc

from fedvru.client.config import ClientConfig
from fedvru.client.connection import Backoff, FederationConnection
from fedvru.client.security import channel_security
from fedvru.common.config import ConfigError
from fedvru.common.files import atomic_write
from fedvru.server.app import RunningServer
from fedvru.server.config import ServerConfig
from fedvru.server.devcerts import DevPki, generate_dev_pki
from fedvru.proto import federation_pb2
from conftest import RawClient, metric

pytestmark = pytest.mark.timeout(60)

VEHICLES = ("vehicle-0", "vehicle-1", "vehicle-2")
REVOKED = "vehicle-2"


def revoke(pki: DevPki, vehicle_id: str) -> None:
    """Mark a vehicle revoked the way an operator would: replace the tokens file."""
    lines = pki.tokens_file.read_text().splitlines()
    lines = [line + " revoked" if line.startswith(f"{vehicle_id} ") else line for line in lines]
    atomic_write(pki.tokens_file, ("\n".join(lines) + "\n").encode())


@pytest.fixture
def pki(tmp_path: Path) -> DevPki:
    generated = generate_dev_pki(tmp_path / "pki", VEHICLES, client_certificates=True)
    revoke(generated, REVOKED)
    return generated


def token(pki: DevPki, vehicle_id: str) -> str:
    return next(v for v in pki.vehicles if v.vehicle_id == vehicle_id).token_file.read_text().strip()


def tls(pki: DevPki, bearer: str | None = None) -> grpc.ChannelCredentials:
    credentials = grpc.ssl_channel_credentials(pki.ca_file.read_bytes())
    if bearer is None:
        return credentials
    return grpc.composite_channel_credentials(credentials, grpc.access_token_call_credentials(bearer))


def mutual_tls(pki: DevPki, vehicle_id: str) -> grpc.ChannelCredentials:
    files = next(v for v in pki.vehicles if v.vehicle_id == vehicle_id)
    assert files.key_file is not None and files.cert_file is not None
    return grpc.ssl_channel_credentials(pki.ca_file.read_bytes(), files.key_file.read_bytes(), files.cert_file.read_bytes())


def tls_settings(pki: DevPki) -> dict[str, object]:
    return {"insecure": False, "tls_cert_file": pki.server_cert_file, "tls_key_file": pki.server_key_file}


@pytest.fixture
def tls_server(make_server: Callable[..., RunningServer], pki: DevPki) -> RunningServer:
    return make_server(**tls_settings(pki), tokens_file=pki.tokens_file)


def refusal(call: Callable[[], object]) -> grpc.RpcError:
    with pytest.raises(grpc.RpcError) as raised:
        call()
    return raised.value


def test_vehicle_with_its_token_registers_pulls_and_downloads_over_tls(tls_server: RunningServer, pki: DevPki) -> None:
    config = ClientConfig(
        server_address=f"localhost:{tls_server.port}", tls_ca_file=pki.ca_file, token_file=pki.vehicles[0].token_file
    )
    connection = FederationConnection(
        config.server_address, rpc_timeout_s=5, backoff=Backoff(0.1, 0.2, random.Random(0)), stop=threading.Event(),
        chunk_bytes=1 << 16, security=channel_security(config, environ={}),
    )
    try:
        registered = connection.register(federation_pb2.RegisterRequest(num_train_examples=10, domain="test"))
        assert registered.client_id == "vehicle-0"  # the token names the client, not the request
        task = connection.pull_task("vehicle-0", max_wait_s=5).task
        assert task.round == 1 and connection.download_model("vehicle-0", task.model_version)
    finally:
        connection.close()
    assert metric(tls_server, "fedvru_requests_rejected_total", method="Register", reason="missing_credentials") == 0


@pytest.mark.parametrize(
    ("bearer_of", "reason", "details"),
    [
        (lambda pki: None, "missing_credentials", "missing token"),
        (lambda pki: "not-a-token", "unknown_token", "unknown token"),
        (lambda pki: token(pki, REVOKED), "revoked", f"revoked vehicle {REVOKED}"),
    ],
    ids=["missing", "unknown", "revoked"],
)
def test_missing_unknown_and_revoked_tokens_are_refused_and_counted(
    tls_server: RunningServer,
    raw_client: Callable[..., RawClient],
    pki: DevPki,
    bearer_of: Callable[[DevPki], str | None],
    reason: str,
    details: str,
) -> None:
    client = raw_client(tls_server.port, tls(pki, bearer_of(pki)))
    error = refusal(client.register)
    assert error.code() == grpc.StatusCode.UNAUTHENTICATED and details in error.details()
    assert metric(tls_server, "fedvru_requests_rejected_total", method="Register", reason=reason) == 1


def test_credentials_are_checked_before_request_bytes(tls_server: RunningServer, pki: DevPki) -> None:
    """An unauthenticated caller learns nothing about what the server would parse."""
    with grpc.secure_channel(f"127.0.0.1:{tls_server.port}", tls(pki)) as channel:
        register = channel.unary_unary("/fedvru.v1.Federation/Register")
        error = refusal(lambda: register(b"\xff\xff garbage", timeout=5))
    assert error.code() == grpc.StatusCode.UNAUTHENTICATED
    assert metric(tls_server, "fedvru_requests_rejected_total", method="Register", reason="malformed_message") == 0


def test_revoking_a_running_vehicle_needs_no_restart(
    tls_server: RunningServer, raw_client: Callable[..., RawClient], pki: DevPki
) -> None:
    client = raw_client(tls_server.port, tls(pki, token(pki, "vehicle-0")))
    client.register()
    client.stub.Heartbeat(federation_pb2.HeartbeatRequest(client_id="vehicle-0"), timeout=5)
    revoke(pki, "vehicle-0")
    error = refusal(lambda: client.stub.Heartbeat(federation_pb2.HeartbeatRequest(client_id="vehicle-0"), timeout=5))
    assert error.code() == grpc.StatusCode.UNAUTHENTICATED and error.details() == "revoked vehicle vehicle-0"
    assert metric(tls_server, "fedvru_requests_rejected_total", method="Heartbeat", reason="revoked") == 1


def test_a_vehicle_cannot_act_as_another_client(
    tls_server: RunningServer, raw_client: Callable[..., RawClient], pki: DevPki
) -> None:
    raw_client(tls_server.port, tls(pki, token(pki, "vehicle-1"))).register()
    impostor = raw_client(tls_server.port, tls(pki, token(pki, "vehicle-0")))
    error = refusal(lambda: impostor.register(client_id="vehicle-1"))
    assert error.code() == grpc.StatusCode.PERMISSION_DENIED and "vehicle-0" in error.details()
    impostor.register()
    impostor.client_id = "vehicle-1"
    for call in (impostor.pull, lambda: impostor.download(0), lambda: impostor.upload_bytes("task", b"x")):
        assert refusal(call).code() == grpc.StatusCode.PERMISSION_DENIED
    assert metric(tls_server, "fedvru_requests_rejected_total", method="Register", reason="wrong_vehicle") == 1
    assert metric(tls_server, "fedvru_requests_rejected_total", method="UploadUpdate", reason="wrong_vehicle") == 1


def test_plaintext_client_cannot_talk_to_a_tls_server(tls_server: RunningServer, raw_client: Callable[..., RawClient]) -> None:
    assert refusal(raw_client(tls_server.port).register).code() == grpc.StatusCode.UNAVAILABLE


def test_health_is_served_over_tls_without_a_token(tls_server: RunningServer, pki: DevPki) -> None:
    with grpc.secure_channel(f"127.0.0.1:{tls_server.port}", tls(pki)) as channel:
        reply = health_pb2_grpc.HealthStub(channel).Check(health_pb2.HealthCheckRequest(service=""), timeout=5)
    assert reply.status == health_pb2.HealthCheckResponse.SERVING


def test_mutual_tls_takes_the_vehicle_id_from_the_certificate(
    make_server: Callable[..., RunningServer], raw_client: Callable[..., RawClient], pki: DevPki
) -> None:
    server = make_server(**tls_settings(pki), tls_client_ca_file=pki.ca_file, tokens_file=pki.tokens_file)
    assert raw_client(server.port, mutual_tls(pki, "vehicle-1")).register() == "vehicle-1"
    without_certificate = raw_client(server.port, tls(pki, token(pki, "vehicle-0")))
    assert refusal(without_certificate.register).code() == grpc.StatusCode.UNAVAILABLE  # the handshake needs one
    revoked = refusal(raw_client(server.port, mutual_tls(pki, REVOKED)).register)
    assert revoked.code() == grpc.StatusCode.UNAUTHENTICATED and revoked.details() == f"revoked vehicle {REVOKED}"
    mixed = grpc.composite_channel_credentials(
        mutual_tls(pki, "vehicle-1"), grpc.access_token_call_credentials(token(pki, "vehicle-0"))
    )
    assert refusal(raw_client(server.port, mixed).register).code() == grpc.StatusCode.UNAUTHENTICATED
    assert metric(server, "fedvru_requests_rejected_total", method="Register", reason="credentials_mismatch") == 1


def test_tokens_never_reach_the_logs_or_the_tokens_file(
    tls_server: RunningServer, raw_client: Callable[..., RawClient], pki: DevPki, caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.DEBUG)
    secrets = [token(pki, vehicle_id) for vehicle_id in VEHICLES]
    raw_client(tls_server.port, tls(pki, secrets[0])).register()
    for bearer in (secrets[1][:-1] + "x", secrets[2]):
        refusal(raw_client(tls_server.port, tls(pki, bearer)).register)
    impostor = raw_client(tls_server.port, tls(pki, secrets[1]))
    refusal(lambda: impostor.register(client_id="vehicle-0"))
    assert "refused Register" in caplog.text and "registered" in caplog.text  # the checks below are not vacuous
    stored = pki.tokens_file.read_text()
    for secret in secrets:
        assert secret not in caplog.text and secret[:12] not in caplog.text
        assert secret not in stored


def test_insecure_is_an_explicit_opt_in(pki: DevPki) -> None:
    with pytest.raises(ConfigError, match="TLS is required"):
        ServerConfig(tokens_file=pki.tokens_file)
    with pytest.raises(ConfigError, match="vehicle authentication is required"):
        ServerConfig(tls_cert_file=pki.server_cert_file, tls_key_file=pki.server_key_file)
    with pytest.raises(ConfigError, match="go together"):
        ServerConfig(tls_cert_file=pki.server_cert_file, tokens_file=pki.tokens_file)
    assert ServerConfig(insecure=True).tls_cert_file is None
    with pytest.raises(ConfigError, match="TLS is required"):
        ClientConfig()
    with pytest.raises(ConfigError, match="TLS is required"):
        ClientConfig(insecure=True, token_file=pki.vehicles[0].token_file)
    with pytest.raises(ConfigError, match="only sent over TLS"):
        channel_security(ClientConfig(insecure=True), environ={"FEDVRU_TOKEN": "secret"})
    assert channel_security(ClientConfig(insecure=True), environ={}) is None


def test_tokens_file_holds_hashes_only(tmp_path: Path, make_server: Callable[..., RunningServer], pki: DevPki) -> None:
    raw_tokens = tmp_path / "raw-tokens"
    raw_tokens.write_text(f"vehicle-0 {token(pki, 'vehicle-0')}\n")
    with pytest.raises(ValueError, match="line 1: the second field must be the token's SHA-256") as error:
        make_server(**tls_settings(pki), tokens_file=raw_tokens)
    assert token(pki, "vehicle-0") not in str(error.value)
