"""SORT frames per second over the 11 MOT15 sequences, with the output checked against the reference.

Why: tracking runs on every camera frame of every vehicle, so it must be cheap, and being fast
only counts if the output stays identical to the reference SORT (``sort_reference.txt``).
Detection files are parsed before the clock starts; the time covers tracking every frame
(empty ones included) and formatting the MOTChallenge rows. Each sequence is run ``--repeats``
times and the fastest run counts, which filters out other load on a shared machine.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

from fedvru.perception.mot import format_mot_tracks, read_mot_detections, track_sequence

REPO_ROOT = Path(__file__).resolve().parent.parent
REFERENCE_FPS = 1800.0  # the reference implementation on these machines (issue text)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    default_root = Path(os.environ.get("FEDVRU_DATASETS", REPO_ROOT.parent / "shared" / "datasets"))
    parser.add_argument("--data", type=Path, default=default_root / "mot15", help="MOT15 folder with <seq>/det.txt")
    parser.add_argument("--repeats", type=int, default=3, help="runs per sequence; the fastest counts")
    parser.add_argument("--out", type=Path, default=REPO_ROOT / "benchmarks" / "results", help="JSON output folder")
    args = parser.parse_args(argv)
    sequences = sorted(p.parent for p in args.data.glob("*/det.txt"))
    if not sequences:
        parser.error(f"no <sequence>/det.txt under {args.data}")
    rows = []
    for folder in sequences:
        detections = read_mot_detections(folder / "det.txt")
        frames = max(detections)
        best_s = float("inf")
        for _ in range(args.repeats):
            started = time.perf_counter()
            text = format_mot_tracks(track_sequence(detections))
            best_s = min(best_s, time.perf_counter() - started)
        identical = text == (folder / "sort_reference.txt").read_text()
        rows.append({"sequence": folder.name, "frames": frames, "seconds": best_s, "fps": frames / best_s,
                     "identical_to_reference": identical})
    total_frames = sum(r["frames"] for r in rows)
    total_s = sum(r["seconds"] for r in rows)
    summary = {
        "command": " ".join([Path(sys.executable).name, *sys.argv]),
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version(), "load_average": os.getloadavg()},
        "sequences": rows,
        "total_frames": total_frames,
        "total_seconds": total_s,
        "fps": total_frames / total_s,
        "goal_fps": 2 * REFERENCE_FPS,
        "all_identical": all(r["identical_to_reference"] for r in rows),
    }
    for r in rows:
        sys.stdout.write(f"{r['sequence']:<16} {r['frames']:>5} frames {r['fps']:>8.0f} fps  "
                         f"{'identical' if r['identical_to_reference'] else 'DIFFERS'}\n")
    sys.stdout.write(f"all {len(rows)} sequences: {total_frames} frames in {total_s:.2f} s = {summary['fps']:.0f} fps "
                     f"(goal {summary['goal_fps']:.0f}); output identical: {summary['all_identical']}\n")
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "tracking_speed.json").write_text(json.dumps(summary, indent=2) + "\n")
    return 0 if summary["all_identical"] else 1


if __name__ == "__main__":
    raise SystemExit(main())
