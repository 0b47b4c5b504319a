"""Detect, track and turn into trajectories what a camera saw (video, camera, images, det.txt, or emulated).

``fedvru perceive`` runs the on-vehicle chain of ``fedvru.perception.chain`` once and writes,
into ``--out``: ``tracks.csv`` (``frame,track_id,x1,y1,x2,y2,score,label``, boxes in pixels,
label = the track's majority vote, pedestrian or cyclist), ``trajectories.txt`` (ETH/UCY layout
``frame trajectory_id x y`` at 2.5 Hz, frame = 10 × the 0.4 s step), ``summary.json`` (counts,
units, ``chain_fps`` and per stage ``stages.<read|detect|track|trajectories|output>.busy_s``,
``.ms_per_frame`` and ``.workers``: busy time is summed over a stage's workers, so ``ms_per_frame``
is the time one frame spends in the stage, which passes a frame every ``ms_per_frame / workers``)
and the annotated preview (``preview.mp4`` or ``preview/NNNNNN.png``).
The ETH/UCY layout has no header, so the units are stated in summary.json and on stdout:
metres with ``--homography`` or ``--metres-per-pixel``, image pixels otherwise.

``--emulate ROWS.txt`` takes an ETH/UCY-format file of world positions instead: a virtual
camera, whose image→world mapping is ``--homography`` (or ``--metres-per-pixel`` for a top-down
view), sees each person as a noisy, sometimes missed detection among false positives
(``fedvru.perception.emulation``), and the detections go through the same tracker and trajectory
building. Like a det.txt replay it has no pixels, hence no preview.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import get_args

from fedvru.perception.calibration import load_calibration
from fedvru.perception.chain import DEFAULT_DETECTOR_WORKERS, DEFAULT_OPENCV_THREADS, VRU_LABELS, PerceptionConfig
from fedvru.perception.detection import Backend, DetectorSpec
from fedvru.perception.emulation import EmulatorConfig
from fedvru.perception.inputs import detector_spec, open_source
from fedvru.perception.kinds import SOURCE_KINDS, DetectorKind
from fedvru.perception.outputs import perceive_to_directory
from fedvru.perception.preview import PREVIEW_MODES
from fedvru.perception.sources import ETHUCY_VIDEO_FPS
from fedvru.perception.tracking import add_tracker_arguments, tracker_from_args

Options = tuple[tuple[str, str, type, str], ...]  # (flag, config field, type, help)
# the emulator options --emulate takes
EMULATOR_OPTIONS: Options = (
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
        "--confidence",
        type=float,
        default=DetectorSpec.confidence_threshold,
        help="detection threshold (default: %(default)s; lowered to the tracker's own floor if it uses weaker detections)",
    )
    detector.add_argument(
        "--backend",
        choices=get_args(Backend),
        default="opencv",
        help="runtime of an ONNX or Darknet model (a Darknet cfg + weights is converted to ONNX in memory for "
        "onnxruntime; default: %(default)s)",
    )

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
    run.add_argument(
        "--opencv-threads",
        type=int,
        default=DEFAULT_OPENCV_THREADS,
        help="OpenCV's thread pool (the detector's forward pass), shared by the detector workers; with --backend "
        "onnxruntime, each worker's session gets this many threads. The chain's stages run in threads of their own "
        "(default: %(default)s)",
    )
    run.add_argument(
        "--detector-workers",
        type=int,
        default=DEFAULT_DETECTOR_WORKERS,
        metavar="W",
        help="detectors, each with its own network, working on successive frames side by side; the tracker still "
        "sees every frame in order. Keep W × --opencv-threads within the cores (default: %(default)s)",
    )

    add_tracker_arguments(parser.add_argument_group("tracker"), PerceptionConfig().tracker)
    add_options(parser.add_argument_group("emulator (--emulate only)"), "emulator", EMULATOR_OPTIONS, EmulatorConfig())


def add_options(group: argparse._ArgumentGroup, prefix: str, options: Options, defaults: object) -> None:
    """Flags for fields of a config, left None unless given, so that one given where it does not apply shows."""
    for flag, name, value_type, help_text in options:
        default = getattr(defaults, name)
        group.add_argument(
            flag, type=value_type, dest=f"{prefix}_{name}", metavar=name.upper(), help=f"{help_text} (default: {default})"
        )


def given_options(args: argparse.Namespace, prefix: str, options: Options, applies: bool, refusal: str) -> dict[str, object]:
    """The fields the flags of ``add_options`` set; an error, ending in ``refusal``, when they do not apply."""
    given = {name: getattr(args, f"{prefix}_{name}") for _, name, _, _ in options}
    given = {name: value for name, value in given.items() if value is not None}
    if given and not applies:
        raise ValueError(", ".join(flag for flag, name, _, _ in options if name in given) + refusal)
    return given


def emulator_config(args: argparse.Namespace, kind: str) -> EmulatorConfig:
    """The emulator the flags set; they are an error with another source, where they would be ignored."""
    refusal = " set the detection emulator: they apply to --emulate only"
    return EmulatorConfig(**given_options(args, "emulator", EMULATOR_OPTIONS, kind == "emulated", refusal))


def run(args: argparse.Namespace) -> int:
    kind = next(kind for kind in SOURCE_KINDS if getattr(args, kind) is not None)  # the flags are named by kind
    config = PerceptionConfig(
        tracker=tracker_from_args(args, PerceptionConfig().tracker),
        classes=tuple(args.classes),
        max_frames=args.max_frames,
        opencv_threads=args.opencv_threads,
        detector_workers=args.detector_workers,
    )
    spec = detector_spec(
        args.model, args.weights, args.detector, args.input_size_px, args.confidence, args.backend,
        score_floor=config.tracker.detection_score_floor, threads=config.opencv_threads,
    )
    perceived = open_source(
        kind,
        getattr(args, kind),
        spec,
        load_calibration(args.homography, args.metres_per_pixel),
        args.fps,
        emulator_config(args, kind),
    )
    result, paths = perceive_to_directory(perceived, args.out, config, args.preview, progress=not args.no_progress)
    summary = result.summary()
    sys.stdout.write(
        f"{summary['frames']} frames in {summary['elapsed_s']} s ({summary['chain_fps']} frames/s through the chain): "
        f"{summary['tracks']} tracks ({summary['cyclist_tracks']} cyclists), {summary['trajectories']} trajectories, "
        f"{summary['windows']} windows; positions in {summary['units']}"
        + ("" if perceived.calibration.units == "m" else " (no --homography or --metres-per-pixel)")
        + "\n"
    )
    sys.stdout.write(f"busy ms per frame by stage (they overlap): {result.run.describe_stages()}\n")
    for path in paths.values():
        sys.stdout.write(f"wrote {path}\n")
    return 0
