"""VRU detection on camera frames: YOLO11 (ONNX), Darknet YOLO and a HOG fallback behind one interface.

Every detector maps a BGR frame to ``Detections`` in frame pixels with COCO class ids, so
tracking (``fedvru.perception.sort``) and trajectory building never see which network ran:

- ``onnx``: an Ultralytics YOLO11 detection export. Input 1×3×S×S RGB in [0, 1], the frame
  letterboxed (aspect kept, centred, padded with 114) exactly as Ultralytics does; output
  1×(4+nc)×A with A = Σ (S/stride)² over strides 8, 16, 32 (8400 at S = 640): cx, cy, w, h in
  input pixels, then nc sigmoid class scores, no objectness, no NMS. The layout is checked at
  load so that another head (say YOLO26's end-to-end 1×300×6) is refused, not decoded as
  garbage. Runs on OpenCV DNN, or onnxruntime when installed.
- ``darknet``: cfg + weights through ``cv2.dnn.readNetFromDarknet`` (OpenCV 4.x only: 5.x
  dropped the importer and HOG, hence the pin to 4.x), or on onnxruntime as an ONNX graph built
  in memory from the same files (``fedvru.perception.darknet_onnx``; XL @608 on one thread
  spends 58 ms a frame in the detector against OpenCV's 144 ms, benchmarks/perception_speed.py). The frame is stretched to the
  input (Darknet's default, no letterbox); region rows are OpenCV's on both runtimes: [cx, cy,
  w, h relative to the input, objectness, class scores], the class columns already objectness ×
  class probability.
- ``hog``: OpenCV's Dalal–Triggs people detector, weight-free. Its boxes are the 64×128
  training window, which holds about 16 px of margin around the person on every side
  (Dalal & Triggs 2005), so they are shrunk by 16/64 of the width and 16/128 of the height on
  each side to fit the person. The window's person is 96 px tall and the image pyramid only
  shrinks, so by default the frame is upscaled for people down to 38 px. Its scores are SVM
  margins, not probabilities: the confidence threshold applies to the margin.

No detector sets OpenCV's thread count: the chain decides it for all its stages at once. An
onnxruntime session has a pool of its own, sized by ``DetectorSpec.threads`` (intra-op; inter-op
1), which the CLI sets from the chain's ``--opencv-threads``, so that W workers × threads stay
within the cores (onnxruntime's default is one thread per core in every session). A detector's
network is not safe to share between threads (``cv2.dnn.Net`` keeps its input and buffers in
itself), so a chain with several detector workers gives each a ``replica()``, with a network or
session of its own.

All three share one post-processing: best class per box, confidence > τ (0.4 by default,
strict like Ultralytics), only the kept classes, class-aware greedy NMS, boxes mapped back to
the frame and clipped. Cyclists are persons riding a bicycle (``cyclist_flags``), decided per
track by majority vote (``TrackLabelVoter``) because a single frame's geometry is noisy.
"""

from __future__ import annotations

import errno
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol, Self

import cv2
import numpy as np

from fedvru.perception.kinds import Backend, DetectorKind
from fedvru.perception.sort import iou_matrix

COCO_PERSON = 0
COCO_BICYCLE = 1
COCO_MOTORCYCLE = 3
VRU_CLASS_IDS: tuple[int, ...] = (COCO_PERSON, COCO_BICYCLE)
VRU_CLASS_IDS_WITH_MOTORCYCLE: tuple[int, ...] = (COCO_PERSON, COCO_BICYCLE, COCO_MOTORCYCLE)

PEDESTRIAN = "pedestrian"
CYCLIST = "cyclist"

LETTERBOX_PAD_VALUE = 114  # Ultralytics' grey
YOLO11_STRIDES = (8, 16, 32)
YOLO11_INPUT_SIZE_PX = 640
MAX_NMS_CANDIDATES = 30000  # Ultralytics' cap on boxes entering NMS
# NMS IoU defaults of each model's own tooling: Ultralytics 0.7, Darknet 0.45. At 0.7 YOLO-Fastest's
# two heads leave ~1.7 duplicate boxes per PETS09 frame (pairs at IoU 0.5–0.7 on one walker).
DEFAULT_NMS_IOU_THRESHOLDS: dict[str, float] = {"onnx": 0.7, "darknet": 0.45, "hog": 0.45}

# HOG window 64×128 with ~16 px of margin around the person on each side (Dalal & Triggs 2005),
# so the person it fits is 96 px tall.
HOG_MARGIN_X_FRAC = 16 / 64
HOG_MARGIN_Y_FRAC = 16 / 128
HOG_WINDOW_PERSON_HEIGHT_PX = 128 * (1 - 2 * HOG_MARGIN_Y_FRAC)
# HOG's image pyramid only shrinks, so nobody shorter than the window's person is found: by default
# the frame is upscaled to bring a person this tall up to it. Measured on the PETS09 video (people
# 37–96 px) against YOLO-Fastest-XL at 608 px: see HogPeopleDetector.
HOG_MIN_PERSON_HEIGHT_PX = 38  # PETS09's smallest walkers
HOG_PYRAMID_SCALE = 1.2  # between pyramid levels: OpenCV's 1.05 costs 3× the time, 1.3 finds 1/6 fewer
HOG_WINDOW_STRIDE_PX = 8  # OpenCV's block stride, the finest it allows; 16 loses most people
HOG_PADDING_PX = 8  # windows may reach past the frame's edge; nearly free
# OpenCV merges overlapping windows and keeps clusters of more than this many: its default 2 drops
# people seen by few windows at step 1.2 (recall 0.69, not 0.77); 0 leaves raw windows, 1/5 of them
# matching no XL box at confidence 0.4.
HOG_GROUP_THRESHOLD = 1

# Cyclist rule: a person box over a bicycle box.
CYCLIST_MIN_OVERLAP = 0.3  # intersection / the smaller box's area (side and front views give ~0.5–0.7)
CYCLIST_MAX_CENTRE_OFFSET_FRAC = 0.4  # |person cx − bicycle cx| / bicycle width


@dataclass(frozen=True)
class Detections:
    """One frame's detections as parallel arrays; boxes are [x1, y1, x2, y2] in frame pixels."""

    boxes_xyxy: np.ndarray  # (N, 4) float32
    scores: np.ndarray  # (N,) float32
    class_ids: np.ndarray  # (N,) int64, COCO ids

    def __post_init__(self) -> None:
        object.__setattr__(self, "boxes_xyxy", np.asarray(self.boxes_xyxy, dtype=np.float32).reshape(-1, 4))
        object.__setattr__(self, "scores", np.asarray(self.scores, dtype=np.float32).reshape(-1))
        object.__setattr__(self, "class_ids", np.asarray(self.class_ids, dtype=np.int64).reshape(-1))
        if not len(self.boxes_xyxy) == len(self.scores) == len(self.class_ids):
            raise ValueError(
                f"boxes, scores and class ids differ in length: "
                f"{len(self.boxes_xyxy)}, {len(self.scores)}, {len(self.class_ids)}"
            )

    @classmethod
    def empty(cls) -> Detections:
        return cls(np.zeros((0, 4)), np.zeros(0), np.zeros(0))

    def __len__(self) -> int:
        return len(self.scores)

    def select(self, keep: np.ndarray) -> Detections:
        """A subset by boolean mask or indices, in that order."""
        return Detections(self.boxes_xyxy[keep], self.scores[keep], self.class_ids[keep])

    def sort_input(self) -> np.ndarray:
        """(N, 5) float64 [x1, y1, x2, y2, score], what ``SortTracker.step`` takes."""
        return np.column_stack((self.boxes_xyxy, self.scores)).astype(np.float64).reshape(-1, 5)


class Detector(Protocol):
    def detect(self, frame_bgr: np.ndarray) -> Detections:
        """Detections of the kept classes in one H×W×3 uint8 BGR frame."""
        ...

    def replica(self) -> Detector:
        """An equal detector with a network of its own, for another thread (a network is not thread-safe)."""
        ...


@dataclass(frozen=True)
class DetectorSpec:
    """Which detector to build; the model files are configuration, never bundled."""

    kind: DetectorKind
    model_path: Path | None = None  # the .onnx file, or Darknet's .weights
    config_path: Path | None = None  # Darknet's .cfg
    # Network input side; None: 640 (ONNX), the cfg's width × height (Darknet). For HOG the longer
    # side the frame is resized to; None: upscaled by HOG_WINDOW_PERSON_HEIGHT_PX / HOG_MIN_PERSON_HEIGHT_PX.
    input_size_px: int | None = None
    confidence_threshold: float = 0.4  # for HOG an SVM margin, any real number
    nms_iou_threshold: float | None = None  # None: DEFAULT_NMS_IOU_THRESHOLDS[kind]
    class_ids: tuple[int, ...] = VRU_CLASS_IDS
    backend: Backend = "opencv"  # ONNX and Darknet models
    max_detections: int = 300
    threads: int = 1  # an onnxruntime session's intra-op threads (OpenCV's pool is the chain's, process-wide)

    def __post_init__(self) -> None:
        if self.kind not in ("onnx", "darknet", "hog"):
            raise ValueError(f"unknown detector kind {self.kind!r}; expected 'onnx', 'darknet' or 'hog'")
        if self.kind in ("onnx", "darknet") and self.model_path is None:
            raise ValueError(f"detector kind {self.kind!r} needs model_path")
        if self.kind == "darknet" and self.config_path is None:
            raise ValueError("detector kind 'darknet' needs config_path (the .cfg beside the .weights)")
        if self.backend not in ("opencv", "onnxruntime"):
            raise ValueError(f"unknown backend {self.backend!r}; expected 'opencv' or 'onnxruntime'")
        if self.backend != "opencv" and self.kind == "hog":
            raise ValueError(f"backend {self.backend!r} runs ONNX and Darknet models, not HOG")
        if self.input_size_px is not None and self.input_size_px <= 0:
            raise ValueError(f"input_size_px must be positive, got {self.input_size_px}")
        if self.kind == "onnx" and self.input_size_px is not None and self.input_size_px % max(YOLO11_STRIDES):
            raise ValueError(
                f"a YOLO11 input side must be a multiple of {max(YOLO11_STRIDES)}, got {self.input_size_px}"
            )
        if self.kind != "hog" and not 0.0 <= self.confidence_threshold <= 1.0:
            raise ValueError(f"confidence_threshold must lie in [0, 1], got {self.confidence_threshold}")
        if not 0.0 <= self.resolved_nms_iou_threshold <= 1.0:
            raise ValueError(f"nms_iou_threshold must lie in [0, 1], got {self.nms_iou_threshold}")
        if not self.class_ids:
            raise ValueError("class_ids must name at least one COCO class")
        if self.max_detections <= 0:
            raise ValueError(f"max_detections must be positive, got {self.max_detections}")
        if self.threads < 1:
            raise ValueError(f"threads must be >= 1, got {self.threads}")

    @property
    def resolved_nms_iou_threshold(self) -> float:
        if self.nms_iou_threshold is None:
            return DEFAULT_NMS_IOU_THRESHOLDS[self.kind]
        return self.nms_iou_threshold


@dataclass(frozen=True)
class InputGeometry:
    """Where a frame went in the network input: input = frame · gain + pad, per axis."""

    gain_x: float
    gain_y: float
    pad_x_px: float
    pad_y_px: float
    frame_width_px: int
    frame_height_px: int


def letterbox(frame: np.ndarray, size_px: int) -> tuple[np.ndarray, InputGeometry]:
    """Ultralytics' centred letterbox to size×size: same gain, rounding and 114 padding as its predictor."""
    height, width = frame.shape[:2]
    gain = min(size_px / height, size_px / width)
    new_width, new_height = int(round(width * gain)), int(round(height * gain))
    pad_x, pad_y = (size_px - new_width) / 2, (size_px - new_height) / 2
    top, bottom = int(round(pad_y - 0.1)), int(round(pad_y + 0.1))
    left, right = int(round(pad_x - 0.1)), int(round(pad_x + 0.1))
    if (new_width, new_height) != (width, height):
        frame = cv2.resize(frame, (new_width, new_height), interpolation=cv2.INTER_LINEAR)
    padded = cv2.copyMakeBorder(
        frame, top, bottom, left, right, cv2.BORDER_CONSTANT, value=(LETTERBOX_PAD_VALUE,) * 3
    )
    return padded, InputGeometry(gain, gain, left, top, width, height)


def stretch(frame: np.ndarray, width_px: int, height_px: int) -> tuple[np.ndarray, InputGeometry]:
    """Resize ignoring the aspect ratio (Darknet's default input, and HOG's upscaling)."""
    height, width = frame.shape[:2]
    geometry = InputGeometry(width_px / width, height_px / height, 0.0, 0.0, width, height)
    if (width_px, height_px) == (width, height):
        return frame, geometry
    return cv2.resize(frame, (width_px, height_px), interpolation=cv2.INTER_LINEAR), geometry


def boxes_to_frame(boxes_input_xyxy: np.ndarray, geometry: InputGeometry) -> np.ndarray:
    """Input-pixel boxes back to frame pixels: remove the padding, divide by the gain, clip to the frame."""
    boxes = np.asarray(boxes_input_xyxy, dtype=np.float64).reshape(-1, 4)
    x = (boxes[:, [0, 2]] - geometry.pad_x_px) / geometry.gain_x
    y = (boxes[:, [1, 3]] - geometry.pad_y_px) / geometry.gain_y
    x = np.clip(x, 0.0, geometry.frame_width_px)
    y = np.clip(y, 0.0, geometry.frame_height_px)
    return np.column_stack((x[:, 0], y[:, 0], x[:, 1], y[:, 1]))


def cxcywh_to_xyxy(boxes_cxcywh: np.ndarray) -> np.ndarray:
    centre, size = boxes_cxcywh[:, :2], boxes_cxcywh[:, 2:4]
    return np.concatenate((centre - size / 2, centre + size / 2), axis=1)


def nms(
    boxes_xyxy: np.ndarray, scores: np.ndarray, class_ids: np.ndarray, iou_threshold: float, max_keep: int
) -> np.ndarray:
    """Class-aware greedy NMS by OpenCV (``NMSBoxesBatched``): indices kept, best first, ties in input
    order; a box is dropped when its IoU with a better box of the same class exceeds the threshold
    (Ultralytics' rule), so overlapping boxes of different classes (a rider and the bicycle) both survive."""
    boxes = np.asarray(boxes_xyxy, dtype=np.float64).reshape(-1, 4)
    if len(boxes) == 0:
        return np.zeros(0, dtype=np.int64)
    # OpenCV separates the classes by offsets of (largest coordinate + 1), which holds only for
    # boxes at non-negative coordinates (a YOLO box may start left of the input); IoU ignores translation.
    corner = boxes[:, :2] - min(float(boxes.min()), 0.0)
    xywh = np.column_stack((corner, boxes[:, 2:] - boxes[:, :2]))
    kept = cv2.dnn.NMSBoxesBatched(
        xywh, np.asarray(scores, np.float32), np.asarray(class_ids, np.int32), -np.inf, iou_threshold
    )
    # OpenCV's top_k caps the candidates before suppression, not the boxes kept: cap afterwards.
    return np.asarray(kept, dtype=np.int64).reshape(-1)[:max_keep]


def postprocess(
    boxes_input_xyxy: np.ndarray, class_scores: np.ndarray, geometry: InputGeometry, spec: DetectorSpec
) -> Detections:
    """(K, 4) candidate boxes in input pixels and their (K, nc) class scores → the frame's detections.

    Each box takes its best class (Ultralytics' single-label rule), so a box that is mostly a
    car is not kept as a person; then threshold, class filter, NMS, mapping to the frame.
    Boxes left without area after clipping (all in the padding) are dropped: SORT refuses them.
    """
    class_scores = np.asarray(class_scores)
    class_ids = np.argmax(class_scores, axis=1)
    scores = class_scores[np.arange(len(class_ids)), class_ids]
    keep = np.flatnonzero((scores > spec.confidence_threshold) & np.isin(class_ids, spec.class_ids))
    keep = keep[np.argsort(-scores[keep], kind="stable")[:MAX_NMS_CANDIDATES]]
    boxes, scores, class_ids = boxes_input_xyxy[keep], scores[keep], class_ids[keep]
    sized = (boxes[:, 2] > boxes[:, 0]) & (boxes[:, 3] > boxes[:, 1])
    boxes, scores, class_ids = boxes[sized], scores[sized], class_ids[sized]
    kept = nms(boxes, scores, class_ids, spec.resolved_nms_iou_threshold, spec.max_detections)
    frame_boxes = boxes_to_frame(boxes[kept], geometry)
    visible = (frame_boxes[:, 2] > frame_boxes[:, 0]) & (frame_boxes[:, 3] > frame_boxes[:, 1])
    return Detections(frame_boxes[visible], scores[kept][visible], class_ids[kept][visible])


def check_frame(frame_bgr: np.ndarray) -> None:
    """Refuse what is not a camera frame before it reaches a network as a confusing shape error."""
    if frame_bgr.ndim != 3 or frame_bgr.shape[2] != 3 or frame_bgr.dtype != np.uint8 or 0 in frame_bgr.shape:
        raise ValueError(f"expected an H×W×3 uint8 BGR frame, got shape {frame_bgr.shape} of {frame_bgr.dtype}")


def _blob(image_bgr: np.ndarray) -> np.ndarray:
    """1×3×H×W float32 RGB in [0, 1], what both YOLO families take."""
    return cv2.dnn.blobFromImage(image_bgr, scalefactor=1.0 / 255.0, swapRB=True, crop=False)


def _existing(path: Path | None, what: str) -> Path:
    if path is None or not Path(path).is_file():
        raise FileNotFoundError(errno.ENOENT, f"{what} not found", str(path))
    return Path(path)


def yolo11_anchor_count(input_size_px: int) -> int:
    """Number of YOLO11 output columns: one per cell of the stride 8, 16 and 32 grids."""
    return sum((input_size_px // stride) ** 2 for stride in YOLO11_STRIDES)


def check_yolo11_output(shape: tuple[int, ...], input_size_px: int, path: Path) -> int:
    """The class count of a 1×(4+nc)×A output, or ValueError explaining the layout expected."""
    anchors = yolo11_anchor_count(input_size_px)
    if len(shape) != 3 or shape[0] != 1 or shape[1] < 5 or shape[2] != anchors:
        raise ValueError(
            f"{path}: output shape {tuple(shape)} is not a YOLO11 detection head; expected 1×(4+nc)×{anchors} "
            f"(cx, cy, w, h and nc class scores for each of the {anchors} anchors of a {input_size_px}-px input, "
            f"NMS not included). End-to-end heads such as YOLO26's 1×300×6 and segmentation or pose exports are "
            f"not supported: export a YOLO11 detection model with `format=onnx` (nms=False, end2end=False)"
        )
    return shape[1] - 4


class _BuiltFromSpec:
    """A detector that its spec alone builds, so that a replica is the spec built again."""

    def __init__(self, spec: DetectorSpec) -> None:
        self.spec = spec

    def replica(self) -> Self:
        """The same model loaded again, its network its own: for a detector worker of its own thread."""
        return type(self)(self.spec)


OnnxRunner = Callable[[np.ndarray], np.ndarray]


def _opencv_onnx_runner(path: Path) -> OnnxRunner:
    try:
        net = cv2.dnn.readNetFromONNX(str(path))
    except cv2.error as error:
        raise ValueError(f"{path} is not an ONNX model OpenCV DNN can read: {error}") from error
    outputs = net.getUnconnectedOutLayersNames()
    if len(outputs) != 1:
        raise ValueError(f"{path}: a YOLO11 detection export has one output, this model has {len(outputs)}: {outputs}")

    def run(blob: np.ndarray) -> np.ndarray:
        net.setInput(blob)
        return net.forward()

    return run


def _import_onnxruntime(*also: str):  # -> the onnxruntime module, imported only when a model runs on it
    """onnxruntime (and the ``also`` modules it needs here), or an ImportError naming the extra that installs them."""
    import importlib

    try:
        for name in also:
            importlib.import_module(name)
        return importlib.import_module("onnxruntime")
    except ImportError as error:
        needed = " and ".join(("onnxruntime", *also))
        raise ImportError(
            f"backend 'onnxruntime' needs {needed} (the onnxruntime extra): pip install 'fedvru[onnxruntime]'"
        ) from error


def _onnxruntime_session(onnxruntime, model: Path | bytes, threads: int):  # -> onnxruntime.InferenceSession
    """A CPU session of ``threads`` intra-op threads and no inter-op pool, all graph optimisations on:
    onnxruntime's own default is a thread per core in every session, too many for W detector workers."""
    options = onnxruntime.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    options.execution_mode = onnxruntime.ExecutionMode.ORT_SEQUENTIAL
    options.graph_optimization_level = onnxruntime.GraphOptimizationLevel.ORT_ENABLE_ALL
    source = str(model) if isinstance(model, Path) else model
    return onnxruntime.InferenceSession(source, options, providers=["CPUExecutionProvider"])


def _onnxruntime_runner(path: Path, input_size_px: int, threads: int) -> OnnxRunner:
    onnxruntime = _import_onnxruntime()
    from onnxruntime.capi import onnxruntime_pybind11_state as ort_errors

    try:
        session = _onnxruntime_session(onnxruntime, path, threads)
    except (ort_errors.InvalidProtobuf, ort_errors.InvalidGraph, ort_errors.Fail) as error:
        raise ValueError(f"{path} is not an ONNX model onnxruntime can load: {error}") from error
    inputs, outputs = session.get_inputs(), session.get_outputs()
    if len(inputs) != 1 or len(outputs) != 1:
        raise ValueError(
            f"{path}: a YOLO11 detection export has one input and one output, this model has "
            f"{len(inputs)} and {len(outputs)}"
        )
    expected = [1, 3, input_size_px, input_size_px]
    declared = inputs[0].shape
    if len(declared) != 4 or any(isinstance(d, int) and d != e for d, e in zip(declared, expected)):
        raise ValueError(f"{path}: input shape {declared} does not fit {expected} (1×3×S×S RGB)")
    task = session.get_modelmeta().custom_metadata_map.get("task", "detect")
    if task != "detect":
        raise ValueError(f"{path}: an Ultralytics {task!r} export, not a detection model")
    input_name = inputs[0].name

    def run(blob: np.ndarray) -> np.ndarray:
        return session.run(None, {input_name: blob})[0]

    return run


class YoloOnnxDetector(_BuiltFromSpec):
    """An Ultralytics YOLO11 detection export on OpenCV DNN or onnxruntime."""

    def __init__(self, spec: DetectorSpec) -> None:
        path = _existing(spec.model_path, "YOLO ONNX model")
        super().__init__(spec)
        self.input_size_px = spec.input_size_px or YOLO11_INPUT_SIZE_PX
        if spec.backend == "onnxruntime":
            self._run = _onnxruntime_runner(path, self.input_size_px, spec.threads)
        else:
            self._run = _opencv_onnx_runner(path)
        # One pass on a blank input checks the head before any frame is trusted to it.
        probe = np.full((1, 3, self.input_size_px, self.input_size_px), LETTERBOX_PAD_VALUE / 255.0, np.float32)
        try:
            output = self._run(probe)
        except cv2.error as error:
            size = self.input_size_px
            raise ValueError(f"{path}: cannot run on a 1×3×{size}×{size} input: {error}") from error
        self.num_classes = check_yolo11_output(tuple(output.shape), self.input_size_px, path)

    def detect(self, frame_bgr: np.ndarray) -> Detections:
        check_frame(frame_bgr)
        image, geometry = letterbox(frame_bgr, self.input_size_px)
        predictions = self._run(_blob(image))[0].T  # (A, 4 + nc)
        return postprocess(cxcywh_to_xyxy(predictions[:, :4]), predictions[:, 4:], geometry, self.spec)


def darknet_input_size(cfg_path: Path) -> tuple[int, int]:
    """(width, height) from the cfg's [net] section."""
    values: dict[str, str] = {}
    in_net = False
    for raw_line in cfg_path.read_text(errors="replace").splitlines():
        line = raw_line.split("#", 1)[0].strip()
        if line.startswith("["):
            if in_net:
                break
            in_net = line in ("[net]", "[network]")
        elif in_net and "=" in line:
            key, value = line.split("=", 1)
            values[key.strip()] = value.strip()
    try:
        return int(values["width"]), int(values["height"])
    except (KeyError, ValueError):
        raise ValueError(f"{cfg_path}: no integer width and height in a [net] section; is it a Darknet cfg?") from None


def _darknet_header_bytes(weights_path: Path) -> int:
    """A .weights file's header: major, minor, revision (int32), then seen as int64 from version 0.2, else int32."""
    major, minor = (int(v) for v in np.fromfile(weights_path, dtype=np.int32, count=2))
    return 20 if major * 10 + minor >= 2 and major < 1000 and minor < 1000 else 16


def _darknet_weight_count(weights_path: Path) -> int:
    """Floats in a .weights file after its header."""
    return (weights_path.stat().st_size - _darknet_header_bytes(weights_path)) // 4


def _check_darknet_weight_count(cfg_path: Path, weights_path: Path, needed: int) -> None:
    """Darknet reads weights in order without checking the count: a mismatched pair would load as garbage."""
    stored = _darknet_weight_count(weights_path)
    if needed != stored:
        raise ValueError(
            f"{weights_path} holds {stored} parameters but {cfg_path} needs {needed}: the files do not belong together"
        )


# A Darknet network on a 1×3×H×W blob → its region rows (OpenCV DNN's layout, see the module
# docstring), only those whose objectness exceeds the given floor.
DarknetRunner = Callable[[np.ndarray, float], np.ndarray]


def _opencv_darknet_runner(cfg_path: Path, weights_path: Path) -> DarknetRunner:
    try:
        net = cv2.dnn.readNetFromDarknet(str(cfg_path), str(weights_path))
    except cv2.error as error:
        raise ValueError(f"{cfg_path} + {weights_path} are not a Darknet model OpenCV can read: {error}") from error
    needed = sum(
        blob.size
        for name in net.getLayerNames()
        if (layer := net.getLayer(name)).type != "Region"  # a region layer's blob is the cfg's anchors
        for blob in layer.blobs
    )
    _check_darknet_weight_count(cfg_path, weights_path, needed)
    outputs = net.getUnconnectedOutLayersNames()

    def run(blob: np.ndarray, min_objectness: float) -> np.ndarray:
        net.setInput(blob)
        rows = np.concatenate([output.reshape(-1, output.shape[-1]) for output in net.forward(outputs)])
        return rows[rows[:, 4] > min_objectness]

    return run


def _onnxruntime_darknet_runner(
    cfg_path: Path, weights_path: Path, width_px: int, height_px: int, threads: int
) -> DarknetRunner:
    onnxruntime = _import_onnxruntime("onnx")
    from fedvru.perception.darknet_onnx import INPUT_NAME, darknet_graph, region_rows

    graph = darknet_graph(cfg_path, weights_path, width_px, height_px)
    session = _onnxruntime_session(onnxruntime, graph.model.SerializeToString(), threads)
    names = [head.output for head in graph.heads]

    def run(blob: np.ndarray, min_objectness: float) -> np.ndarray:
        outputs = session.run(names, {INPUT_NAME: blob})
        return np.concatenate([
            region_rows(output, head, width_px, height_px, min_objectness) for output, head in zip(outputs, graph.heads)
        ])

    return run


class DarknetDetector(_BuiltFromSpec):
    """A Darknet YOLO (cfg + weights) on OpenCV DNN or onnxruntime."""

    def __init__(self, spec: DetectorSpec) -> None:
        cfg_path = _existing(spec.config_path, "Darknet cfg")
        weights_path = _existing(spec.model_path, "Darknet weights")
        super().__init__(spec)
        cfg_width, cfg_height = darknet_input_size(cfg_path)
        self.input_width_px = spec.input_size_px or cfg_width
        self.input_height_px = spec.input_size_px or cfg_height
        if spec.backend == "onnxruntime":
            self._run = _onnxruntime_darknet_runner(
                cfg_path, weights_path, self.input_width_px, self.input_height_px, spec.threads
            )
        else:
            self._run = _opencv_darknet_runner(cfg_path, weights_path)

    def detect(self, frame_bgr: np.ndarray) -> Detections:
        check_frame(frame_bgr)
        image, geometry = stretch(frame_bgr, self.input_width_px, self.input_height_px)
        # A class score is objectness × class probability, so a row at objectness ≤ τ holds no
        # detection: dropping it first spares decoding all 5415 × 80 scores at 608 px (1.6 → 0.4 ms a frame).
        rows = self._run(_blob(image), self.spec.confidence_threshold)
        input_size_px = np.array([self.input_width_px, self.input_height_px] * 2, dtype=np.float64)
        boxes = cxcywh_to_xyxy(rows[:, :4] * input_size_px)
        return postprocess(boxes, rows[:, 5:], geometry, self.spec)


class HogPeopleDetector(_BuiltFromSpec):
    """OpenCV's default HOG + linear SVM people detector, needing no model file.

    Its defaults were chosen on the PETS09 video (480×360, people 37–96 px), scoring every other
    frame against YOLO-Fastest-XL at 608 px as pseudo ground truth (IoU ≥ 0.5, confidence 0.4).
    At the frame's own size with OpenCV's pyramid step 1.05 and grouping 2 it found 1.8 % of the
    people (110 ms CPU a frame); upscaled ×2 (``input_size_px=960``) 73 % at precision 0.90
    (556 ms). Upscaling ×2.5 (people ≥ 38 px) with step 1.2 and grouping 1 finds 77 % at
    precision 0.93 for half that (278 ms). Around it, on every 10th frame: ×3 finds 1 % more for
    1.5× the time, step 1.3 finds 64 %, window stride 16 under 10 %. The cost grows with the
    upscaled frame's area: for a larger camera, or people all taller than ~96 px, give
    ``input_size_px``.
    """

    def __init__(self, spec: DetectorSpec) -> None:
        super().__init__(spec)
        self._hog = cv2.HOGDescriptor()
        self._hog.setSVMDetector(cv2.HOGDescriptor_getDefaultPeopleDetector())

    def detect(self, frame_bgr: np.ndarray) -> Detections:
        check_frame(frame_bgr)
        height, width = frame_bgr.shape[:2]
        if self.spec.input_size_px is None:
            scale = HOG_WINDOW_PERSON_HEIGHT_PX / HOG_MIN_PERSON_HEIGHT_PX
        else:
            scale = self.spec.input_size_px / max(height, width)
        image, geometry = stretch(frame_bgr, int(round(width * scale)), int(round(height * scale)))
        rects, weights = self._hog.detectMultiScale(
            image,
            winStride=(HOG_WINDOW_STRIDE_PX,) * 2,
            padding=(HOG_PADDING_PX,) * 2,
            scale=HOG_PYRAMID_SCALE,
            groupThreshold=HOG_GROUP_THRESHOLD,
        )
        windows = np.asarray(rects, dtype=np.float64).reshape(-1, 4)  # x, y, w, h
        margins = windows[:, 2:] * [HOG_MARGIN_X_FRAC, HOG_MARGIN_Y_FRAC]
        boxes = np.column_stack((windows[:, :2] + margins, windows[:, :2] + windows[:, 2:] - margins))
        scores = np.asarray(weights, dtype=np.float64).reshape(-1, 1)  # one class: index 0 = COCO person
        return postprocess(boxes, scores, geometry, self.spec)


def load_detector(spec: DetectorSpec) -> Detector:
    """Build the detector a spec names; files are checked now, not at the first frame."""
    if spec.kind == "onnx":
        return YoloOnnxDetector(spec)
    if spec.kind == "darknet":
        return DarknetDetector(spec)
    return HogPeopleDetector(spec)


def cyclist_flags(
    detections: Detections,
    vehicle_class_ids: tuple[int, ...] = (COCO_BICYCLE,),
    min_overlap: float = CYCLIST_MIN_OVERLAP,
    max_centre_offset_frac: float = CYCLIST_MAX_CENTRE_OFFSET_FRAC,
) -> np.ndarray:
    """(N,) bool: the person boxes riding a bicycle box.

    A rider's box overlaps the bicycle (intersection ≥ ``min_overlap`` of the smaller box),
    its centre lies above the bicycle's (image y grows downwards) and the horizontal centres are
    within ``max_centre_offset_frac`` of the bicycle's width. A walker beside a parked bicycle
    fails the last two. Each bicycle carries at most one rider: the best-overlapping person.
    Pass ``VRU_CLASS_IDS_WITH_MOTORCYCLE[1:]`` as vehicles to count motorcyclists too.
    """
    flags = np.zeros(len(detections), dtype=bool)
    persons = np.flatnonzero(detections.class_ids == COCO_PERSON)
    vehicles = np.flatnonzero(np.isin(detections.class_ids, vehicle_class_ids))
    if persons.size == 0 or vehicles.size == 0:
        return flags
    person_boxes = detections.boxes_xyxy[persons].astype(np.float64)
    vehicle_boxes = detections.boxes_xyxy[vehicles].astype(np.float64)
    person_areas = np.prod(person_boxes[:, 2:] - person_boxes[:, :2], axis=1)
    vehicle_areas = np.prod(vehicle_boxes[:, 2:] - vehicle_boxes[:, :2], axis=1)
    iou = iou_matrix(person_boxes, vehicle_boxes)
    # IoU = I / (A + B − I), so I = IoU · (A + B) / (1 + IoU).
    intersection = iou * (person_areas[:, None] + vehicle_areas[None, :]) / (1.0 + iou)
    overlap = intersection / np.minimum(person_areas[:, None], vehicle_areas[None, :])
    person_centres = (person_boxes[:, :2] + person_boxes[:, 2:]) / 2
    vehicle_centres = (vehicle_boxes[:, :2] + vehicle_boxes[:, 2:]) / 2
    vehicle_widths = vehicle_boxes[:, 2] - vehicle_boxes[:, 0]
    riding = (
        (overlap >= min_overlap)
        & (person_centres[:, None, 1] < vehicle_centres[None, :, 1])
        & (np.abs(person_centres[:, None, 0] - vehicle_centres[None, :, 0]) <= max_centre_offset_frac * vehicle_widths)
    )
    for column in np.flatnonzero(riding.any(axis=0)):
        flags[persons[np.argmax(np.where(riding[:, column], overlap[:, column], -1.0))]] = True
    return flags


class TrackLabelVoter:
    """Per-track majority vote of per-frame cyclist flags: one frame's geometry is noisy, a track's
    history is not. Ties go to pedestrian, the label that needs no bicycle evidence."""

    def __init__(self) -> None:
        self._votes: dict[int, int] = {}
        self._cyclist_votes: dict[int, int] = {}

    def add(self, track_ids: Iterable[int], flags: Iterable[bool]) -> None:
        """One frame's votes: e.g. ``frame.track_ids, cyclist_flags(dets)[frame.detection_indices]``."""
        track_ids, flags = list(track_ids), list(flags)
        if len(track_ids) != len(flags):
            raise ValueError(f"{len(track_ids)} track ids but {len(flags)} flags")
        for track_id, flag in zip(track_ids, flags):
            key = int(track_id)
            self._votes[key] = self._votes.get(key, 0) + 1
            self._cyclist_votes[key] = self._cyclist_votes.get(key, 0) + bool(flag)

    def label(self, track_id: int) -> str:
        """PEDESTRIAN or CYCLIST; KeyError for a track never voted on."""
        votes = self._votes[int(track_id)]
        return CYCLIST if 2 * self._cyclist_votes[int(track_id)] > votes else PEDESTRIAN

    def labels(self) -> dict[int, str]:
        return {track_id: self.label(track_id) for track_id in self._votes}

