"""How a vehicle retries, in one place: the client's defaults and the server's resume grace.

A server restarted after ``kill -9`` keeps its open round open long enough for every vehicle
that finished its work to deliver it. How long that takes follows from the vehicle's retry
settings, so the server derives its grace from them instead of guessing a number.
"""

from __future__ import annotations

# Trailing metadata of every refusal: its reason label, so a vehicle can tell "this task is over"
# from "this vehicle is unknown" without parsing the human-readable details.
REASON_METADATA = "fedvru-reason"
DEFAULT_INITIAL_BACKOFF_S = 0.5
DEFAULT_MAX_BACKOFF_S = 20.0
DEFAULT_RPC_TIMEOUT_S = 30.0
# gRPC spreads each reconnect attempt by ±20 % around its backoff (gRPC's connection-backoff spec).
GRPC_RECONNECT_JITTER = 0.2


def heartbeat_due_in_s(interval_s: float, quiet_for_s: float) -> float:
    """How long until a vehicle must send a heartbeat: one interval after the server last heard from it.

    The server counts every call as a sign of life, and a task pull it holds open for as long as
    it is held (``quiet_for_s`` is 0 then), so a waiting vehicle sends none and a training one
    one per interval. A fleet of idle vehicles costs the server its pulls, not pulls plus beats.
    """
    return max(0.0, interval_s - quiet_for_s)


def grpc_reconnect_options(initial_backoff_s: float, max_backoff_s: float) -> list[tuple[str, int]]:
    """Channel options bounding gRPC's own reconnect backoff by the vehicle's retry settings.

    gRPC's default reconnect backoff grows to 120 s: a vehicle whose channel failed while the
    server was down would otherwise wait up to two minutes after the server is back.
    """
    initial_ms = max(1, int(initial_backoff_s * 1000))
    max_ms = max(initial_ms, int(max_backoff_s * 1000))
    return [
        ("grpc.initial_reconnect_backoff_ms", initial_ms),
        ("grpc.min_reconnect_backoff_ms", initial_ms),
        ("grpc.max_reconnect_backoff_ms", max_ms),
    ]


def reconnect_window_s(
    max_backoff_s: float = DEFAULT_MAX_BACKOFF_S, rpc_timeout_s: float = DEFAULT_RPC_TIMEOUT_S
) -> float:
    """The longest a vehicle with these settings needs, once the server is back, to deliver a call.

    Its failed call may have just started a retry sleep (at most ``max_backoff_s``, full jitter);
    the channel may then wait out one reconnect backoff (at most ``max_backoff_s`` plus gRPC's
    jitter); the retried call itself takes at most ``rpc_timeout_s``.
    """
    return max_backoff_s + max_backoff_s * (1.0 + GRPC_RECONNECT_JITTER) + rpc_timeout_s
