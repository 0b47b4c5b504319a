"""What a run perceives, from the names the CLI and the client configuration give it: the detector,
the frame source and the calibration its trajectories are built with."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from fedvru.perception.calibration import Calibration
from fedvru.perception.detection import Backend, Detector, DetectorKind, DetectorSpec, load_detector
from fedvru.perception.emulation import EmulatorConfig
from fedvru.perception.kinds import SOURCE_KINDS, SourceKind
from fedvru.perception.sources import (
    ETHUCY_VIDEO_FPS,
    CaptureSource,
    FrameSource,
    ImageFolderSource,
    MotReplaySource,
    emulated_file_source,
)


@dataclass(frozen=True)
class PerceptionInput:
    """A source, the detector its pictures need (None: it carries detections) and its calibration."""

    source: FrameSource
    detector: Detector | None
    calibration: Calibration


def detector_spec(
    model: Path | None,
    weights: Path | None = None,
    kind: DetectorKind | None = None,
    input_size_px: int | None = None,
    confidence_threshold: float = DetectorSpec.confidence_threshold,
    backend: Backend = "opencv",
    score_floor: float | None = None,
    threads: int = DetectorSpec.threads,
) -> DetectorSpec | None:
    """The detector named by a model file (kind from its suffix: .onnx, or a Darknet .cfg beside
    its .weights) or by kind alone (hog); None when nothing names one (a det.txt replay).

    ``score_floor`` is the tracker's (``TrackerConfig.detection_score_floor``): a tracker that
    uses weak detections too must get them, so the detector keeps down to the lower of the two.
    Which people end up in trajectories is still the tracker's decision, not this threshold's.
    ``threads`` sizes an onnxruntime session (the chain's OpenCV threads, so that workers × threads fit the cores).
    """
    if kind is None:
        if model is None:
            if weights is not None:
                raise ValueError("Darknet .weights need their .cfg as the model")
            return None
        suffix = model.suffix.lower()
        if suffix not in (".onnx", ".cfg"):
            raise ValueError(f"cannot tell the detector from {model}: expected a YOLO11 .onnx or a Darknet .cfg")
        kind = "onnx" if suffix == ".onnx" else "darknet"
    if kind == "darknet" and weights is None:
        raise ValueError("a Darknet model needs its .weights file beside the .cfg")
    if kind != "darknet" and weights is not None:
        raise ValueError(f"only Darknet models take a .weights file, not {kind!r}")
    if kind == "hog" and model is not None:
        raise ValueError("the HOG detector takes no model file")
    model_path, config_path = (weights, model) if kind == "darknet" else (model, None)
    return DetectorSpec(
        kind,
        model_path=model_path,
        config_path=config_path,
        input_size_px=input_size_px,
        confidence_threshold=confidence_threshold if score_floor is None else min(confidence_threshold, score_floor),
        backend=backend,
        threads=threads,
    )


def open_source(
    kind: SourceKind,
    location: str | Path,
    detector: DetectorSpec | None,
    calibration: Calibration,
    fps: float | None = None,
    emulator: EmulatorConfig = EmulatorConfig(),
) -> PerceptionInput:
    """The source a kind and location name, its detector, and the calibration its trajectories are built with.

    A video file, a camera index, an image folder, a det.txt, or an ETH/UCY-format file whose
    detections are emulated (``emulator``; ``fps`` is then the virtual camera's, by default
    ETH/UCY's video rate). Only an emulated source changes the calibration: its virtual camera
    frames the rows. Sources with pixels need a detector and load it now, so a missing model
    fails before any frame.
    """
    if kind in ("det", "emulated"):
        if detector is not None:
            what = "a det.txt replay" if kind == "det" else "an emulated source"
            raise ValueError(f"{what} brings its own detections: a detector does not apply")
        if kind == "emulated":
            camera_fps = ETHUCY_VIDEO_FPS if fps is None else fps
            source, virtual_camera = emulated_file_source(Path(location), calibration, camera_fps, emulator)
            return PerceptionInput(source, None, virtual_camera)
        return PerceptionInput(MotReplaySource(Path(location), fps), None, calibration)
    if kind not in SOURCE_KINDS:
        raise ValueError(f"unknown source kind {kind!r}; expected one of {SOURCE_KINDS}")
    if detector is None:
        raise ValueError(f"a {kind} source needs a detector: a model (.onnx, or Darknet .cfg + .weights) or hog")
    loaded = load_detector(detector)
    source: FrameSource
    if kind == "images":
        source = ImageFolderSource(Path(location), fps)
    elif kind == "camera":
        try:
            index = int(location)
        except ValueError:
            raise ValueError(f"a camera is named by its index (0, 1, ...), got {location!r}") from None
        source = CaptureSource(index, fps)
    else:
        source = CaptureSource(Path(location), fps)
    return PerceptionInput(source, loaded, calibration)
