"""Which tracker a perception chain runs: one interface, chosen by name.

Every tracker takes a frame's (N, 5) [x1, y1, x2, y2, score] detections and reports a
``SortFrame`` (boxes, track ids, the detection each reported track took), so the chain, the
MOTChallenge runner and the benchmarks do not depend on which one runs. The default, ``ocbyte``,
keeps identities through occlusions (``fedvru.perception.ocbyte``); ``sort`` is the reference
SORT, reproduced to the digit.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass, field, replace
from typing import Protocol

import numpy as np

from fedvru.perception.kinds import TRACKER_KINDS, TrackerKind
from fedvru.perception.ocbyte import OcByteConfig, OcByteTracker
from fedvru.perception.sort import SortConfig, SortFrame, SortTracker



class Tracker(Protocol):
    def step(self, detections: np.ndarray) -> SortFrame:
        """One frame: (N, 5) [x1, y1, x2, y2, score] detections (empty frames included) → reported tracks."""
        ...


@dataclass(frozen=True)
class TrackerConfig:
    """The tracker's kind and its parameters (only those of ``kind`` are used)."""

    kind: TrackerKind = "ocbyte"
    sort: SortConfig = field(default_factory=SortConfig)
    ocbyte: OcByteConfig = field(default_factory=OcByteConfig)

    def __post_init__(self) -> None:
        if self.kind not in TRACKER_KINDS:
            raise ValueError(f"unknown tracker {self.kind!r}; expected one of {', '.join(TRACKER_KINDS)}")

    @property
    def detection_score_floor(self) -> float | None:
        """The lowest detection score the tracker uses (the detector keeps down to it); None: the detector's own.

        ``ocbyte`` continues tracks with low-score detections (ByteTrack), so the detector must not drop them.
        """
        return self.ocbyte.low_score if self.kind == "ocbyte" else None


_IOU_FIELDS = {"sort": "iou_threshold", "ocbyte": "match_iou"}  # the minimum IoU of a (first-stage) match


def configure_tracker(
    kind: TrackerKind,
    base: TrackerConfig = TrackerConfig(),
    *,
    max_age: int | None = None,
    min_hits: int | None = None,
    iou_threshold: float | None = None,
) -> TrackerConfig:
    """``base`` with its kind set to ``kind`` and that tracker's track-management settings given, the rest as in ``base``.

    Both trackers have a coasting limit, a confirmation count and a minimum IoU of a match (for
    ``ocbyte`` that of its first stage), so one set of command-line options serves either.
    """
    given = {"max_age": max_age, "min_hits": min_hits, _IOU_FIELDS[kind]: iou_threshold}
    tuned = replace(getattr(base, kind), **{name: value for name, value in given.items() if value is not None})
    return replace(base, kind=kind, **{kind: tuned})


def add_tracker_arguments(parser: argparse.ArgumentParser | argparse._ArgumentGroup, base: TrackerConfig) -> None:
    """``--tracker`` and the track-management flags of either tracker, their defaults those of ``base``."""
    defaults = {kind: getattr(base, kind) for kind in TRACKER_KINDS}

    def default_of(name: str) -> str:
        fields = {kind: _IOU_FIELDS[kind] if name == "iou_threshold" else name for kind in TRACKER_KINDS}
        return ", ".join(f"{kind} {getattr(defaults[kind], fields[kind])}" for kind in TRACKER_KINDS)

    parser.add_argument("--tracker", choices=TRACKER_KINDS, default=base.kind,
                        help="ocbyte keeps identities through occlusions; sort is the reference SORT (default: %(default)s)")
    parser.add_argument("--max-age", type=int, help=f"frames a track may coast unmatched (default: {default_of('max_age')})")
    parser.add_argument("--min-hits", type=int, help=f"matches before a track is reported (default: {default_of('min_hits')})")
    parser.add_argument("--iou-threshold", type=float,
                        help=f"minimum IoU of a (first-stage) match (default: {default_of('iou_threshold')})")


def tracker_from_args(args: argparse.Namespace, base: TrackerConfig) -> TrackerConfig:
    """The tracker the flags of ``add_tracker_arguments`` chose."""
    return configure_tracker(args.tracker, base, max_age=args.max_age, min_hits=args.min_hits, iou_threshold=args.iou_threshold)


def make_tracker(config: TrackerConfig) -> Tracker:
    """A fresh tracker of ``config.kind`` (ids from 1)."""
    return OcByteTracker(config.ocbyte) if config.kind == "ocbyte" else SortTracker(config.sort)
