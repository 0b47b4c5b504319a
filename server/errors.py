"""Why a request was refused, independent of the transport that reports it."""

from __future__ import annotations

import enum


class ErrorKind(enum.Enum):
    """Transport-neutral categories; the gRPC layer maps each to a status code."""

    INVALID_ARGUMENT = "invalid_argument"
    NOT_FOUND = "not_found"
    ALREADY_EXISTS = "already_exists"
    FAILED_PRECONDITION = "failed_precondition"
    PERMISSION_DENIED = "permission_denied"
    RESOURCE_EXHAUSTED = "resource_exhausted"
    UNAUTHENTICATED = "unauthenticated"


class RequestRejected(Exception):
    """A request the service refuses; it changed nothing. ``reason`` is a metric label."""

    def __init__(self, kind: ErrorKind, reason: str, message: str) -> None:
        super().__init__(message)
        self.kind = kind
        self.reason = reason
        self.message = message
