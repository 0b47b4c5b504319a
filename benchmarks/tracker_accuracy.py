"""MOTA, IDF1 and identity switches of the trackers on the MOT15 sequences with ground truth.

Why: trajectories for the forecaster need identities that survive occlusions, which IDF1
measures and SORT's paper settings do not give (max_age 1 cuts a track at the first missed
frame). Issue goal: the default tracker (ocbyte) at least 0.10 IDF1 above the reference SORT at
equal or better MOTA, with one set of defaults for every sequence. Rows: the reference SORT
(max_age 1, min_hits 3), SORT coasting up to 30 frames, and ocbyte with its defaults, each on
the published det.txt, scored by py-motmetrics at IoU >= 0.5 against gt.txt.

These det.txt files hold only detections scoring >= 0.5, so ByteTrack's low-score stage gets
nothing here: what ocbyte gains on them comes from its OC-SORT parts and its track management.

    python benchmarks/tracker_accuracy.py [--data DIR] [--out DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
from dataclasses import asdict
from pathlib import Path

import numpy as np

from fedvru.perception.mot import clear_mot, read_mot_detections, read_mot_tracks, track_sequence, tracks_by_frame
from fedvru.perception.sort import SortConfig
from fedvru.perception.tracking import TrackerConfig

REPO_ROOT = Path(__file__).resolve().parent.parent
SEQUENCES = ("TUD-Campus", "TUD-Stadtmitte")
TRACKERS = {
    "sort (max_age 1)": TrackerConfig(kind="sort"),
    "sort (max_age 30)": TrackerConfig(kind="sort", sort=SortConfig(max_age=30)),
    "ocbyte": TrackerConfig(kind="ocbyte"),
}
IDF1_GAIN_GOAL = 0.10  # over the reference SORT, at equal or better MOTA


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    default_root = Path(os.environ.get("FEDVRU_DATASETS", REPO_ROOT.parent / "shared" / "datasets"))
    parser.add_argument("--data", type=Path, default=default_root / "mot15", help="MOT15 folder with <seq>/{det,gt}.txt")
    parser.add_argument("--out", type=Path, default=REPO_ROOT / "benchmarks" / "results", help="JSON output folder")
    args = parser.parse_args(argv)
    missing = [name for name in SEQUENCES if not (args.data / name / "gt.txt").exists()]
    if missing:
        parser.error(f"no {', '.join(missing)} with det.txt and gt.txt under {args.data}")
    results = []
    for sequence in SEQUENCES:
        detections = read_mot_detections(args.data / sequence / "det.txt")
        gt = read_mot_tracks(args.data / sequence / "gt.txt")
        for name, config in TRACKERS.items():
            metrics = clear_mot(gt, tracks_by_frame(track_sequence(detections, config)))
            results.append({"sequence": sequence, "tracker": name, **asdict(metrics)})
    reference = {r["sequence"]: r for r in results if r["tracker"] == "sort (max_age 1)"}
    goals = {
        r["sequence"]: {
            "idf1_gain": r["idf1"] - reference[r["sequence"]]["idf1"],
            "mota_gain": r["mota"] - reference[r["sequence"]]["mota"],
        }
        for r in results if r["tracker"] == "ocbyte"
    }
    for gain in goals.values():
        gain["met"] = gain["idf1_gain"] >= IDF1_GAIN_GOAL and gain["mota_gain"] >= 0.0
    summary = {
        "command": " ".join([Path(sys.executable).name, *sys.argv]),
        "machine": {"platform": platform.platform(), "python": platform.python_version(), "numpy": np.__version__},
        "metrics": "py-motmetrics, IoU >= 0.5; mota, idf1, precision, recall as fractions; motp = mean IoU of matches",
        "trackers": {name: asdict(config) for name, config in TRACKERS.items()},
        "results": results,
        "ocbyte_against_reference_sort": goals,
        "goal": f"IDF1 gain >= {IDF1_GAIN_GOAL} at MOTA gain >= 0 on every sequence",
    }
    sys.stdout.write(f"{'sequence':<16} {'tracker':<18} {'MOTA':>6} {'IDF1':>6} {'IDSW':>5} {'FP':>5} {'FN':>5} "
                     f"{'MOTP':>6}\n")
    for r in results:
        sys.stdout.write(f"{r['sequence']:<16} {r['tracker']:<18} {100 * r['mota']:>6.1f} {100 * r['idf1']:>6.1f} "
                         f"{r['idsw']:>5} {r['fp']:>5} {r['fn']:>5} {r['motp']:>6.3f}\n")
    for sequence, gain in goals.items():
        sys.stdout.write(f"ocbyte on {sequence}: IDF1 {gain['idf1_gain']:+.3f}, MOTA {gain['mota_gain']:+.3f} over "
                         f"sort (max_age 1); goal {'met' if gain['met'] else 'NOT met'}\n")
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "tracker_accuracy.json").write_text(json.dumps(summary, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
