"""Liveness in the fleet registry: calls and held pulls, never a scan of the fleet."""

from __future__ import annotations

from fedvru.common.retry_policy import heartbeat_due_in_s
from fedvru.server.registry import FleetRegistry
from fedvru.server.store import ClientRecord


class Clock:
    def __init__(self) -> None:
        self.now_s = 0.0

    def __call__(self) -> float:
        return self.now_s


def registry_of(*client_ids: str, window_s: float = 20.0) -> tuple[FleetRegistry, Clock]:
    clock = Clock()
    registry = FleetRegistry({}, window_s=window_s, clock=clock)
    for client_id in client_ids:
        registry.admit(ClientRecord(client_id, 10, 0, "", ()))
    return registry, clock


def test_a_silent_vehicle_drops_out_after_the_window() -> None:
    registry, clock = registry_of("a", "b")
    clock.now_s = 15.0
    registry.touch("b")
    clock.now_s = 20.5
    assert registry.connected() == ["b"]
    assert registry.connected_count() == 1
    assert not registry.is_connected("a")


def test_a_vehicle_on_a_held_pull_stays_connected_without_heartbeats() -> None:
    registry, clock = registry_of("waiting", "silent")
    registry.hold("waiting")
    clock.now_s = 100.0  # five windows later: only the vehicle the server holds a pull of is alive
    assert registry.connected() == ["waiting"]
    registry.release("waiting")  # the pull ended at 100 s: heard from then
    clock.now_s = 119.0
    assert registry.is_connected("waiting")
    clock.now_s = 120.5
    assert registry.connected_count() == 0


def test_two_held_pulls_keep_a_vehicle_alive_until_both_end() -> None:
    registry, clock = registry_of("v")
    registry.hold("v")
    registry.hold("v")  # a newer pull replaced an older one that has not timed out yet
    registry.release("v")
    clock.now_s = 50.0
    assert registry.is_connected("v")
    registry.release("v")
    clock.now_s = 70.5
    assert not registry.is_connected("v")


def test_a_vehicle_beats_only_after_an_interval_of_quiet() -> None:
    assert heartbeat_due_in_s(10.0, quiet_for_s=0.0) == 10.0  # just heard from, or pulling
    assert heartbeat_due_in_s(10.0, quiet_for_s=7.5) == 2.5
    assert heartbeat_due_in_s(10.0, quiet_for_s=12.0) == 0.0
