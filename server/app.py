"""Assembles and runs one aggregation server: store, strategy, service, gRPC, health, metrics.

Security is decided here, from the settings: TLS (optionally mutual) on the listening port and
the vehicle authenticator handed to the transport. ``ServerConfig`` already refused a server
without TLS or without vehicle authentication unless ``insecure`` was set explicitly.
"""

from __future__ import annotations

import logging
import threading
import time
from concurrent import futures
from dataclasses import dataclass
from pathlib import Path

import grpc
import torch
from grpc_health.v1 import health, health_pb2, health_pb2_grpc
from prometheus_client import start_http_server

from fedvru.common.models import build_model
from fedvru.proto import federation_pb2_grpc
from fedvru.server.auth import TokenRegistry, VehicleAuthenticator
from fedvru.server.config import ServerConfig
from fedvru.server.service import FederationService
from fedvru.server.store import StateStore
from fedvru.server.strategy import ClientFitSettings, build_strategy
from fedvru.server.telemetry import ServerTelemetry
from fedvru.server.transport import FederationServicer, MalformedRequestInterceptor

log = logging.getLogger(__name__)

SERVICE_NAME = "fedvru.v1.Federation"
GRPC_MESSAGE_LIMIT_BYTES = 16 << 20


def fit_settings(config: ServerConfig) -> ClientFitSettings:
    return ClientFitSettings(
        proximal_mu=config.proximal_mu,
        local_epochs=config.local_epochs,
        batch_size=config.batch_size,
        learning_rate=config.learning_rate,
        update_encoding=config.update_encoding,
        topk_fraction=config.topk_fraction,
        update_kind=config.update_kind,
    )


def create_service(config: ServerConfig, telemetry: ServerTelemetry) -> FederationService:
    """Open (or create) the run in ``config.state_dir`` and build the service on it."""
    store = StateStore(config.state_dir)
    torch.manual_seed(config.seed)
    initial = build_model(config.model, config.model_hparams)
    store.initialize(config.model, config.model_hparams_json, {k: v.detach() for k, v in initial.state_dict().items()})
    strategy = build_strategy(
        config.strategy, fit_settings(config), config.server_learning_rate, config.server_momentum, config.eval_every
    )
    return FederationService(config, store, strategy, telemetry)


def _read_pem(path: Path, what: str) -> bytes:
    try:
        data = path.read_bytes()
    except OSError as error:
        raise FileNotFoundError(f"cannot read the {what} {path}: {error.strerror}") from None
    if b"-----BEGIN " not in data:
        raise ValueError(f"the {what} {path} is not PEM")
    return data


def server_credentials(config: ServerConfig) -> grpc.ServerCredentials | None:
    """TLS credentials of the listening port; None (plaintext) only for a server started with ``insecure``."""
    if config.tls_cert_file is None or config.tls_key_file is None:
        return None
    client_ca = (
        _read_pem(config.tls_client_ca_file, "client CA (tls_client_ca_file)") if config.tls_client_ca_file else None
    )
    key = _read_pem(config.tls_key_file, "TLS key (tls_key_file)")
    chain = _read_pem(config.tls_cert_file, "TLS certificate (tls_cert_file)")
    # gRPC asks for client certificates only when it requires them, so mutual TLS means "required".
    return grpc.ssl_server_credentials([(key, chain)], root_certificates=client_ca, require_client_auth=client_ca is not None)


def vehicle_authenticator(config: ServerConfig) -> VehicleAuthenticator | None:
    """None admits anybody: only a server started with ``insecure`` and neither tokens nor mutual TLS."""
    if not config.authenticates_vehicles:
        return None
    tokens = TokenRegistry(config.tokens_file) if config.tokens_file is not None else None
    return VehicleAuthenticator(tokens, certificates=config.tls_client_ca_file is not None)


def _security_summary(config: ServerConfig) -> str:
    transport = "plaintext (insecure)" if config.tls_cert_file is None else "mutual TLS" if config.tls_client_ca_file else "TLS"
    methods = [name for name, on in (("tokens", config.tokens_file), ("certificates", config.tls_client_ca_file)) if on]
    return f"{transport}, vehicles authenticated by {' and '.join(methods) or 'nothing (insecure)'}"


def _listen(grpc_server: grpc.Server, address: str, credentials: grpc.ServerCredentials | None) -> int:
    """Add the listening port; gRPC reports a key that does not fit its certificate only here, and vaguely."""
    try:
        if credentials is None:
            port = grpc_server.add_insecure_port(address)
        else:
            port = grpc_server.add_secure_port(address, credentials)
    except RuntimeError as error:
        hint = " (with TLS: is tls_key_file the key of tls_cert_file?)" if credentials is not None else ""
        raise OSError(f"cannot listen on {address}: {error}{hint}") from None
    if port == 0:
        raise OSError(f"cannot listen on {address}")
    return port


@dataclass
class RunningServer:
    """Handles of a started server, for ``stop()`` and for tests that run it in process."""

    config: ServerConfig
    service: FederationService
    telemetry: ServerTelemetry
    grpc_server: grpc.Server
    port: int
    metrics_port: int
    stop_event: threading.Event
    driver: threading.Thread
    _metrics_http: object | None

    def wait_finished(self, timeout_s: float | None = None) -> bool:
        self.driver.join(timeout_s)
        return not self.driver.is_alive()

    def stop(self, grace_s: float = 1.0) -> None:
        self.stop_event.set()
        self.service.wake_all()
        self.driver.join()
        self.grpc_server.stop(grace_s).wait()
        if self._metrics_http is not None:
            self._metrics_http.shutdown()  # type: ignore[attr-defined]


def start_server(config: ServerConfig) -> RunningServer:
    credentials = server_credentials(config)
    authenticator = vehicle_authenticator(config)
    if credentials is None or authenticator is None:
        log.warning("insecure server (explicitly allowed): %s", _security_summary(config))
    telemetry = ServerTelemetry()
    service = create_service(config, telemetry)
    grpc_server = grpc.server(
        futures.ThreadPoolExecutor(max_workers=config.grpc_workers, thread_name_prefix="fedvru-rpc"),
        interceptors=[MalformedRequestInterceptor()],
        options=[
            ("grpc.max_receive_message_length", max(GRPC_MESSAGE_LIMIT_BYTES, 2 * config.max_chunk_bytes)),
            ("grpc.max_send_message_length", max(GRPC_MESSAGE_LIMIT_BYTES, 2 * config.chunk_bytes)),
        ],
    )
    federation_pb2_grpc.add_FederationServicer_to_server(
        FederationServicer(service, telemetry, authenticator), grpc_server
    )
    health_servicer = health.HealthServicer()
    health_pb2_grpc.add_HealthServicer_to_server(health_servicer, grpc_server)
    port = _listen(grpc_server, config.listen_address, credentials)
    grpc_server.start()
    for name in ("", SERVICE_NAME):
        health_servicer.set(name, health_pb2.HealthCheckResponse.SERVING)
    metrics_http = None
    metrics_port = 0
    if config.metrics_port:
        metrics_http, _ = start_http_server(config.metrics_port, addr=config.metrics_address, registry=telemetry.registry)
        metrics_port = metrics_http.server_port
    stop_event = threading.Event()
    driver = threading.Thread(target=service.run, args=(stop_event,), name="fedvru-rounds", daemon=True)
    driver.start()
    log.info(
        "serving %s on port %d (%s; metrics on %s), state in %s, %d/%s rounds done",
        SERVICE_NAME, port, _security_summary(config), metrics_port or "-", config.state_dir, service.completed_rounds,
        config.num_rounds or "inf",
    )
    return RunningServer(config, service, telemetry, grpc_server, port, metrics_port, stop_event, driver, metrics_http)


def serve(config: ServerConfig) -> int:
    """Run until the configured rounds are done (then let clients learn it) or until interrupted."""
    server = start_server(config)
    try:
        while not server.wait_finished(1.0):
            pass
        linger_until = time.monotonic() + config.max_long_poll_s + 2.0
        while time.monotonic() < linger_until and not server.service.all_connected_told_finished():
            time.sleep(0.2)
        log.info("federation finished after %d rounds", server.service.completed_rounds)
    except KeyboardInterrupt:
        log.info("interrupted; state is kept in %s", config.state_dir)
    finally:
        server.stop()
    return 0
