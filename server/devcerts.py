"""Development PKI: a throw-away CA, a server certificate, and per-vehicle tokens and certificates.

``python -m fedvru.server.devcerts OUT_DIR --vehicles N`` writes everything a TLS fleet needs
on one machine or in compose, so that nobody is tempted to run plaintext "just for testing".
The CA's private key is not kept: to add vehicles, generate a new set. Never use these files
for real vehicles; a production PKI issues the certificates and hands out the tokens.

Layout of OUT_DIR::

    ca.pem                      the CA certificate (clients: tls_ca_file, server: tls_client_ca_file)
    server.pem, server.key      the server's certificate (localhost, 127.0.0.1 and --server-name)
    vehicle-tokens              one "vehicle_id sha256-of-token" line per vehicle (server: tokens_file)
    vehicles/<id>/token         the vehicle's bearer token (client: token_file)
    vehicles/<id>/cert.pem, key.pem   the vehicle's certificate, CN=<id> (with --client-certs)
"""

from __future__ import annotations

import argparse
import datetime
import hashlib
import ipaddress
import os
import secrets
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

VALIDITY = datetime.timedelta(days=365)
LOOPBACK_NAMES = ("localhost", "127.0.0.1")
TOKENS_FILE = "vehicle-tokens"


@dataclass(frozen=True)
class VehicleFiles:
    vehicle_id: str
    token_file: Path
    cert_file: Path | None
    key_file: Path | None


@dataclass(frozen=True)
class DevPki:
    """Where ``generate_dev_pki`` put each file."""

    ca_file: Path
    server_cert_file: Path
    server_key_file: Path
    tokens_file: Path
    vehicles: tuple[VehicleFiles, ...]


def token_digest(token: str) -> str:
    """What the server's tokens file stores instead of the token: its SHA-256, hex."""
    return hashlib.sha256(token.encode()).hexdigest()


def _write(path: Path, data: bytes, *, private: bool) -> None:
    """Private keys and tokens are created readable by their owner only, never world-readable for a moment."""
    path.parent.mkdir(parents=True, exist_ok=True)
    descriptor = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600 if private else 0o644)
    with os.fdopen(descriptor, "wb") as handle:
        handle.write(data)


def _write_key(path: Path, key: ec.EllipticCurvePrivateKey) -> None:
    pem = key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption())
    _write(path, pem, private=True)


def _write_cert(path: Path, certificate: x509.Certificate) -> None:
    _write(path, certificate.public_bytes(serialization.Encoding.PEM), private=False)


def _subject_alternative_name(name: str) -> x509.GeneralName:
    try:
        return x509.IPAddress(ipaddress.ip_address(name))
    except ValueError:
        return x509.DNSName(name)


def _builder(subject: str, issuer: x509.Name, key: ec.EllipticCurvePrivateKey) -> x509.CertificateBuilder:
    now = datetime.datetime.now(datetime.timezone.utc)
    return (
        x509.CertificateBuilder()
        .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, subject)]))
        .issuer_name(issuer)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5))  # tolerate small clock differences
        .not_valid_after(now + VALIDITY)
    )


def _leaf(
    subject: str,
    names: Sequence[str],
    usage: x509.ObjectIdentifier,
    ca: x509.Certificate,
    ca_key: ec.EllipticCurvePrivateKey,
) -> tuple[x509.Certificate, ec.EllipticCurvePrivateKey]:
    key = ec.generate_private_key(ec.SECP256R1())
    certificate = (
        _builder(subject, ca.subject, key)
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(x509.ExtendedKeyUsage([usage]), critical=False)
        .add_extension(x509.SubjectAlternativeName([_subject_alternative_name(n) for n in names]), critical=False)
        .sign(ca_key, hashes.SHA256())
    )
    return certificate, key


def generate_dev_pki(
    out_dir: Path, vehicle_ids: Sequence[str], server_names: Sequence[str] = (), client_certificates: bool = False
) -> DevPki:
    """Write a fresh CA, server certificate, vehicle tokens (and certificates) into ``out_dir``."""
    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "fedvru development CA")])
    ca = (
        _builder("fedvru development CA", ca_name, ca_key)
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(
            x509.KeyUsage(
                digital_signature=False, content_commitment=False, key_encipherment=False, data_encipherment=False,
                key_agreement=False, key_cert_sign=True, crl_sign=True, encipher_only=False, decipher_only=False,
            ),
            critical=True,
        )
        .sign(ca_key, hashes.SHA256())
    )
    _write_cert(out_dir / "ca.pem", ca)
    names = list(dict.fromkeys([*LOOPBACK_NAMES, *server_names]))
    server_cert, server_key = _leaf(names[0], names, ExtendedKeyUsageOID.SERVER_AUTH, ca, ca_key)
    _write_cert(out_dir / "server.pem", server_cert)
    _write_key(out_dir / "server.key", server_key)
    vehicles = []
    digest_lines = []
    for vehicle_id in vehicle_ids:
        folder = out_dir / "vehicles" / vehicle_id
        token = secrets.token_urlsafe(32)
        _write(folder / "token", token.encode() + b"\n", private=True)
        digest_lines.append(f"{vehicle_id} {token_digest(token)}\n")
        cert_file = key_file = None
        if client_certificates:
            cert, key = _leaf(vehicle_id, [vehicle_id], ExtendedKeyUsageOID.CLIENT_AUTH, ca, ca_key)
            cert_file, key_file = folder / "cert.pem", folder / "key.pem"
            _write_cert(cert_file, cert)
            _write_key(key_file, key)
        vehicles.append(VehicleFiles(vehicle_id, folder / "token", cert_file, key_file))
    _write(out_dir / TOKENS_FILE, "".join(digest_lines).encode(), private=False)
    return DevPki(out_dir / "ca.pem", out_dir / "server.pem", out_dir / "server.key", out_dir / TOKENS_FILE, tuple(vehicles))


def vehicle_ids(count: int, prefix: str = "vehicle") -> list[str]:
    return [f"{prefix}-{index}" for index in range(count)]


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m fedvru.server.devcerts", description=__doc__.splitlines()[0])
    parser.add_argument("out_dir", type=Path, help="folder to write into (created if missing)")
    parser.add_argument("--vehicles", type=int, default=2, help="number of vehicles vehicle-0 .. vehicle-N-1 (default: 2)")
    parser.add_argument(
        "--server-name", action="append", default=None,
        help="extra DNS name or IP of the server certificate, repeatable (default: server, the compose service name)",
    )
    parser.add_argument("--client-certs", action="store_true", help="also issue a certificate per vehicle (mutual TLS)")
    args = parser.parse_args(argv)
    if args.vehicles < 0:
        parser.error("--vehicles must be >= 0")
    pki = generate_dev_pki(
        args.out_dir, vehicle_ids(args.vehicles), args.server_name or ["server"], client_certificates=args.client_certs
    )
    sys.stdout.write(
        f"wrote CA {pki.ca_file}, server certificate {pki.server_cert_file}, tokens file {pki.tokens_file} "
        f"and {len(pki.vehicles)} vehicle folder(s) under {args.out_dir / 'vehicles'}\n"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
