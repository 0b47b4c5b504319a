"""Track MOTChallenge detections with SORT and write MOTChallenge tracks.

MOTChallenge text files (one box a line: ``frame,id,bb_left,bb_top,bb_width,bb_height,conf,
x,y,z``, 1-based frames) are the common currency of tracking benchmarks, so reading and
writing them lets SORT be checked against the reference outputs and ground truth of MOT15;
``clear_mot`` scores a tracker with the CLEAR MOT metrics (Bernardin & Stiefelhagen 2008)
the way py-motmetrics does, without that dependency.
"""

from __future__ import annotations

import argparse
import logging
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np
from scipy.optimize import linear_sum_assignment

from fedvru.common.files import atomic_write
from fedvru.perception.sort import SortConfig, SortTracker, iou_matrix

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
    """CLEAR MOT scores; ``motp`` is the mean IoU of matched pairs (MOTChallenge's convention,
    py-motmetrics reports 1 − this)."""

    mota: float
    motp: float
    idsw: int
    fp: int
    fn: int
    num_gt: int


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


def track_sequence(detections_by_frame: Mapping[int, np.ndarray], config: SortConfig = SortConfig()) -> list[TrackRow]:
    """SORT over frames 1..last, feeding empty arrays to frames without detections.

    Starting at frame 1 (not the first frame with detections) matters: SORT reports new tracks
    at once during its first ``min_hits`` frames.
    """
    if not detections_by_frame:
        return []
    if min(detections_by_frame) < 1:
        raise ValueError(f"frames are 1-based, got frame {min(detections_by_frame)}")
    tracker = SortTracker(config)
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
    """CLEAR MOT over frame → (N, 5) [x1, y1, x2, y2, id] ground truth and hypotheses.

    Per frame, as py-motmetrics does: each object keeps its last matched hypothesis if both are
    present with IoU ≥ threshold; the rest are matched by Hungarian assignment (as many pairs as
    possible, then the smallest total 1 − IoU); a new pair whose object was last matched to
    another hypothesis is an identity switch. Unmatched objects are misses, unmatched
    hypotheses false positives.
    """
    empty = np.empty((0, 5))
    last_match: dict[int, int] = {}
    fp = fn = idsw = num_gt = 0
    matched_ious: list[float] = []
    for frame in sorted(set(gt_by_frame) | set(tracks_by_frame)):
        gt = np.asarray(gt_by_frame.get(frame, empty), dtype=float).reshape(-1, 5)
        hyp = np.asarray(tracks_by_frame.get(frame, empty), dtype=float).reshape(-1, 5)
        gt_ids = gt[:, 4].astype(np.int64).tolist()
        hyp_ids = hyp[:, 4].astype(np.int64).tolist()
        iou = iou_matrix(gt[:, :4], hyp[:, :4])
        valid = iou >= iou_threshold
        free_gt = np.ones(len(gt_ids), dtype=bool)
        free_hyp = np.ones(len(hyp_ids), dtype=bool)
        pairs = []
        for i, gt_id in enumerate(gt_ids):
            if gt_id in last_match and last_match[gt_id] in hyp_ids:
                j = hyp_ids.index(last_match[gt_id])
                if free_hyp[j] and valid[i, j]:
                    free_gt[i] = free_hyp[j] = False
                    pairs.append((i, j))
        open_pairs = valid & free_gt[:, None] & free_hyp[None, :]
        if open_pairs.any():
            # an invalid pair costs more than any set of valid ones (each valid one costs ≤ 1)
            cost = np.where(open_pairs, 1.0 - iou, min(iou.shape) + 1.0)
            for i, j in zip(*linear_sum_assignment(cost)):
                if open_pairs[i, j]:
                    idsw += int(gt_ids[i] in last_match and last_match[gt_ids[i]] != hyp_ids[j])
                    free_gt[i] = free_hyp[j] = False
                    pairs.append((i, j))
        for i, j in pairs:
            last_match[gt_ids[i]] = hyp_ids[j]
            matched_ious.append(float(iou[i, j]))
        fn += int(free_gt.sum())
        fp += int(free_hyp.sum())
        num_gt += len(gt_ids)
    mota = 1.0 - (fn + fp + idsw) / num_gt if num_gt else float("nan")
    motp = float(np.mean(matched_ious)) if matched_ious else float("nan")
    return MotMetrics(mota=mota, motp=motp, idsw=idsw, fp=fp, fn=fn, num_gt=num_gt)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    defaults = SortConfig()
    parser.add_argument("--det", type=Path, required=True, help="MOTChallenge detections (det.txt)")
    parser.add_argument("--out", type=Path, required=True, help="where to write the tracks (MOTChallenge format)")
    parser.add_argument("--max-age", type=int, default=defaults.max_age, help="frames a track may coast unmatched")
    parser.add_argument("--min-hits", type=int, default=defaults.min_hits, help="matches before a track is reported")
    parser.add_argument("--iou-threshold", type=float, default=defaults.iou_threshold, help="minimum IoU of a match")


def run(args: argparse.Namespace) -> int:
    config = SortConfig(max_age=args.max_age, min_hits=args.min_hits, iou_threshold=args.iou_threshold)
    detections = read_mot_detections(args.det)
    rows = track_sequence(detections, config)
    write_mot_tracks(args.out, rows)
    logger.info(
        "tracked %d frames: %d boxes of %d tracks written to %s",
        max(detections, default=0),
        len(rows),
        len({row.track_id for row in rows}),
        args.out,
    )
    return 0
