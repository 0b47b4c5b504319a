"""Files overwritten in place: durable payloads without file-system churn on the critical path.

Creating, renaming and later deleting one multi-megabyte file per accepted update (or per model
version) costs the file system block allocation, directory updates and page-cache turnover on
every upload and every round close. A reused file is instead overwritten in place and synced
with ``fdatasync``: its blocks and cached pages serve round after round, so making a payload
durable is a copy and a data flush. Such a file holds no framing of its own: the database row
that names it records the payload's length, and that row is committed only after the data is
durable, so a crash mid-write leaves bytes that no committed row trusts.
"""

from __future__ import annotations

import os
import re
import threading
from collections.abc import Iterable
from pathlib import Path

_SLOT_NAME = re.compile(r"slot-(\d{6})\.bin")
# macOS has no fdatasync; fsync is the stronger superset.
_sync_data = getattr(os, "fdatasync", os.fsync)


def overwrite(path: Path, data: bytes) -> None:
    """Put ``data`` at the start of ``path`` (created if missing) and wait until it is on disk.

    Bytes beyond ``len(data)`` left from an earlier, longer payload stay: readers take the
    recorded length. A new file also needs its directory entry made durable.
    """
    created = not path.exists()
    descriptor = os.open(path, os.O_WRONLY | os.O_CREAT, 0o600)
    try:
        view = memoryview(data)
        while view:
            written = os.pwrite(descriptor, view, len(data) - len(view))
            view = view[written:]
        _sync_data(descriptor)
    finally:
        os.close(descriptor)
    if created:
        directory = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(directory)
        finally:
            os.close(directory)


def read_prefix(path: Path, num_bytes: int) -> bytes:
    """The first ``num_bytes`` of a file written by :func:`overwrite`; an error naming it if it holds fewer."""
    with path.open("rb") as handle:
        data = handle.read(num_bytes)
    if len(data) != num_bytes:
        raise OSError(f"{path} holds {len(data)} bytes, its database row records {num_bytes}")
    return data


class SlotFiles:
    """A folder of numbered slot files; a slot is taken by one writer until it is released."""

    def __init__(self, folder: Path, in_use: Iterable[int] = ()) -> None:
        """Open ``folder``, where slots ``in_use`` hold payloads that must not be overwritten."""
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        existing = {int(m.group(1)) for p in self.folder.iterdir() if (m := _SLOT_NAME.fullmatch(p.name))}
        busy = set(in_use)
        self._lock = threading.Lock()
        self._free = sorted(existing - busy, reverse=True)  # pop() takes the lowest number
        self._next = max(existing | busy, default=-1) + 1

    def path(self, slot: int) -> Path:
        return self.folder / f"slot-{slot:06d}.bin"

    def take(self) -> int:
        """A slot no one else writes until :meth:`release`; a new file when none is free."""
        with self._lock:
            if self._free:
                return self._free.pop()
            slot, self._next = self._next, self._next + 1
            return slot

    def release(self, slots: Iterable[int]) -> None:
        """Make slots reusable; only once nothing durable refers to their content any more."""
        with self._lock:
            self._free = sorted({*self._free, *slots}, reverse=True)

    def write(self, slot: int, data: bytes) -> None:
        overwrite(self.path(slot), data)

    def read(self, slot: int, num_bytes: int) -> bytes:
        return read_prefix(self.path(slot), num_bytes)
