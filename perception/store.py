"""A vehicle's perceived trajectories on its own disk, bounded by age and by size.

The store is a folder of batch files, one per set of tracks that ended together, each written
whole (``atomic_write``: a crash leaves the old folder, never half a file) and never changed
afterwards, so it survives a restart of the vehicle as it was. A file is named by the wall-clock
time it was seen at (``<unix ns>.json``), which is what its age is counted from, and holds::

    {"format": "fedvru-trajectories/1", "scene": "<session>", "rows": [[frame, id, x, y], ...],
     "labels": {"<id>": "pedestrian" | "cyclist"}}

in the ETH/UCY layout of ``fedvru.perception.trajectories`` (each scene is one run of the chain,
so frame numbers and ids are comparable within a scene only). Batches older than ``max_age_s``
are deleted, then the oldest go until the folder holds at most ``max_bytes``. A file that cannot
be read as a batch is renamed ``<name>.corrupt`` with a warning naming it and what is wrong, and
is then aged and counted against the size bound like the others: a bad file never stops the
vehicle and never fills its disk. Nothing here sends anything anywhere.
"""

from __future__ import annotations

import json
import logging
import math
import re
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fedvru.common.data.datasets import LabelledRows
from fedvru.common.files import atomic_write

log = logging.getLogger(__name__)

STORE_FORMAT = "fedvru-trajectories/1"
_BATCH_NAME = re.compile(r"^(\d{20})\.json(\.corrupt)?$")
_PARTIAL_WRITE = re.compile(r"^\..+\.tmp-\d+-\d+$")  # what atomic_write leaves when the vehicle dies mid-write
NS_PER_S = 1_000_000_000


class StoreFileError(ValueError):
    """A batch file that is not a trajectory batch; the message names the file and what is wrong."""


@dataclass(frozen=True)
class StoreLimits:
    """How much a vehicle keeps: nothing older than ``max_age_s``, at most ``max_bytes`` of files."""

    max_age_s: float
    max_bytes: int

    def __post_init__(self) -> None:
        if not (math.isfinite(self.max_age_s) and self.max_age_s > 0):
            raise ValueError(f"max_age_s must be positive and finite, got {self.max_age_s}")
        if self.max_bytes <= 0:
            raise ValueError(f"max_bytes must be positive, got {self.max_bytes}")


@dataclass(frozen=True)
class _Batch:
    seen_ns: int
    path: Path
    size_bytes: int
    recording: LabelledRows | None  # None: quarantined


def encode_batch(scene: str, rows: np.ndarray, labels: Mapping[int, str]) -> bytes:
    return json.dumps(
        {
            "format": STORE_FORMAT,
            "scene": scene,
            "rows": np.asarray(rows, dtype=np.float64).tolist(),
            "labels": {str(trajectory_id): label for trajectory_id, label in labels.items()},
        },
        separators=(",", ":"),
    ).encode()


def checked_batch(where: str, scene: object, rows: np.ndarray, labels_by_id: Mapping[int, object]) -> LabelledRows:
    """A batch whose every part is what a reader expects, or StoreFileError naming ``where`` and the fault."""
    if not isinstance(scene, str) or not scene:
        raise StoreFileError(f"{where}: 'scene' must be a non-empty string")
    if rows.ndim != 2 or rows.shape[1] != 4 or len(rows) == 0 or not np.isfinite(rows).all():
        raise StoreFileError(f"{where}: 'rows' must be a non-empty list of finite [frame, id, x, y] rows")
    if not all(isinstance(label, str) for label in labels_by_id.values()):
        raise StoreFileError(f"{where}: 'labels' must map trajectory ids to label strings")
    missing = set(np.unique(rows[:, 1]).astype(np.int64).tolist()) - set(labels_by_id)
    if missing:
        raise StoreFileError(f"{where}: trajectories {sorted(missing)[:5]} have no label")
    return LabelledRows(scene, rows, {int(tid): str(label) for tid, label in labels_by_id.items()})


def decode_batch(path: Path, data: bytes) -> LabelledRows:
    """The batch a file holds, or StoreFileError saying what is wrong with it."""
    try:
        document = json.loads(data)
    except (UnicodeDecodeError, json.JSONDecodeError) as error:
        raise StoreFileError(f"{path}: not JSON ({error})") from None
    if not isinstance(document, dict) or document.get("format") != STORE_FORMAT:
        raise StoreFileError(f"{path}: not a {STORE_FORMAT} batch")
    labels = document.get("labels")
    if not isinstance(labels, dict):
        raise StoreFileError(f"{path}: 'labels' must map trajectory ids to label strings")
    try:
        rows = np.asarray(document.get("rows"), dtype=np.float64)
        labels_by_id = {int(trajectory_id): label for trajectory_id, label in labels.items()}
    except (TypeError, ValueError):
        raise StoreFileError(f"{path}: 'rows' must be [frame, id, x, y] number rows, 'labels' keyed by id") from None
    return checked_batch(str(path), document.get("scene"), rows, labels_by_id)


class TrajectoryStore:
    """The bounded folder of batches; safe to use from the perception thread and the training thread at once."""

    def __init__(self, directory: Path, limits: StoreLimits, clock_s: Callable[[], float] = time.time) -> None:
        if directory.exists() and not directory.is_dir():
            raise ValueError(f"the trajectory store {directory} exists and is not a folder")
        directory.mkdir(parents=True, exist_ok=True)
        self.directory = directory
        self.limits = limits
        self._clock_s = clock_s
        self._lock = threading.Lock()
        self._batches: dict[str, _Batch] = {}
        self.generation = 0  # changes whenever the stored batches do
        self._merged: tuple[int, list[LabelledRows]] | None = None  # recordings() at a generation
        for path in sorted(directory.iterdir()):
            self._load(path)
        with self._lock:
            self._evict()

    def _load(self, path: Path) -> None:
        if _PARTIAL_WRITE.match(path.name):
            path.unlink()  # a write the vehicle died in: the batch was never stored
            return
        match = _BATCH_NAME.match(path.name)
        if match is None or not path.is_file():
            log.warning("trajectory store %s: ignoring %s, which it did not write", self.directory, path.name)
            return
        seen_ns = int(match.group(1))
        if match.group(2):
            self._batches[path.name] = _Batch(seen_ns, path, path.stat().st_size, None)
            return
        try:
            data = path.read_bytes()
        except OSError as error:
            log.warning("trajectory store: cannot read %s (%s); leaving it out", path, error)
            return
        try:
            recording = decode_batch(path, data)
        except StoreFileError as error:
            quarantined = path.with_name(path.name + ".corrupt")
            path.rename(quarantined)
            log.warning("trajectory store: quarantined %s as %s: %s", path, quarantined.name, error)
            self._batches[quarantined.name] = _Batch(seen_ns, quarantined, len(data), None)
            return
        self._batches[path.name] = _Batch(seen_ns, path, len(data), recording)

    def add(self, scene: str, rows: np.ndarray, labels: Mapping[int, str]) -> None:
        """Store one batch of trajectories (ETH/UCY rows and each id's label) seen now."""
        recording = checked_batch(f"a batch of {scene}", scene, np.array(rows, dtype=np.float64), labels)
        data = encode_batch(scene, recording.rows, labels)
        with self._lock:
            seen_ns = max(int(self._clock_s() * NS_PER_S), max((b.seen_ns + 1 for b in self._batches.values()), default=0))
            path = self.directory / f"{seen_ns:020d}.json"
            atomic_write(path, data)
            self._batches[path.name] = _Batch(seen_ns, path, len(data), recording)
            self.generation += 1
            self._evict()
            if path.name not in self._batches:
                log.warning(
                    "trajectory store: a batch of %d bytes exceeds max_bytes = %d; not kept", len(data), self.limits.max_bytes
                )

    def recordings(self) -> tuple[int, list[LabelledRows]]:
        """The store's generation and its batches merged per scene, once expired ones are gone."""
        with self._lock:
            self._evict()
            if self._merged is not None and self._merged[0] == self.generation:
                return self._merged
            by_scene: dict[str, list[LabelledRows]] = {}
            for batch in sorted(self._batches.values(), key=lambda batch: batch.seen_ns):
                if batch.recording is not None:
                    by_scene.setdefault(batch.recording.scene, []).append(batch.recording)
            merged = [
                LabelledRows(
                    scene,
                    np.concatenate([part.rows for part in parts]),
                    {tid: label for part in parts for tid, label in (part.labels_by_id or {}).items()},
                )
                for scene, parts in by_scene.items()
            ]
            self._merged = self.generation, merged
            return self._merged

    @property
    def size_bytes(self) -> int:
        with self._lock:
            return sum(batch.size_bytes for batch in self._batches.values())

    def _evict(self) -> None:
        """Drop batches past the age bound, then the oldest until the size bound holds; call with the lock held."""
        oldest_kept_ns = int((self._clock_s() - self.limits.max_age_s) * NS_PER_S)
        by_age = sorted(self._batches.values(), key=lambda batch: batch.seen_ns)
        total_bytes = sum(batch.size_bytes for batch in by_age)
        for batch in by_age:
            if batch.seen_ns >= oldest_kept_ns and total_bytes <= self.limits.max_bytes:
                break
            batch.path.unlink(missing_ok=True)
            del self._batches[batch.path.name]
            total_bytes -= batch.size_bytes
            self.generation += 1
