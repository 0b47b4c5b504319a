"""What a vehicle's channel presents: TLS verified against the fleet's CA, its token, its certificate.

The token comes from ``token_file`` or the ``FEDVRU_TOKEN`` variable and goes only into gRPC call
credentials, which gRPC sends over TLS alone; it is never logged nor kept in the config.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import grpc

from fedvru.client.config import TOKEN_ENVIRONMENT_VARIABLE, ClientConfig
from fedvru.common.config import ConfigError

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ChannelSecurity:
    """Credentials of a TLS channel and the name its server certificate is checked against, if overridden."""

    credentials: grpc.ChannelCredentials
    server_name: str | None = None

    def channel_options(self) -> list[tuple[str, str]]:
        return [("grpc.ssl_target_name_override", self.server_name)] if self.server_name else []


def _read(path: Path, what: str) -> bytes:
    try:
        return path.read_bytes()
    except OSError as error:
        raise FileNotFoundError(f"cannot read the {what} {path}: {error.strerror}") from None


def read_token(config: ClientConfig, environ: Mapping[str, str]) -> str | None:
    """The vehicle's bearer token from ``token_file`` or the environment (not both), or None."""
    from_environment = environ.get(TOKEN_ENVIRONMENT_VARIABLE, "").strip()
    if config.token_file is None:
        return from_environment or None
    if from_environment:
        raise ConfigError(f"set token_file or {TOKEN_ENVIRONMENT_VARIABLE}, not both")
    token = _read(config.token_file, "token file (token_file)").decode().strip()
    if not token:
        raise ConfigError(f"token file {config.token_file} is empty")
    if config.token_file.stat().st_mode & 0o077:
        log.warning("token file %s can be read by other users; chmod 600 it", config.token_file)
    return token


def channel_security(config: ClientConfig, environ: Mapping[str, str] = os.environ) -> ChannelSecurity | None:
    """TLS credentials for the server; None (plaintext) only where ClientConfig allowed it with ``insecure``."""
    token = read_token(config, environ)
    if config.tls_ca_file is None:
        if token is not None:
            raise ConfigError(f"a token ({TOKEN_ENVIRONMENT_VARIABLE}) is only sent over TLS: set tls_ca_file")
        return None
    client_key = client_chain = None
    if config.tls_cert_file is not None and config.tls_key_file is not None:
        client_key = _read(config.tls_key_file, "TLS key (tls_key_file)")
        client_chain = _read(config.tls_cert_file, "TLS certificate (tls_cert_file)")
    credentials = grpc.ssl_channel_credentials(_read(config.tls_ca_file, "CA file (tls_ca_file)"), client_key, client_chain)
    if token is not None:
        credentials = grpc.composite_channel_credentials(credentials, grpc.access_token_call_credentials(token))
    return ChannelSecurity(credentials, config.tls_server_name)
