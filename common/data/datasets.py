"""Dataset providers: where a vehicle client's train and test windows come from.

A provider yields windows of its own scenes only, so a fleet of providers over different
domains (or different recordings) is a non-IID federated partition. Without a given split,
each scene is cut by time: the first ``TRAIN_FRACTION`` of its time span trains, the rest tests;
windows are cut from each part separately so none straddles the split. Recordings too short for
that (a nuScenes scene lasts 20 s, its last fifth 4 s, less than one 7.6 s window) are cut by
track instead (:func:`deal_tracks`): each agent belongs to one part.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, replace
from functools import cached_property, partial
from pathlib import Path
from typing import Literal, NamedTuple, Protocol, runtime_checkable

import numpy as np

from fedvru.common.data.ethucy import ethucy_files, read_ethucy_file, windows_from_rows
from fedvru.common.data.synthetic import DOMAINS, crowd_spec, simulate_crowd
from fedvru.common.data.windows import FRAME_RATE_HZ, SEQ_LEN, SceneWindow

TEST_FRACTION = 0.2
TRAIN_FRACTION = 1.0 - TEST_FRACTION
# At 60 s a client's train split holds 740-2440 agent-trajectories (means over seeds 0-9: plaza
# 1200, crosswalk 1260, campus 1320, sidewalk 1990) and its test split 75-300: a local epoch of a
# small LSTM takes a couple of seconds on CPU.
DEFAULT_DURATION_S = 60.0
# The shortest scene whose test split still spans one window.
MIN_DURATION_S = SEQ_LEN / FRAME_RATE_HZ / TEST_FRACTION


class EmptyShardError(ValueError):
    """A provider or shard that yields no trajectory window."""


@runtime_checkable
class DatasetProvider(Protocol):
    """The local data of one vehicle client."""

    @property
    def domain(self) -> str:
        """Where the data comes from: a synthetic domain or a recording folder's name."""
        ...

    def train_windows(self) -> list[SceneWindow]: ...

    def test_windows(self) -> list[SceneWindow]: ...


class SceneRows(NamedTuple):
    """One scene's annotation rows ``frame agent_id x_m y_m`` (ETH/UCY layout), before windowing."""

    scene: str
    rows: np.ndarray


Split = Literal["train", "test"]
RowSplits = tuple[list[SceneRows], list[SceneRows]]  # the train scenes' rows, the test scenes' rows
WindowSplits = tuple[list[SceneWindow], list[SceneWindow]]  # the train windows, the test windows


@dataclass(frozen=True)
class GivenWindows:
    """A provider over windows already cut (a benchmark's fold split, a test's fixture)."""

    domain: str
    train: tuple[SceneWindow, ...]
    test: tuple[SceneWindow, ...]

    def train_windows(self) -> list[SceneWindow]:
        return list(self.train)

    def test_windows(self) -> list[SceneWindow]:
        return list(self.test)


class SplitsOnceProvider(ABC):
    """A provider whose train and test windows come from one computation, run on first use."""

    @abstractmethod
    def _compute_splits(self) -> WindowSplits:
        """Both splits' windows; called at most once."""

    @cached_property
    def _splits(self) -> WindowSplits:
        return self._compute_splits()

    def train_windows(self) -> list[SceneWindow]:
        return self._splits[0]

    def test_windows(self) -> list[SceneWindow]:
        return self._splits[1]


@runtime_checkable
class AnnotationShard(DatasetProvider, Protocol):
    """A provider cutting its windows from annotation rows that it also hands out, so that a
    simulated vehicle can pass them through its perception chain instead."""

    @property
    def description(self) -> str:
        """What the shard holds, for error messages."""
        ...

    def row_splits(self) -> RowSplits:
        """The rows the train and the test windows are cut from; no test row lies in training time."""
        ...


def time_slice(rows: np.ndarray, start_fraction: float, stop_fraction: float) -> np.ndarray:
    """Rows whose frame lies in ``[start, stop)`` fractions of the rows' time span.

    A stop of 1 includes the last frame, so consecutive slices partition the scene.
    """
    if rows.shape[0] == 0:
        return rows
    frames = rows[:, 0]
    first_frame, last_frame = float(frames.min()), float(frames.max())
    span = last_frame - first_frame
    above = frames >= first_frame + start_fraction * span
    below = frames <= last_frame if stop_fraction >= 1.0 else frames < first_frame + stop_fraction * span
    return rows[above & below]


def split_scene_by_time(part: SceneRows) -> tuple[SceneRows, SceneRows]:
    """The rows of the first ``TRAIN_FRACTION`` of the scene's time span and of the rest."""
    train, test = time_slice(part.rows, 0.0, TRAIN_FRACTION), time_slice(part.rows, TRAIN_FRACTION, 1.0)
    return SceneRows(part.scene, train), SceneRows(part.scene, test)


def annotation_windows(part: SceneRows, split: Split) -> list[SceneWindow]:
    """The windows of annotation rows as they are; train and test rows are cut alike."""
    return windows_from_rows(part.rows, part.scene)


def split_by_time(rows: np.ndarray, scene: str) -> WindowSplits:
    """Windows of the first ``TRAIN_FRACTION`` of the time span and of the rest."""
    train, test = split_scene_by_time(SceneRows(scene, rows))
    return annotation_windows(train, "train"), annotation_windows(test, "test")


def _check_shard(index: int, num_clients: int) -> None:
    if num_clients < 1 or not 0 <= index < num_clients:
        raise ValueError(f"shard index must satisfy 0 <= index < num_clients, got {index} of {num_clients}")


def require_windows(windows: list[SceneWindow], split: str, source: str) -> list[SceneWindow]:
    if not windows:
        raise EmptyShardError(
            f"{source} yields no {split} window: no agent is present at {SEQ_LEN} consecutive frames"
        )
    return windows


SceneWindower = Callable[[SceneRows, Split], list[SceneWindow]]


def windows_of_splits(
    splits: RowSplits, source: str, windows_of: SceneWindower = annotation_windows
) -> WindowSplits:
    """The train and the test windows of every scene's rows; an error when either has none."""
    train_parts, test_parts = splits
    train = [window for part in train_parts for window in windows_of(part, "train")]
    test = [window for part in test_parts for window in windows_of(part, "test")]
    return require_windows(train, "train", source), require_windows(test, "test", source)


def _check_duration(duration_s: float) -> None:
    if duration_s < MIN_DURATION_S:
        raise ValueError(
            f"duration_s must be at least {MIN_DURATION_S:g} s so that the test split holds a window, "
            f"got {duration_s:g}"
        )


def _scene_description(domain: str, seed: int, duration_s: float) -> str:
    return f"synthetic {domain} scene of {duration_s:g} s (seed {seed})"


def synthetic_scene(domain: str, seed: int, duration_s: float) -> SceneRows:
    """One simulated scene's rows, named by its domain and seed."""
    return SceneRows(f"{domain}-seed{seed}", simulate_crowd(domain, duration_s, seed))


class SyntheticCrowdProvider(SplitsOnceProvider):
    """Windows of one simulated scene of a crowd domain; simulated once, on first use."""

    def __init__(self, domain: str, seed: int, duration_s: float = DEFAULT_DURATION_S) -> None:
        crowd_spec(domain)
        _check_duration(duration_s)
        self._domain = domain
        self.seed = seed
        self.duration_s = duration_s

    @property
    def domain(self) -> str:
        return self._domain

    @property
    def description(self) -> str:
        return _scene_description(self._domain, self.seed, self.duration_s)

    def row_splits(self) -> RowSplits:
        """The simulated scene's rows, cut by time; simulated anew on each call."""
        train, test = split_scene_by_time(synthetic_scene(self._domain, self.seed, self.duration_s))
        return [train], [test]

    def _compute_splits(self) -> WindowSplits:
        return windows_of_splits(self.row_splits(), self.description)


@dataclass(frozen=True)
class _FileSlice:
    """A time range of one trajectory file, as fractions of its time span."""

    path: Path
    start_fraction: float = 0.0
    stop_fraction: float = 1.0

    def rows(self) -> SceneRows:
        """The slice's rows; the scene is named by the file."""
        rows = time_slice(read_ethucy_file(self.path), self.start_fraction, self.stop_fraction)
        return SceneRows(self.path.stem, rows)


def _deal(files: list[Path], index: int, num_clients: int) -> list[_FileSlice]:
    """Client ``index``'s part: whole files round-robin, or a time range of every file if too few."""
    if len(files) >= num_clients:
        return [_FileSlice(path) for path in files[index::num_clients]]
    return [_FileSlice(path, index / num_clients, (index + 1) / num_clients) for path in files]


class EthUcyFilesProvider(SplitsOnceProvider):
    """Windows of ETH/UCY-format files: a folder, a Social GAN ``train/``+``test/`` folder, or a file.

    With ``train/`` and ``test/`` subfolders those splits are used (``val/`` is ignored);
    otherwise every file is split by time. ``shard_index`` of ``num_shards`` selects one
    client's share (see :func:`files_shard`). Files are read on first use.
    """

    def __init__(self, path: str | Path, shard_index: int = 0, num_shards: int = 1) -> None:
        _check_shard(shard_index, num_shards)
        root = Path(path)
        self._description = f"{root}" if num_shards == 1 else f"shard {shard_index} of {num_shards} of {root}"
        self._domain = root.name if root.is_dir() else root.stem
        self._test_parts: list[_FileSlice] | None = None  # None: test on the end of each part
        if (root / "train").is_dir() and (root / "test").is_dir():
            self._parts = _deal(ethucy_files(root / "train"), shard_index, num_shards)
            self._test_parts = _deal(ethucy_files(root / "test"), shard_index, num_shards)
        else:
            files = [root] if root.is_file() else ethucy_files(root)
            self._parts = _deal(files, shard_index, num_shards)

    @property
    def domain(self) -> str:
        return self._domain

    @property
    def description(self) -> str:
        return self._description

    def row_splits(self) -> RowSplits:
        """Each part's rows, cut by time unless the folder has its own test split; read on each call."""
        if self._test_parts is None:
            halves = [split_scene_by_time(part.rows()) for part in self._parts]
            return [train for train, _ in halves], [test for _, test in halves]
        return [part.rows() for part in self._parts], [part.rows() for part in self._test_parts]

    def _compute_splits(self) -> WindowSplits:
        return windows_of_splits(self.row_splits(), self._description)


def label_windows(windows: list[SceneWindow], labels_by_id: Mapping[int, str]) -> list[SceneWindow]:
    """The windows with ``agent_labels`` filled in from each agent's id."""
    return [
        replace(window, agent_labels=tuple(labels_by_id[int(agent_id)] for agent_id in window.agent_ids))
        for window in windows
    ]


@dataclass(frozen=True)
class LabelledRows:
    """One recording's rows ``frame agent_id x_m y_m`` and the class of each agent id (``None``: unlabelled)."""

    scene: str
    rows: np.ndarray
    labels_by_id: Mapping[int, str] | None

    def windows(self) -> list[SceneWindow]:
        windows = windows_from_rows(self.rows, self.scene)
        return windows if self.labels_by_id is None else label_windows(windows, self.labels_by_id)


def deal_tracks(recording: LabelledRows, shares: Sequence[int]) -> list[LabelledRows]:
    """The recording cut by agent into ``len(shares)`` parts, ``shares[i]`` of every ``sum(shares)`` agents each.

    Agents are taken in order of first appearance (then id) and dealt in turn, so every part
    spans the whole recording and no agent is in two parts. Each part's windows hold only its
    own agents: the others are neither predicted nor seen as neighbours.
    """
    if not shares or any(share < 1 for share in shares):
        raise ValueError(f"shares must be positive counts, got {list(shares)}")
    rows = recording.rows
    ids, first_rows = np.unique(rows[:, 1], return_index=True)
    order = ids[np.lexsort((ids, rows[first_rows, 0]))]
    part_of_turn = np.repeat(np.arange(len(shares)), shares)
    part_of_id = dict(zip(order.tolist(), part_of_turn[np.arange(order.size) % part_of_turn.size].tolist()))
    part_of_row = np.fromiter((part_of_id[agent] for agent in rows[:, 1].tolist()), dtype=np.int64, count=rows.shape[0])
    parts = []
    for part in range(len(shares)):
        mask = part_of_row == part
        kept = {int(agent) for agent in np.unique(rows[mask, 1])}
        labels = None if recording.labels_by_id is None else {
            agent: label for agent, label in recording.labels_by_id.items() if agent in kept
        }
        parts.append(LabelledRows(recording.scene, rows[mask], labels))
    return parts


class DealtRecordings:
    """Recordings whose pedestrians ``vehicles`` vehicles share, each pedestrian seen by one vehicle only.

    Why: a fleet larger than its recordings cannot cut them into time ranges (a hundredth of a scene
    holds no 20-step window), and simulating a crowd per vehicle costs a scene per vehicle. The
    recordings are loaded (read or simulated) on the first vehicle's use and dealt once
    (:func:`deal_tracks`), however many vehicles share them.
    """

    def __init__(self, description: str, load: Callable[[], Sequence[LabelledRows]], vehicles: int) -> None:
        if vehicles < 1:
            raise ValueError(f"vehicles must be >= 1, got {vehicles}")
        self.description = description
        self.vehicles = vehicles
        self._load = load

    @cached_property
    def shares(self) -> tuple[tuple[LabelledRows, ...], ...]:
        """``shares[i]``: vehicle ``i``'s part of every recording."""
        dealt = [deal_tracks(recording, [1] * self.vehicles) for recording in self._load()]
        return tuple(tuple(parts[index] for parts in dealt) for index in range(self.vehicles))


@dataclass(frozen=True)
class PedestrianShare(SplitsOnceProvider):
    """Vehicle ``index``'s share of :class:`DealtRecordings`, each recording's part cut by time into train and test,
    so every vehicle sees some of every recording's people and tests on the last part of their time."""

    domain: str
    recordings: DealtRecordings
    index: int

    @property
    def description(self) -> str:
        return f"pedestrian share {self.index} of {self.recordings.vehicles} of {self.recordings.description}"

    def row_splits(self) -> RowSplits:
        """The share's rows of every recording, cut by the share's own time span."""
        halves = [split_scene_by_time(SceneRows(part.scene, part.rows)) for part in self.recordings.shares[self.index]]
        return [train for train, _ in halves], [test for _, test in halves]

    def _compute_splits(self) -> WindowSplits:
        return windows_of_splits(self.row_splits(), self.description)


# A vehicle of a by-track dataset tests on one agent in five, like the time split's last fifth.
TRACK_SHARES = (4, 1)


class TrackSplitProvider(SplitsOnceProvider):
    """One vehicle's share of labelled recordings too short to cut by time, split by track.

    With at least ``num_shards`` recordings they are dealt whole, round-robin; otherwise every
    recording's agents are dealt among the shards (:func:`deal_tracks`). Each share's agents are
    then dealt 4:1 into train and test. ``recordings`` is called on first use.
    """

    def __init__(
        self, domain: str, description: str, recordings: Callable[[], list[LabelledRows]],
        shard_index: int = 0, num_shards: int = 1,
    ) -> None:
        _check_shard(shard_index, num_shards)
        self._domain = domain
        self._description = description if num_shards == 1 else f"shard {shard_index} of {num_shards} of {description}"
        self._recordings = recordings
        self._shard_index = shard_index
        self._num_shards = num_shards

    @property
    def domain(self) -> str:
        return self._domain

    @property
    def description(self) -> str:
        return self._description

    def _share(self) -> list[LabelledRows]:
        recordings = self._recordings()
        if len(recordings) >= self._num_shards:
            return recordings[self._shard_index :: self._num_shards]
        return [deal_tracks(recording, [1] * self._num_shards)[self._shard_index] for recording in recordings]

    def _halves(self) -> list[list[LabelledRows]]:
        return [deal_tracks(recording, TRACK_SHARES) for recording in self._share()]

    def row_splits(self) -> RowSplits:
        """The share's train and test agents' rows (labels dropped), as a perceived shard needs them."""
        halves = self._halves()
        return ([SceneRows(train.scene, train.rows) for train, _ in halves],
                [SceneRows(test.scene, test.rows) for _, test in halves])

    def _compute_splits(self) -> WindowSplits:
        halves = self._halves()
        train = [window for part, _ in halves for window in part.windows()]
        test = [window for _, part in halves for window in part.windows()]
        return require_windows(train, "train", self._description), require_windows(test, "test", self._description)


def client_seed(seed: int, index: int) -> int:
    """A client's own simulation seed, independent across clients of one fleet seed."""
    return int(np.random.SeedSequence((seed, index)).generate_state(1)[0])


def synthetic_shard(
    index: int, num_clients: int, seed: int, duration_s: float = DEFAULT_DURATION_S
) -> SyntheticCrowdProvider:
    """Client ``index`` of a synthetic fleet: domain ``DOMAINS[index % len(DOMAINS)]``, own seed."""
    _check_shard(index, num_clients)
    return SyntheticCrowdProvider(DOMAINS[index % len(DOMAINS)], client_seed(seed, index), duration_s)


def _synthetic_recordings(domain: str, seed: int, duration_s: float) -> list[LabelledRows]:
    scene = synthetic_scene(domain, seed, duration_s)
    return [LabelledRows(scene.scene, scene.rows, None)]


def synthetic_scene_shares(
    num_clients: int, vehicles_per_scene: int, seed: int, duration_s: float = DEFAULT_DURATION_S
) -> list[PedestrianShare]:
    """A synthetic fleet whose vehicles share scenes: scene ``s`` (domain ``DOMAINS[s % len(DOMAINS)]``, own seed)
    dealt among vehicles ``s * vehicles_per_scene`` onwards (the last scene among the vehicles left over).

    Why: a fleet of thousands costs a simulation per ``vehicles_per_scene`` vehicles instead of one per
    vehicle, and a vehicle holds only its share of a crowd. With one vehicle per scene it is
    :func:`synthetic_shard`'s fleet.
    """
    if num_clients < 1 or vehicles_per_scene < 1:
        raise ValueError(f"num_clients and vehicles_per_scene must be >= 1, got {num_clients} and {vehicles_per_scene}")
    _check_duration(duration_s)
    shares = []
    for scene, first in enumerate(range(0, num_clients, vehicles_per_scene)):
        domain, scene_seed = DOMAINS[scene % len(DOMAINS)], client_seed(seed, scene)
        recordings = DealtRecordings(
            _scene_description(domain, scene_seed, duration_s),
            partial(_synthetic_recordings, domain, scene_seed, duration_s),
            min(vehicles_per_scene, num_clients - first),
        )
        shares.extend(PedestrianShare(domain, recordings, index) for index in range(recordings.vehicles))
    return shares


def files_shard(path: str | Path, index: int, num_clients: int) -> EthUcyFilesProvider:
    """Client ``index`` of a fleet sharing a folder (or file) of ETH/UCY recordings.

    Sorted files are dealt round-robin when there are at least ``num_clients``; otherwise each
    file is cut into ``num_clients`` consecutive time ranges and the client takes range ``index``.
    """
    return EthUcyFilesProvider(path, shard_index=index, num_shards=num_clients)
