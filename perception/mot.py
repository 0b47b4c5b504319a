"""Track MOTChallenge detections (ocbyte or the reference SORT) and write MOTChallenge tracks.

MOTChallenge text files (one box a line: ``frame,id,bb_left,bb_top,bb_width,bb_height,conf,
x,y,z``, 1-based frames) are the common currency of tracking benchmarks, so reading and
writing them lets the trackers (``--tracker``: the default ``ocbyte``, or the reference
``sort``) be checked against the reference outputs and ground truth of MOT15. ``clear_mot``
scores a tracker with py-motmetrics, the scorer the MOT15 reference figures come from: CLEAR MOT
(Bernardin & Stiefelhagen 2008) and the identity measures IDF1 (Ristani et al. 2016).

py-motmetrics 1.4.0 calls ``np.asfarray``, gone in NumPy 2, only in its own ``iou_matrix``;
the distances here come from ``fedvru.perception.sort.iou_matrix`` instead, so it runs on
NumPy 2 without a shim or a pin.
"""

from __future__ import annotations

import argparse
import logging
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np

from fedvru.common.files import atomic_write
from fedvru.perception.sort import SortConfig, iou_matrix
from fedvru.perception.tracking import TrackerConfig, add_tracker_arguments, make_tracker, tracker_from_args

logger = logging.getLogger(__name__)

MIN_COLUMNS = 7  # frame, id, bb_left, bb_top, bb_width, bb_height, conf (x, y, z are optional)


class TrackRow(NamedTuple):
    """One reported box of a track, in MOTChallenge's left/top/width/height layout."""

    frame: int
    track_id: int
    left: float
    top: float
    width: float
    height: float


@dataclass(frozen=True)
class MotMetrics:
    """CLEAR MOT and identity scores, as fractions; ``motp`` is the mean IoU of matched pairs
    (MOTChallenge's convention, py-motmetrics reports 1 − this)."""

    mota: float
    motp: float
    idf1: float  # F1 of the best one-to-one assignment of whole tracks to whole objects
    idsw: int
    fp: int
    fn: int
    num_gt: int
    precision: float  # matched hypotheses / hypotheses
    recall: float  # matched objects / objects


def _read_mot_rows(path: Path) -> np.ndarray:
    """(K, 7) float rows [frame, id, left, top, width, height, conf]; ValueError names file:line."""
    rows = []
    with Path(path).open() as handle:
        for number, line in enumerate(handle, start=1):
            if not line.strip():
                continue
            fields = line.split(",")
            if len(fields) < MIN_COLUMNS:
                raise ValueError(f"{path}:{number}: expected at least {MIN_COLUMNS} fields, got {len(fields)}")
            try:
                values = [float(field) for field in fields[:MIN_COLUMNS]]
            except ValueError:
                raise ValueError(f"{path}:{number}: non-numeric field in {line.strip()!r}") from None
            if not np.isfinite(values).all():
                raise ValueError(f"{path}:{number}: non-finite value in {line.strip()!r}")
            frame, _, _, _, width, height, _ = values
            if frame != int(frame) or frame < 1:
                raise ValueError(f"{path}:{number}: frame must be a positive integer, got {fields[0]!r}")
            if width <= 0 or height <= 0:
                raise ValueError(f"{path}:{number}: box width and height must be positive, got {width}, {height}")
            rows.append(values)
    return np.array(rows, dtype=float).reshape(-1, MIN_COLUMNS)


def _group_by_frame(frames: np.ndarray, values: np.ndarray) -> dict[int, np.ndarray]:
    """Rows of ``values`` keyed by frame, in file order within a frame."""
    return {int(frame): values[frames == frame] for frame in np.unique(frames)}


def _corner_boxes(rows: np.ndarray) -> np.ndarray:
    """left, top, width, height → x1, y1, x2, y2 (x2 = left + width, as the reference does)."""
    return np.column_stack((rows[:, 2], rows[:, 3], rows[:, 2] + rows[:, 4], rows[:, 3] + rows[:, 5]))


def read_mot_detections(path: Path) -> dict[int, np.ndarray]:
    """A det.txt as frame → (N, 5) [x1, y1, x2, y2, score]."""
    rows = _read_mot_rows(path)
    return _group_by_frame(rows[:, 0], np.column_stack((_corner_boxes(rows), rows[:, 6])))


def read_mot_tracks(path: Path) -> dict[int, np.ndarray]:
    """A gt.txt or tracker output as frame → (N, 5) [x1, y1, x2, y2, id].

    Rows with conf 0 are dropped: from MOT16 on, that flag marks ground truth to ignore
    (MOT15's gt files and tracker outputs carry 1 everywhere).
    """
    rows = _read_mot_rows(path)
    rows = rows[rows[:, 6] != 0]
    return _group_by_frame(rows[:, 0], np.column_stack((_corner_boxes(rows), rows[:, 1])))


def track_sequence(
    detections_by_frame: Mapping[int, np.ndarray], config: TrackerConfig | SortConfig = TrackerConfig()
) -> list[TrackRow]:
    """A fresh tracker over frames 1..last, feeding empty arrays to frames without detections.

    A ``SortConfig`` means SORT with it. Starting at frame 1 (not the first frame with
    detections) matters: both trackers confirm new tracks at once during their first
    ``min_hits`` frames.
    """
    if not detections_by_frame:
        return []
    if min(detections_by_frame) < 1:
        raise ValueError(f"frames are 1-based, got frame {min(detections_by_frame)}")
    tracker = make_tracker(TrackerConfig(kind="sort", sort=config) if isinstance(config, SortConfig) else config)
    empty = np.empty((0, 5))
    rows = []
    for frame in range(1, max(detections_by_frame) + 1):
        reported = tracker.step(detections_by_frame.get(frame, empty))
        for (x1, y1, x2, y2), track_id in zip(reported.boxes.tolist(), reported.track_ids.tolist()):
            rows.append(TrackRow(frame, track_id, x1, y1, x2 - x1, y2 - y1))
    return rows


def format_mot_tracks(rows: Iterable[TrackRow]) -> str:
    """MOTChallenge lines ``frame,id,x,y,w,h,1,-1,-1,-1`` with boxes to 2 decimals, as the reference writes."""
    return "".join(
        f"{row.frame},{row.track_id},{row.left:.2f},{row.top:.2f},{row.width:.2f},{row.height:.2f},1,-1,-1,-1\n"
        for row in rows
    )


def write_mot_tracks(path: Path, rows: Iterable[TrackRow]) -> None:
    atomic_write(Path(path), format_mot_tracks(rows).encode())


def tracks_by_frame(rows: Iterable[TrackRow]) -> dict[int, np.ndarray]:
    """Track rows as frame → (N, 5) [x1, y1, x2, y2, id], the layout ``clear_mot`` takes."""
    grouped: dict[int, list[list[float]]] = {}
    for row in rows:
        grouped.setdefault(row.frame, []).append(
            [row.left, row.top, row.left + row.width, row.top + row.height, float(row.track_id)]
        )
    return {frame: np.array(boxes) for frame, boxes in grouped.items()}


def clear_mot(
    gt_by_frame: Mapping[int, np.ndarray], tracks_by_frame: Mapping[int, np.ndarray], iou_threshold: float = 0.5
) -> MotMetrics:
    """MOTA, MOTP, IDF1 and their counts over frame → (N, 5) [x1, y1, x2, y2, id] ground truth and hypotheses.

    py-motmetrics' accumulator does the matching (an object keeps its hypothesis while their IoU
    stays ≥ ``iou_threshold``, the rest by Hungarian assignment; a changed pairing is an identity
    switch); only pairs with IoU ≥ ``iou_threshold`` may match.
    """
    import motmetrics  # with pandas, seconds of import that only scoring needs

    empty = np.empty((0, 5))
    accumulator = motmetrics.MOTAccumulator(auto_id=False)
    for frame in sorted(set(gt_by_frame) | set(tracks_by_frame)):
        gt = np.asarray(gt_by_frame.get(frame, empty), dtype=float).reshape(-1, 5)
        hyp = np.asarray(tracks_by_frame.get(frame, empty), dtype=float).reshape(-1, 5)
        distances = 1.0 - iou_matrix(gt[:, :4], hyp[:, :4])
        distances[distances > 1.0 - iou_threshold] = np.nan  # NaN: may not match
        accumulator.update(gt[:, 4].astype(np.int64), hyp[:, 4].astype(np.int64), distances, frameid=frame)
    names = ["mota", "motp", "idf1", "num_switches", "num_false_positives", "num_misses", "num_objects",
             "precision", "recall"]
    scores = motmetrics.metrics.create().compute(accumulator, metrics=names).iloc[0]
    return MotMetrics(
        mota=float(scores["mota"]),
        motp=1.0 - float(scores["motp"]),
        idf1=float(scores["idf1"]),
        idsw=int(scores["num_switches"]),
        fp=int(scores["num_false_positives"]),
        fn=int(scores["num_misses"]),
        num_gt=int(scores["num_objects"]),
        precision=float(scores["precision"]),
        recall=float(scores["recall"]),
    )


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--det", type=Path, required=True, help="MOTChallenge detections (det.txt)")
    parser.add_argument("--out", type=Path, required=True, help="where to write the tracks (MOTChallenge format)")
    add_tracker_arguments(parser, TrackerConfig())


def run(args: argparse.Namespace) -> int:
    config = tracker_from_args(args, TrackerConfig())
    detections = read_mot_detections(args.det)
    rows = track_sequence(detections, config)
    write_mot_tracks(args.out, rows)
    logger.info(
        "%s tracked %d frames: %d boxes of %d tracks written to %s",
        args.tracker,
        max(detections, default=0),
        len(rows),
        len({row.track_id for row in rows}),
        args.out,
    )
    return 0
