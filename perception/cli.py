"""Detect, track and turn into trajectories what a camera saw (video, camera, images, det.txt, or emulated).

``fedvru perceive`` runs the on-vehicle chain of ``fedvru.perception.pipeline`` once and writes,
into ``--out``: ``tracks.csv`` (``frame,track_id,x1,y1,x2,y2,score,label``, boxes in pixels,
label = the track's majority vote, pedestrian or cyclist), ``trajectories.txt`` (ETH/UCY layout
``frame trajectory_id x y`` at 2.5 Hz, frame = 10 × the 0.4 s step), ``summary.json`` (counts,
frame rates, units) and the annotated preview (``preview.mp4`` or ``preview/NNNNNN.png``).
The ETH/UCY layout has no header, so the units are stated in summary.json and on stdout:
metres with ``--homography`` or ``--metres-per-pixel``, image pixels otherwise.

``--emulate ROWS.txt`` takes an ETH/UCY-format file of world positions instead: a virtual
camera, whose image→world mapping is ``--homography`` (or ``--metres-per-pixel`` for a top-down
view), sees each person as a noisy, sometimes missed detection among false positives
(``fedvru.perception.emulation``), and the detections go through the same SORT and trajectory
building. Like a det.txt replay it has no pixels, hence no preview.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import get_args

from fedvru.perception.detection import Backend, DetectorSpec
from fedvru.perception.emulation import EmulatorConfig
from fedvru.perception.kinds import SOURCE_KINDS, DetectorKind
from fedvru.perception.pipeline import (
    ETHUCY_VIDEO_FPS,
    PERCEPTION_SORT_CONFIG,
    PREVIEW_MODES,
    VRU_LABELS,
    PerceptionConfig,
    detector_spec,
    load_calibration,
    open_source,
    perceive_to_directory,
)
from fedvru.perception.sort import SortConfig

# (flag, EmulatorConfig field, type, help) of the emulator options --emulate takes
EMULATOR_OPTIONS: tuple[tuple[str, str, type, str], ...] = (
    ("--position-noise-px", "position_noise_px", float, "std of a box's ground point on each axis, pixels"),
    ("--size-noise-frac", "size_noise_frac", float, "std of the relative error of a box's width and height"),
    ("--miss-probability", "miss_probability", float, "probability that a person goes undetected in a frame"),
    ("--false-positives-per-frame", "false_positives_per_frame", float, "mean number of false person boxes a frame"),
    ("--emulator-seed", "seed", int, "seed of every random draw of the emulator"),
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sources = parser.add_mutually_exclusive_group(required=True)
    sources.add_argument("--video", type=Path, help="video file")
    sources.add_argument("--camera", type=int, metavar="INDEX", help="camera index (Ctrl-C ends the run, keeping its output)")
    sources.add_argument("--images", type=Path, metavar="DIR", help="folder of images in file-name order (needs --fps)")
    sources.add_argument("--det", type=Path, metavar="DET_TXT", help="MOTChallenge det.txt to replay (needs --fps)")
    sources.add_argument(
        "--emulate",
        type=Path,
        dest="emulated",
        metavar="ROWS_TXT",
        help="ETH/UCY-format world rows (frame ped_id x y, metres) seen by a virtual camera (needs --homography "
        "or --metres-per-pixel)",
    )
    parser.add_argument("--out", type=Path, required=True, help="folder for the tracks, trajectories, summary, preview")

    detector = parser.add_argument_group("detector")
    detector.add_argument("--model", type=Path, help="YOLO11 .onnx export, or a Darknet .cfg (with --weights)")
    detector.add_argument("--weights", type=Path, help="the Darknet .weights beside --model's .cfg")
    detector.add_argument("--detector", choices=get_args(DetectorKind), help="detector kind (default: from --model's suffix)")
    detector.add_argument("--input-size", type=int, dest="input_size_px", metavar="PX", help="network input side")
    detector.add_argument(
        "--confidence", type=float, default=DetectorSpec.confidence_threshold, help="detection threshold (default: %(default)s)"
    )
    detector.add_argument("--backend", choices=get_args(Backend), default="opencv", help="runtime of an ONNX model")

    world = parser.add_mutually_exclusive_group()
    world.add_argument("--homography", type=Path, help="image→world homography (ETH/UCY H.txt layout): metres")
    world.add_argument("--metres-per-pixel", type=float, help="scale of a top-down camera, instead of a homography")

    run = parser.add_argument_group("run")
    run.add_argument(
        "--fps",
        type=float,
        help="frame rate of the source (needed for --images, --det; overrides a video's; "
        f"--emulate: the virtual camera's, default {ETHUCY_VIDEO_FPS:g})",
    )
    run.add_argument("--max-frames", type=int, help="stop after this many frames")
    run.add_argument("--classes", nargs="+", choices=VRU_LABELS, default=list(VRU_LABELS), help="track labels to keep")
    run.add_argument("--preview", choices=PREVIEW_MODES, default="video", help="annotated preview (default: %(default)s)")
    run.add_argument("--no-progress", action="store_true", help="no progress bar")

    sort = parser.add_argument_group("SORT (defaults for trajectories: tracks coast up to 30 frames)")
    defaults = PERCEPTION_SORT_CONFIG
    sort.add_argument("--max-age", type=int, default=defaults.max_age, help="frames a track may coast unmatched")
    sort.add_argument("--min-hits", type=int, default=defaults.min_hits, help="matches before a track is reported")
    sort.add_argument("--iou-threshold", type=float, default=defaults.iou_threshold, help="minimum IoU of a match")

    emulator = parser.add_argument_group("emulator (--emulate only)")
    emulator_defaults = EmulatorConfig()
    for flag, name, value_type, help_text in EMULATOR_OPTIONS:
        default = getattr(emulator_defaults, name)
        emulator.add_argument(
            flag, type=value_type, dest=f"emulator_{name}", metavar=name.upper(), help=f"{help_text} (default: {default})"
        )


def emulator_config(args: argparse.Namespace, kind: str) -> EmulatorConfig:
    """The emulator the flags set; they are an error with another source, where they would be ignored."""
    given = {name: getattr(args, f"emulator_{name}") for _, name, _, _ in EMULATOR_OPTIONS}
    given = {name: value for name, value in given.items() if value is not None}
    if given and kind != "emulated":
        flags = ", ".join(flag for flag, name, _, _ in EMULATOR_OPTIONS if name in given)
        raise ValueError(f"{flags} set the detection emulator: they apply to --emulate only")
    return EmulatorConfig(**given)


def run(args: argparse.Namespace) -> int:
    kind = next(kind for kind in SOURCE_KINDS if getattr(args, kind) is not None)  # the flags are named by kind
    spec = detector_spec(args.model, args.weights, args.detector, args.input_size_px, args.confidence, args.backend)
    source, calibration = open_source(
        kind,
        getattr(args, kind),
        spec,
        load_calibration(args.homography, args.metres_per_pixel),
        args.fps,
        emulator_config(args, kind),
    )
    config = PerceptionConfig(
        sort=SortConfig(max_age=args.max_age, min_hits=args.min_hits, iou_threshold=args.iou_threshold),
        classes=tuple(args.classes),
        max_frames=args.max_frames,
    )
    result, paths = perceive_to_directory(
        source, calibration, args.out, config, args.preview, progress=not args.no_progress
    )
    summary = result.summary()
    sys.stdout.write(
        f"{summary['frames']} frames in {summary['elapsed_s']} s ({summary['chain_fps']} frames/s through the chain): "
        f"{summary['tracks']} tracks ({summary['cyclist_tracks']} cyclists), {summary['trajectories']} trajectories, "
        f"{summary['windows']} windows; positions in {summary['units']}"
        + ("" if calibration.units == "m" else " (no --homography or --metres-per-pixel)")
        + "\n"
    )
    for path in paths.values():
        sys.stdout.write(f"wrote {path}\n")
    return 0
