"""Container health probe: does this container's fedvru server answer SERVING on grpc.health.v1?

Docker's HEALTHCHECK and the Kubernetes exec probes run it next to the server. It builds the
server's settings from the same ``FEDVRU_*`` environment the server reads, so it follows the
listening port and TLS without a configuration of its own. With TLS it trusts the server's own
certificate and checks it under a name that certificate carries: no CA file and no DNS entry are
needed, and a probe can never pass against a server presenting some other certificate.
(Kubernetes' built-in gRPC probe cannot do TLS, hence an exec probe.)

Exit status 0 when serving, 1 otherwise, with the reason on stderr.
"""

from __future__ import annotations

import sys
from pathlib import Path

import grpc
from grpc_health.v1 import health_pb2, health_pb2_grpc

from fedvru.common.config import load_config
from fedvru.server.config import ServerConfig

TIMEOUT_S = 3.0
WILDCARD_HOSTS = frozenset({"", "0.0.0.0", "::", "[::]"})


def probe_address(listen_address: str) -> str:
    """Where to reach a server listening on ``listen_address`` from its own container."""
    host, _, port = listen_address.rpartition(":")
    return f"{'127.0.0.1' if host in WILDCARD_HOSTS else host}:{port}"


def certificate_name(cert_file: Path) -> str:
    """A name the server certificate is valid for: its first DNS or IP alternative name, else its CN."""
    from cryptography import x509
    from cryptography.x509.oid import NameOID

    certificate = x509.load_pem_x509_certificate(cert_file.read_bytes())
    try:
        names = certificate.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    except x509.ExtensionNotFound:
        names = None
    if names is not None:
        for kind in (x509.DNSName, x509.IPAddress):
            values = names.get_values_for_type(kind)
            if values:
                return str(values[0])
    common_names = certificate.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
    if not common_names:
        raise ValueError(f"{cert_file} names no host (no subject alternative name, no common name)")
    return str(common_names[0].value)


def open_channel(config: ServerConfig) -> grpc.Channel:
    address = probe_address(config.listen_address)
    if config.tls_cert_file is None:
        return grpc.insecure_channel(address)
    credentials = grpc.ssl_channel_credentials(root_certificates=config.tls_cert_file.read_bytes())
    options = [("grpc.ssl_target_name_override", certificate_name(config.tls_cert_file))]
    return grpc.secure_channel(address, credentials, options=options)


def check(config: ServerConfig) -> str | None:
    """None when the server reports SERVING, else why not."""
    try:
        with open_channel(config) as channel:
            reply = health_pb2_grpc.HealthStub(channel).Check(health_pb2.HealthCheckRequest(service=""), timeout=TIMEOUT_S)
    except grpc.RpcError as error:
        return f"{error.code().name}: {error.details()}"
    except (OSError, ValueError) as error:
        return str(error)
    if reply.status != health_pb2.HealthCheckResponse.SERVING:
        return f"status {health_pb2.HealthCheckResponse.ServingStatus.Name(reply.status)}"
    return None


def main() -> int:
    try:
        config = load_config(ServerConfig)
    except ValueError as error:
        sys.stderr.write(f"unhealthy: the server settings are invalid: {error}\n")
        return 1
    problem = check(config)
    if problem is not None:
        sys.stderr.write(f"unhealthy: {probe_address(config.listen_address)}: {problem}\n")
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
