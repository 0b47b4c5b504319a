"""Who is in the fleet and who is connected, at O(1) per request whatever the fleet's size.

A fleet is thousands of vehicles that mostly wait. Any call from a vehicle moves it to the end of
an insertion-ordered map of last-seen times, so the map stays sorted by time; vehicles silent
for longer than the window fall off its front when anyone asks how many are connected. A vehicle
whose task pull the server holds is alive for as long as it is held: it is stamped again instead
of falling off, so a waiting vehicle needs no heartbeat at all (the vehicles' rule,
``fedvru.common.retry_policy.heartbeat_due_in_s``, sends one only after an interval of quiet). Nothing
per request scans the fleet; only a round's sampling lists the connected vehicles, once per round.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Callable

from fedvru.server.store import ClientRecord


class FleetRegistry:
    """Registered vehicles and their liveness (thread-safe; every method is O(1) amortised but ``connected``)."""

    def __init__(
        self,
        clients: dict[str, ClientRecord],
        window_s: float,
        clock: Callable[[], float],
        on_arrival: Callable[[], None] = lambda: None,
    ) -> None:
        """``on_arrival`` is called (without the registry's lock) when a vehicle becomes connected."""
        self._clients = dict(clients)
        self._window_s = window_s
        self._clock = clock
        self._on_arrival = on_arrival
        self._last_seen: OrderedDict[str, float] = OrderedDict()
        self._pulls_held: dict[str, int] = {}  # vehicle -> its pulls the server is holding open
        self._lock = threading.Lock()

    def get(self, client_id: str) -> ClientRecord | None:
        return self._clients.get(client_id)

    def admit(self, record: ClientRecord) -> None:
        """Add or replace a registered vehicle; it counts as connected from now."""
        with self._lock:
            self._clients[record.client_id] = record
        self.touch(record.client_id)

    def remove(self, client_id: str) -> None:
        with self._lock:
            self._clients.pop(client_id, None)
            self._last_seen.pop(client_id, None)

    def hold(self, client_id: str) -> None:
        """The server holds a pull of this vehicle open: it is connected until :meth:`release`."""
        with self._lock:
            self._pulls_held[client_id] = self._pulls_held.get(client_id, 0) + 1
        self.touch(client_id)

    def release(self, client_id: str) -> None:
        """A held pull ended (answered, timed out or cancelled); the vehicle was heard from now."""
        with self._lock:
            held = self._pulls_held.pop(client_id, 0) - 1
            if held > 0:
                self._pulls_held[client_id] = held
        self.touch(client_id)

    def touch(self, client_id: str) -> None:
        """The vehicle was heard from now."""
        with self._lock:
            self._expire()
            arrived = client_id not in self._last_seen
            self._last_seen[client_id] = self._clock()
            self._last_seen.move_to_end(client_id)
        if arrived:
            self._on_arrival()

    def _expire(self) -> None:
        now = self._clock()
        cutoff = now - self._window_s
        while self._last_seen:
            client_id, seen = next(iter(self._last_seen.items()))
            if seen >= cutoff:
                return
            if client_id in self._pulls_held:  # waiting on a held pull: alive, stamped now, to the back
                self._last_seen[client_id] = now
                self._last_seen.move_to_end(client_id)
            else:
                del self._last_seen[client_id]

    def connected_count(self) -> int:
        with self._lock:
            self._expire()
            return len(self._last_seen)

    def connected(self) -> list[str]:
        """The connected vehicles' ids: O(connected), for sampling a round."""
        with self._lock:
            self._expire()
            return [client_id for client_id in self._last_seen if client_id in self._clients]

    def is_connected(self, client_id: str) -> bool:
        with self._lock:
            self._expire()
            return client_id in self._last_seen
