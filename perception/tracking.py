"""Which tracker a perception chain runs: one interface, chosen by name.

Every tracker takes a frame's (N, 5) [x1, y1, x2, y2, score] detections and reports a
``SortFrame`` (boxes, track ids, the detection each reported track took), so the chain, the
MOTChallenge runner and the benchmarks do not depend on which one runs. The default, ``ocbyte``,
keeps identities through occlusions (``fedvru.perception.ocbyte``); ``sort`` is the reference
SORT, reproduced to the digit.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Literal, Protocol, get_args

import numpy as np

from fedvru.perception.ocbyte import OcByteConfig, OcByteTracker
from fedvru.perception.sort import SortConfig, SortFrame, SortTracker

TrackerKind = Literal["ocbyte", "sort"]
TRACKER_KINDS: tuple[TrackerKind, ...] = get_args(TrackerKind)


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


def configure_tracker(
    kind: TrackerKind, *, max_age: int | None = None, min_hits: int | None = None, iou_threshold: float | None = None
) -> TrackerConfig:
    """A ``kind`` tracker with the track-management settings given, the tracker's own defaults for the rest.

    Both trackers have a coasting limit, a confirmation count and a minimum IoU of a match (for
    ``ocbyte`` that of its first stage), so one set of command-line options serves either.
    """
    section, iou_name = ("sort", "iou_threshold") if kind == "sort" else ("ocbyte", "match_iou")
    given = {"max_age": max_age, "min_hits": min_hits, iou_name: iou_threshold}
    config = TrackerConfig(kind=kind)
    tuned = replace(getattr(config, section), **{name: value for name, value in given.items() if value is not None})
    return replace(config, **{section: tuned})


def make_tracker(config: TrackerConfig) -> Tracker:
    """A fresh tracker of ``config.kind`` (ids from 1)."""
    return OcByteTracker(config.ocbyte) if config.kind == "ocbyte" else SortTracker(config.sort)
