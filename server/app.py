"""Assembles and runs one aggregation server: store, strategy, service, gRPC, health, metrics.

Security is decided here, from the settings: TLS (optionally mutual) on the listening port and
the vehicle authenticator handed to the transport. ``ServerConfig`` already refused a server
without TLS or without vehicle authentication unless ``insecure`` was set explicitly.

Start-up checks everything the settings name before it creates anything: it reads the
credentials and tokens, builds the model and binds both ports, and only then opens (or creates)
the state folder. What the operator got wrong - an unreadable file, impossible hyper-parameters,
a port in use, an old state folder - is raised as a ``ConfigError`` naming the setting, which
``fedvru`` prints as one line.
"""

from __future__ import annotations

import asyncio
import errno
import gc
import logging
import math
import socket
import threading
import time
from collections.abc import Awaitable, Callable
from concurrent.futures import ThreadPoolExecutor
from contextlib import ExitStack
from dataclasses import dataclass
from pathlib import Path
from typing import TypeVar
from wsgiref.simple_server import WSGIServer

import grpc
import torch
from grpc_health.v1 import health, health_pb2, health_pb2_grpc
from prometheus_client import start_http_server

from fedvru.common.config import ConfigError
from fedvru.common.models.registry import build_model
from fedvru.proto import federation_pb2_grpc
from fedvru.server.auth import TokenRegistry, VehicleAuthenticator
from fedvru.server.config import ServerConfig
from fedvru.server.driver import RoundDriver
from fedvru.server.privacy import distributed_update_norm_bound, privacy_settings
from fedvru.server.service import FederationService
from fedvru.server.store import StateStore
from fedvru.server.strategy import ClientFitSettings, LearningRateSchedule, build_strategy
from fedvru.server.telemetry import ServerTelemetry
from fedvru.server.transport import FederationServicer, MalformedRequestInterceptor

log = logging.getLogger(__name__)

SERVICE_NAME = "fedvru.v1.Federation"
GRPC_MESSAGE_LIMIT_BYTES = 16 << 20
# Allocations between young-generation collections (CPython's default: 700). Each call of a
# thousand-vehicle fleet allocates hundreds of short-lived objects, so the default collects
# hundreds of times a second, and every tenth of those walks the middle generation too.
GC_YOUNG_THRESHOLD = 50_000


def fit_settings(config: ServerConfig) -> ClientFitSettings:
    return ClientFitSettings(
        proximal_mu=config.proximal_mu,
        proximal_mode=config.proximal_mode,
        local_epochs=config.local_epochs,
        batch_size=config.batch_size,
        learning_rate=config.learning_rate,
        update_encoding=config.update_encoding,
        topk_fraction=config.topk_fraction,
        update_kind=config.update_kind,
        client_optimizer=config.client_optimizer,
        client_optimizer_state=config.client_optimizer_state,
        topk_error_feedback=config.topk_error_feedback,
        topk_dense_max_values=config.topk_dense_max_values,
    )


def lr_schedule(config: ServerConfig) -> LearningRateSchedule:
    return LearningRateSchedule(
        config.lr_schedule, config.num_rounds, config.lr_min_fraction, config.lr_step_rounds, config.lr_step_gamma
    )


def initial_model_state(config: ServerConfig) -> dict[str, torch.Tensor]:
    """Version 0 of the run's model, seeded so that a run is reproducible."""
    torch.manual_seed(config.seed)
    try:
        model = build_model(config.model, config.model_hparams)
    except (ValueError, RuntimeError) as error:  # torch refuses impossible sizes with either
        raise ConfigError(f"model {config.model!r} with model_hparams_json {config.model_hparams_json}: {error}") from None
    return {k: v.detach() for k, v in model.state_dict().items()}


def create_service(
    config: ServerConfig, telemetry: ServerTelemetry, initial_state: dict[str, torch.Tensor]
) -> FederationService:
    """Open (or create) the run in ``config.state_dir`` and build the service on it."""
    try:
        store = StateStore(config.state_dir)
    except RuntimeError as error:  # a folder of another schema version; the message says what to do
        raise ConfigError(str(error)) from None
    except OSError as error:
        raise ConfigError(f"cannot create the state folder (state_dir) {config.state_dir}: {error.strerror}") from None
    check_distributed_noise_fits(config, initial_state)
    store.initialize(config.model, config.model_hparams_json, initial_state)
    strategy = build_strategy(
        config.strategy, fit_settings(config), config.server_learning_rate, config.server_momentum, config.eval_every,
        trim_fraction=config.trim_fraction, krum_byzantine=config.krum_byzantine, krum_select=config.krum_select,
        server_optimizer=config.server_optimizer, server_beta1=config.server_beta1, server_beta2=config.server_beta2,
        server_tau=config.server_tau, lr_schedule=lr_schedule(config),
    )
    return FederationService(config, store, strategy, telemetry)


def check_distributed_noise_fits(config: ServerConfig, model_state: dict[str, torch.Tensor]) -> None:
    """Distributed DP: every honest vehicle's noised update must pass the server's update-norm check."""
    settings = privacy_settings(config)
    if settings is None or settings.mode != "distributed":
        return
    parameter_count = sum(tensor.numel() for tensor in model_state.values() if tensor.is_floating_point())
    bound = distributed_update_norm_bound(settings, parameter_count)
    if bound > config.max_update_l2_norm:
        raise ConfigError(
            f"dp_mode distributed: a vehicle's noised update reaches an L2 norm of {bound:.1f} "
            f"(C + z*C/sqrt(min_fit_results) * (sqrt(d) + 6.5), d = {parameter_count} parameters), over "
            f"max_update_l2_norm {config.max_update_l2_norm:g}, so the server would refuse honest vehicles: "
            f"set max_update_l2_norm to at least {math.ceil(bound)}, or lower dp_noise_multiplier or dp_clip_norm"
        )


def _read_pem(path: Path, what: str) -> bytes:
    try:
        data = path.read_bytes()
    except OSError as error:
        raise ConfigError(f"cannot read the {what} {path}: {error.strerror}") from None
    if b"-----BEGIN " not in data:
        raise ConfigError(f"the {what} {path} is not PEM")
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
    try:
        tokens = TokenRegistry(config.tokens_file) if config.tokens_file is not None else None
    except OSError as error:
        raise ConfigError(f"cannot read the vehicle tokens file (tokens_file) {config.tokens_file}: {error.strerror}") from None
    return VehicleAuthenticator(tokens, certificates=config.tls_client_ca_file is not None)


def _security_summary(config: ServerConfig) -> str:
    transport = "plaintext (insecure)" if config.tls_cert_file is None else "mutual TLS" if config.tls_client_ca_file else "TLS"
    methods = [name for name, on in (("tokens", config.tokens_file), ("certificates", config.tls_client_ca_file)) if on]
    return f"{transport}, vehicles authenticated by {' and '.join(methods) or 'nothing (insecure)'}"


def _bind_error(what: str, way_out: str, error: OSError) -> ConfigError:
    """The operating system's refusal of an address, as one line naming the setting."""
    if error.errno == errno.EADDRINUSE:
        return ConfigError(f"{what} is in use (is another fedvru server already running?): {way_out}")
    return ConfigError(f"cannot listen on {what}: {error.strerror or error}")


def _check_free(address: str) -> None:
    """Bind what ``address`` resolves to and let go, as gRPC will: gRPC's own refusal does not say why."""
    host, _, port = address.rpartition(":")
    try:
        for family, _, _, _, sockaddr in socket.getaddrinfo(
            host.strip("[]"), int(port), type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE
        ):
            socket.create_server(sockaddr, family=family).close()
    except OSError as error:
        raise _bind_error(f"listen_address {address!r}", "stop it or choose another port", error) from None


def _listen(grpc_server: grpc.aio.Server, address: str, credentials: grpc.ServerCredentials | None) -> int:
    """Bind the listening port (gRPC binds here, not at start); a key that does not fit its certificate shows here too."""
    _check_free(address)
    try:
        if credentials is None:
            port = grpc_server.add_insecure_port(address)
        else:
            port = grpc_server.add_secure_port(address, credentials)
    except RuntimeError as error:
        hint = " (with TLS: is tls_key_file the key of tls_cert_file?)" if credentials is not None else ""
        raise ConfigError(f"cannot listen on listen_address {address!r}: {error}{hint}") from None
    if port == 0:
        raise ConfigError(f"cannot listen on listen_address {address!r}")
    return port


T = TypeVar("T")


class EventLoopThread:
    """An asyncio loop on a thread of its own, for the gRPC server: ``start_server`` stays a plain call."""

    def __init__(self) -> None:
        self.loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self.loop.run_forever, name="fedvru-grpc", daemon=True)
        self._thread.start()

    def run(self, coroutine: Awaitable[T]) -> T:
        return asyncio.run_coroutine_threadsafe(coroutine, self.loop).result()  # type: ignore[arg-type]

    def call(self, function: Callable[[], T]) -> T:
        """Call ``function`` on the loop's thread (gRPC's aio objects belong to their loop)."""

        async def call() -> T:
            return function()

        return self.run(call())

    def close(self) -> None:
        """Cancel what still runs on the loop (gRPC's own tasks after its server stopped), then stop it.

        Stopping a loop with tasks pending destroys them mid-flight, which asyncio reports as an
        error at exit ("Task was destroyed but it is pending").
        """

        async def cancel_the_rest() -> None:
            rest = [task for task in asyncio.all_tasks() if task is not asyncio.current_task()]
            for task in rest:
                task.cancel()
            await asyncio.gather(*rest, return_exceptions=True)
            await asyncio.get_running_loop().shutdown_asyncgens()

        if self._thread.is_alive():
            self.run(cancel_the_rest())
        self.loop.call_soon_threadsafe(self.loop.stop)
        self._thread.join()
        self.loop.close()


async def _release(grpc_server: grpc.aio.Server) -> None:
    """Free the port of a server that never served: gRPC lets a bound port go only when a started server stops."""
    await grpc_server.start()
    await grpc_server.stop(None)


async def _new_grpc_server(config: ServerConfig) -> grpc.aio.Server:
    return grpc.aio.server(
        interceptors=[MalformedRequestInterceptor()],
        options=[
            ("grpc.max_receive_message_length", max(GRPC_MESSAGE_LIMIT_BYTES, 2 * config.max_chunk_bytes)),
            ("grpc.max_send_message_length", max(GRPC_MESSAGE_LIMIT_BYTES, 2 * config.chunk_bytes)),
            # one server per port: a second one must fail to start, not share the vehicles' connections
            ("grpc.so_reuseport", 0),
            # calls not yet taken by a handler: a round's sampled vehicles call at once, so the queue must hold a round
            ("grpc.server.max_pending_requests", config.max_pending_calls),
            ("grpc.server.max_pending_requests_hard_limit", 2 * config.max_pending_calls),
        ],
    )


async def _serve_grpc(
    grpc_server: grpc.aio.Server, servicer: FederationServicer, health_servicer: health.aio.HealthServicer
) -> None:
    federation_pb2_grpc.add_FederationServicer_to_server(servicer, grpc_server)
    health_pb2_grpc.add_HealthServicer_to_server(health_servicer, grpc_server)
    await grpc_server.start()
    for name in ("", SERVICE_NAME):
        await health_servicer.set(name, health_pb2.HealthCheckResponse.SERVING)


def _serve_metrics(config: ServerConfig, telemetry: ServerTelemetry) -> WSGIServer | None:
    """The Prometheus endpoint, or None where ``metrics_port`` is 0."""
    if not config.metrics_port:
        return None
    try:
        metrics_http, _ = start_http_server(config.metrics_port, addr=config.metrics_address, registry=telemetry.registry)
    except OSError as error:
        raise _bind_error(
            f"metrics_port {config.metrics_port} on metrics_address {config.metrics_address!r}",
            "stop it, choose another metrics_port, or set metrics_port to 0 to turn the endpoint off",
            error,
        ) from None
    return metrics_http


def _close_metrics(metrics_http: WSGIServer) -> None:
    metrics_http.shutdown()
    metrics_http.server_close()


@dataclass
class RunningServer:
    """Handles of a started server, for ``stop()`` and for tests that run it in process."""

    config: ServerConfig
    service: FederationService
    telemetry: ServerTelemetry
    grpc_server: grpc.aio.Server
    port: int
    metrics_port: int
    stop_event: threading.Event
    driver: threading.Thread
    _metrics_http: WSGIServer | None
    _runtime: EventLoopThread
    _blocking_pool: ThreadPoolExecutor
    _stopped: bool = False

    def wait_finished(self, timeout_s: float | None = None) -> bool:
        self.driver.join(timeout_s)
        return not self.driver.is_alive()

    def stop(self, grace_s: float = 1.0) -> None:
        """Stop serving (idempotent); the state stays in ``state_dir``."""
        if self._stopped:
            return
        self._stopped = True
        self.stop_event.set()
        self.service.wake_all()
        self.driver.join()
        self._runtime.run(self.grpc_server.stop(grace_s))
        self._runtime.close()
        self._blocking_pool.shutdown()
        if self._metrics_http is not None:
            _close_metrics(self._metrics_http)


def start_server(config: ServerConfig) -> RunningServer:
    """Start serving; a setting that does not work here raises ConfigError before the state folder is touched."""
    credentials = server_credentials(config)
    authenticator = vehicle_authenticator(config)
    if credentials is None or authenticator is None:
        log.warning("insecure server (explicitly allowed): %s", _security_summary(config))
    initial_state = initial_model_state(config)
    telemetry = ServerTelemetry()
    runtime = EventLoopThread()
    with ExitStack() as undo:  # a failure below frees the ports again
        undo.callback(runtime.close)
        grpc_server = runtime.run(_new_grpc_server(config))
        port = runtime.call(lambda: _listen(grpc_server, config.listen_address, credentials))
        undo.callback(lambda: runtime.run(_release(grpc_server)))
        metrics_http = _serve_metrics(config, telemetry)
        if metrics_http is not None:
            undo.callback(_close_metrics, metrics_http)
        service = create_service(config, telemetry, initial_state)
        round_driver = RoundDriver(service)  # resumes an open round before anything is served
        undo.pop_all()
    blocking_pool = ThreadPoolExecutor(max_workers=config.grpc_workers, thread_name_prefix="fedvru-rpc")
    servicer = FederationServicer(service, telemetry, authenticator, blocking_pool)
    runtime.run(_serve_grpc(grpc_server, servicer, health.aio.HealthServicer()))
    metrics_port = metrics_http.server_port if metrics_http is not None else 0
    stop_event = threading.Event()
    driver = threading.Thread(target=round_driver.run, args=(stop_event,), name="fedvru-rounds", daemon=True)
    driver.start()
    log.info(
        "serving %s on port %d (%s; metrics on %s), state in %s, %d/%s rounds done",
        SERVICE_NAME, port, _security_summary(config), metrics_port or "-", config.state_dir, service.completed_rounds,
        config.num_rounds or "inf",
    )
    return RunningServer(
        config, service, telemetry, grpc_server, port, metrics_port, stop_event, driver, metrics_http, runtime, blocking_pool
    )


def _tune_garbage_collector() -> None:
    """Collect less often, and never walk what start-up built (modules, model, configuration).

    Reference counting frees almost everything a request allocates; the cycle collector only
    has to find cycles, so a server can afford to run it rarely. ``gc.freeze`` moves every
    object alive now out of the collector's generations for good.
    """
    gc.freeze()
    _, middle, old = gc.get_threshold()
    gc.set_threshold(GC_YOUNG_THRESHOLD, middle, old)


def serve(config: ServerConfig) -> int:
    """Run until the configured rounds are done (then let clients learn it) or until interrupted."""
    server = start_server(config)
    _tune_garbage_collector()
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
