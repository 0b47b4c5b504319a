"""Tracker frames per second over the MOT15 sequences: the reference SORT, ours, and ocbyte, side by side.

Why: tracking runs on every camera frame of every vehicle, so it must be cheap, and being fast
only counts if the output stays identical to the reference SORT (``sort_reference.txt``). The
reference is run here, not quoted: ``reference_sort.py`` beside this file rebuilds its structure
(one filterpy ``KalmanFilter`` per track), and its output is checked against ``sort_reference.txt``
too, so the speed-up is measured against the real thing on the same machine and load. The goal
is twice the reference's frames per second; ocbyte (the default tracker, more work per frame)
is timed beside them.

Detection files are parsed before the clock starts; the time covers tracking every frame (empty
ones included) and formatting the MOTChallenge rows. Each tracker runs each sequence
``--repeats`` times and the fastest run counts, which filters out other load on a shared machine.
Needs filterpy, from the dev extra (``pip install -e '.[dev]'``).

    python benchmarks/tracking_speed.py [--data DIR] [--repeats 3] [--out DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from collections.abc import Callable, Mapping
from pathlib import Path

import numpy as np

from reference_sort import Sort  # beside this file; fails with a clear message without filterpy

from fedvru.perception.mot import TrackRow, format_mot_tracks, read_mot_detections, track_sequence
from fedvru.perception.tracking import TrackerConfig

REPO_ROOT = Path(__file__).resolve().parent.parent
SPEED_UP_GOAL = 2.0  # ours against the reference, frames per second


def reference_rows(detections: Mapping[int, np.ndarray]) -> list[TrackRow]:
    """The reference SORT over frames 1..last, as its own script feeds it."""
    tracker = Sort()
    empty = np.empty((0, 5))
    rows = []
    for frame in range(1, max(detections) + 1):
        for x1, y1, x2, y2, track_id in tracker.update(detections.get(frame, empty)).tolist():
            rows.append(TrackRow(frame, int(track_id), x1, y1, x2 - x1, y2 - y1))
    return rows


TRACKERS: dict[str, Callable[[Mapping[int, np.ndarray]], list[TrackRow]]] = {
    "reference": reference_rows,
    "sort": lambda detections: track_sequence(detections, TrackerConfig(kind="sort")),
    "ocbyte": lambda detections: track_sequence(detections, TrackerConfig(kind="ocbyte")),
}
CHECKED = ("reference", "sort")  # the trackers whose output must equal sort_reference.txt


def machine() -> dict[str, object]:
    return {"cpus": os.cpu_count(), "platform": platform.platform(), "python": platform.python_version(),
            "numpy": np.__version__, "load_average": os.getloadavg()}


def fastest_s(run: Callable[[], str], repeats: int) -> tuple[float, str]:
    """The fastest of ``repeats`` timed calls and what the call returned."""
    best_s, text = float("inf"), ""
    for _ in range(repeats):
        started = time.perf_counter()
        text = run()
        best_s = min(best_s, time.perf_counter() - started)
    return best_s, text


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    default_root = Path(os.environ.get("FEDVRU_DATASETS", REPO_ROOT.parent / "shared" / "datasets"))
    parser.add_argument("--data", type=Path, default=default_root / "mot15", help="MOT15 folder with <seq>/det.txt")
    parser.add_argument("--repeats", type=int, default=3, help="runs per sequence and tracker; the fastest counts")
    parser.add_argument("--out", type=Path, default=REPO_ROOT / "benchmarks" / "results", help="JSON output folder")
    args = parser.parse_args(argv)
    sequences = sorted(p.parent for p in args.data.glob("*/det.txt"))
    if not sequences:
        parser.error(f"no <sequence>/det.txt under {args.data}")
    rows = []
    for folder in sequences:
        detections = read_mot_detections(folder / "det.txt")
        reference_text = (folder / "sort_reference.txt").read_text()
        row: dict[str, object] = {"sequence": folder.name, "frames": max(detections)}
        for name, tracker in TRACKERS.items():
            seconds, text = fastest_s(lambda: format_mot_tracks(tracker(detections)), args.repeats)
            row[name] = {"seconds": seconds, "fps": row["frames"] / seconds}
            if name in CHECKED:
                row[name]["identical_to_reference"] = text == reference_text
        rows.append(row)
    total_frames = sum(r["frames"] for r in rows)
    totals = {name: {"seconds": sum(r[name]["seconds"] for r in rows)} for name in TRACKERS}
    for name, total in totals.items():
        total["fps"] = total_frames / total["seconds"]
    summary = {
        "command": " ".join([Path(sys.executable).name, *sys.argv]),
        "machine": machine(),
        "sequences": rows,
        "total_frames": total_frames,
        "totals": totals,
        "fps": totals["sort"]["fps"],
        "speed_up_over_reference": totals["sort"]["fps"] / totals["reference"]["fps"],
        "goal_speed_up": SPEED_UP_GOAL,
        "all_identical": all(r[name]["identical_to_reference"] for r in rows for name in CHECKED),
    }
    sys.stdout.write(f"{'sequence':<16} {'frames':>6} " + " ".join(f"{name + ' fps':>14}" for name in TRACKERS) + "\n")
    for r in rows:
        cells = " ".join(f"{r[name]['fps']:>14.0f}" for name in TRACKERS)
        flags = "" if all(r[name]["identical_to_reference"] for name in CHECKED) else "  DIFFERS"
        sys.stdout.write(f"{r['sequence']:<16} {r['frames']:>6} {cells}{flags}\n")
    cells = " ".join(f"{totals[name]['fps']:>14.0f}" for name in TRACKERS)
    sys.stdout.write(f"{'all':<16} {total_frames:>6} {cells}\n")
    sys.stdout.write(f"sort is {summary['speed_up_over_reference']:.1f}x the reference (goal {SPEED_UP_GOAL:.0f}x); "
                     f"reference and sort output identical to sort_reference.txt: {summary['all_identical']}\n")
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "tracking_speed.json").write_text(json.dumps(summary, indent=2) + "\n")
    return 0 if summary["all_identical"] else 1


if __name__ == "__main__":
    raise SystemExit(main())
