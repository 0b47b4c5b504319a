"""Which vehicle sent a request: bearer tokens checked against a file of hashes, or a client certificate.

The tokens file (``tokens_file``) has one line per vehicle, ``vehicle_id sha256-hex-of-token``,
optionally followed by ``revoked``; blank lines and ``#`` comments are ignored. It holds only
hashes, so a leaked file or backup lets nobody in. The file is re-read when it changes (replace
or edit it; the next request sees it), so revoking a vehicle needs no restart; a file that no
longer parses is reported and the last good one stays in force.

With mutual TLS the certificate's common name is the vehicle id (gRPC has already checked the
chain against ``tls_client_ca_file``); a vehicle marked revoked in the tokens file is refused
on that path too. A request carrying both a certificate and a token must name one vehicle.

Nothing here touches gRPC: the transport hands over what the caller presented and gets back a
``Caller`` that checks every client id the request claims. Token values are never logged,
stored or put into an error message.
"""

from __future__ import annotations

import hashlib
import hmac
import logging
import os
import threading
from dataclasses import dataclass
from pathlib import Path

from fedvru.server.errors import ErrorKind, RequestRejected
from fedvru.server.validation import CLIENT_ID_PATTERN

log = logging.getLogger(__name__)

REVOKED_MARK = "revoked"
SHA256_HEX_LENGTH = 64


@dataclass(frozen=True)
class VehicleEntry:
    vehicle_id: str
    token_sha256: bytes
    revoked: bool


@dataclass(frozen=True)
class Caller:
    """Who sent a request: an authenticated vehicle, or anybody (``vehicle_id`` None) on an open server."""

    vehicle_id: str | None

    def client_id(self, claimed: str, *, registering: bool = False) -> str:
        """The client id the request may act as: its own vehicle's only (an empty one when registering)."""
        if self.vehicle_id is None:
            return claimed
        if claimed == self.vehicle_id or (registering and not claimed):
            return self.vehicle_id
        raise RequestRejected(
            ErrorKind.PERMISSION_DENIED,
            "wrong_vehicle",
            f"authenticated as vehicle {self.vehicle_id}; may not act as client {claimed[:80]!r}",
        )


ANYBODY = Caller(None)


def _unauthenticated(reason: str, message: str) -> RequestRejected:
    return RequestRejected(ErrorKind.UNAUTHENTICATED, reason, message)


def parse_tokens_file(text: str, source: str) -> tuple[VehicleEntry, ...]:
    """Parse the tokens file format, naming the line of any mistake (but never its content)."""
    entries: dict[str, VehicleEntry] = {}
    for number, line in enumerate(text.splitlines(), start=1):
        fields = line.split("#", 1)[0].split()
        if not fields:
            continue
        where = f"{source} line {number}"
        if len(fields) not in (2, 3) or (len(fields) == 3 and fields[2] != REVOKED_MARK):
            raise ValueError(f"{where}: expected 'vehicle_id sha256-hex-of-token [{REVOKED_MARK}]'")
        vehicle_id, digest = fields[0], fields[1].lower()
        if not CLIENT_ID_PATTERN.fullmatch(vehicle_id):
            raise ValueError(f"{where}: vehicle id is not 1-64 of [A-Za-z0-9._-]")
        if len(digest) != SHA256_HEX_LENGTH or any(c not in "0123456789abcdef" for c in digest):
            raise ValueError(f"{where}: the second field must be the token's SHA-256 in hex, not the token")
        if vehicle_id in entries:
            raise ValueError(f"{where}: vehicle {vehicle_id} is listed twice")
        entries[vehicle_id] = VehicleEntry(vehicle_id, bytes.fromhex(digest), len(fields) == 3)
    return tuple(entries.values())


class TokenRegistry:
    """The vehicles of the tokens file, reloaded whenever the file changes."""

    def __init__(self, path: Path) -> None:
        self._path = path
        self._lock = threading.Lock()
        self._version = self._file_version()
        self._entries = parse_tokens_file(path.read_text(), str(path))
        self._index: tuple[tuple[VehicleEntry, ...], dict[bytes, VehicleEntry], dict[str, VehicleEntry]] = ((), {}, {})
        log.info("vehicle tokens file %s: %d vehicle(s), %d revoked", path, len(self._entries),
                 sum(e.revoked for e in self._entries))

    def _file_version(self) -> tuple[int, int, int]:
        status = os.stat(self._path)
        return status.st_ino, status.st_mtime_ns, status.st_size

    def entries(self) -> tuple[VehicleEntry, ...]:
        """The current entries; a file that vanished or no longer parses leaves the last good ones."""
        with self._lock:
            try:
                version = self._file_version()
                if version != self._version:
                    self._version = version
                    self._entries = parse_tokens_file(self._path.read_text(), str(self._path))
                    log.info("reloaded vehicle tokens file %s: %d vehicle(s)", self._path, len(self._entries))
            except (OSError, ValueError) as error:
                log.error("keeping the previous vehicle tokens: %s", error)
            return self._entries

    def _indexes(self) -> tuple[dict[bytes, VehicleEntry], dict[str, VehicleEntry]]:
        """The current entries by token hash and by vehicle, rebuilt once per reload (one swap: no torn view)."""
        entries = self.entries()
        indexed, by_digest, by_vehicle = self._index
        if indexed is not entries:
            by_digest = {entry.token_sha256: entry for entry in entries}
            by_vehicle = {entry.vehicle_id: entry for entry in entries}
            self._index = (entries, by_digest, by_vehicle)
        return by_digest, by_vehicle

    def by_token(self, token: str) -> VehicleEntry | None:
        """The entry whose hash matches, in O(1) whatever the fleet's size.

        The lookup is by the SHA-256 of the presented token: an attacker who cannot invert the
        hash learns nothing from how long a miss takes; a hit is confirmed in constant time.
        """
        digest = hashlib.sha256(token.encode()).digest()
        entry = self._indexes()[0].get(digest)
        return entry if entry is not None and hmac.compare_digest(digest, entry.token_sha256) else None

    def by_vehicle(self, vehicle_id: str) -> VehicleEntry | None:
        return self._indexes()[1].get(vehicle_id)


class VehicleAuthenticator:
    """Turns what a caller presented (a bearer token, a verified certificate name) into a Caller."""

    def __init__(self, tokens: TokenRegistry | None, certificates: bool) -> None:
        if tokens is None and not certificates:
            raise ValueError("a VehicleAuthenticator needs a tokens file or client certificates")
        self._tokens = tokens
        self._certificates = certificates

    def authenticate(self, authorization: str | None, certificate_name: str | None) -> Caller:
        """Raise RequestRejected(UNAUTHENTICATED) unless the caller is one known vehicle that is not revoked."""
        token_entry = self._token_entry(authorization) if authorization is not None else None
        certified = certificate_name if self._certificates else None
        if certified is None:
            if token_entry is None:
                raise _unauthenticated(
                    "missing_credentials",
                    "missing token: send metadata 'authorization: Bearer <token>'"
                    + (" or a client certificate whose common name is the vehicle id" if self._certificates else ""),
                )
            vehicle_id = token_entry.vehicle_id
        else:
            if token_entry is not None and token_entry.vehicle_id != certified:
                raise _unauthenticated(
                    "credentials_mismatch", f"the token is vehicle {token_entry.vehicle_id}'s, the certificate {certified}'s"
                )
            vehicle_id = certified
        if token_entry is None and self._tokens is not None:
            token_entry = self._tokens.by_vehicle(vehicle_id)
        if token_entry is not None and token_entry.revoked:
            raise _unauthenticated("revoked", f"revoked vehicle {vehicle_id}")
        return Caller(vehicle_id)

    def _token_entry(self, authorization: str) -> VehicleEntry:
        scheme, _, token = authorization.partition(" ")
        if scheme.lower() != "bearer" or not token.strip():
            raise _unauthenticated("unauthenticated", "authorization metadata must be 'Bearer <token>'")
        if self._tokens is None:
            raise _unauthenticated("unauthenticated", "this server takes client certificates, not tokens")
        entry = self._tokens.by_token(token.strip())
        if entry is None:
            raise _unauthenticated("unknown_token", "unknown token")
        return entry
