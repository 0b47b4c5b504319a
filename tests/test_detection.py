"""Detectors: YOLO11-ONNX decoding checked exactly on built models, Darknet and HOG on real frames."""

from __future__ import annotations

import importlib.util
import sys
import threading
from pathlib import Path

import cv2
import numpy as np
import onnx
import pytest
from conftest import datasets_root, models_root
from onnx import TensorProto, helper, numpy_helper

from fedvru.perception.detection import (
    COCO_BICYCLE,
    COCO_MOTORCYCLE,
    COCO_PERSON,
    CYCLIST,
    HOG_MARGIN_X_FRAC,
    HOG_MARGIN_Y_FRAC,
    HOG_MIN_PERSON_HEIGHT_PX,
    HOG_WINDOW_PERSON_HEIGHT_PX,
    LETTERBOX_PAD_VALUE,
    PEDESTRIAN,
    VRU_CLASS_IDS_WITH_MOTORCYCLE,
    Detections,
    DetectorSpec,
    HogPeopleDetector,
    InputGeometry,
    TrackLabelVoter,
    boxes_to_frame,
    cyclist_flags,
    darknet_input_size,
    letterbox,
    load_detector,
    nms,
    yolo11_anchor_count,
)
from fedvru.perception.sort import SortConfig, SortTracker, iou_matrix

INPUT_PX = 640
ANCHORS = 8400
NUM_CLASSES = 4  # COCO person, bicycle, car, motorcycle: every class rule needs no more
COCO_CAR = 2
OPSET = 13  # OpenCV 4.x DNN and onnxruntime both run it
NEEDS_ONNXRUNTIME = pytest.mark.skipif(
    importlib.util.find_spec("onnxruntime") is None, reason="onnxruntime (optional backend) not installed"
)
BACKENDS = ["opencv", pytest.param("onnxruntime", marks=NEEDS_ONNXRUNTIME)]
YOLO_FASTEST = "yolo-fastest-1.1"


def save_model(graph: onnx.GraphProto, path: Path) -> Path:
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)])
    model.ir_version = 8  # readable by OpenCV 4.x's importer
    onnx.checker.check_model(model)
    onnx.save(model, str(path))
    return path


def input_info() -> onnx.ValueInfoProto:
    return helper.make_tensor_value_info("images", TensorProto.FLOAT, [1, 3, INPUT_PX, INPUT_PX])


def write_yolo11_model(
    path: Path,
    boxes_cxcywh: list[list[float]],
    class_scores: list[list[float]],
    probes: dict[tuple[int, int], tuple[int, int]] | None = None,
) -> Path:
    """A model with YOLO11's signature whose first output columns are the given boxes and scores.

    A probe {(anchor, class): (row, col)} makes that score the input's red value at (row, col),
    so the letterbox's padding, placement, scaling and channel order show in the output.
    """
    boxes = np.zeros((1, 4, ANCHORS), np.float32)
    bias = np.zeros((1, NUM_CLASSES, ANCHORS), np.float32)
    coefficient = np.zeros((1, NUM_CLASSES, ANCHORS), np.float32)
    indices = np.zeros((NUM_CLASSES, ANCHORS), np.int64)
    boxes[0, :, : len(boxes_cxcywh)] = np.asarray(boxes_cxcywh, np.float32).T
    bias[0, :, : len(class_scores)] = np.asarray(class_scores, np.float32).T
    for (anchor, class_id), (row, col) in (probes or {}).items():
        bias[0, class_id, anchor] = 0.0
        coefficient[0, class_id, anchor] = 1.0
        indices[class_id, anchor] = row * INPUT_PX + col  # channel 0 (red) of the flattened input
    graph = helper.make_graph(
        [
            helper.make_node("Reshape", ["images", "flat_shape"], ["flat"]),
            helper.make_node("Gather", ["flat", "indices"], ["probed"], axis=1),
            helper.make_node("Mul", ["probed", "coefficient"], ["scaled"]),
            helper.make_node("Add", ["scaled", "bias"], ["scores"]),
            helper.make_node("Concat", ["boxes", "scores"], ["output0"], axis=1),
        ],
        "yolo11_like",
        [input_info()],
        [helper.make_tensor_value_info("output0", TensorProto.FLOAT, [1, 4 + NUM_CLASSES, ANCHORS])],
        [
            numpy_helper.from_array(np.array([1, -1], np.int64), "flat_shape"),
            numpy_helper.from_array(indices, "indices"),
            numpy_helper.from_array(coefficient, "coefficient"),
            numpy_helper.from_array(bias, "bias"),
            numpy_helper.from_array(boxes, "boxes"),
        ],
    )
    return save_model(graph, path)


def write_shaped_model(path: Path, *shapes: tuple[int, ...]) -> Path:
    """A model with YOLO11's input whose outputs have other shapes (their values: input pixels)."""
    nodes = [helper.make_node("Reshape", ["images", "flat_shape"], ["flat"])]
    initializers = [
        numpy_helper.from_array(np.array([1, -1], np.int64), "flat_shape"),
        numpy_helper.from_array(np.array([0], np.int64), "starts"),
        numpy_helper.from_array(np.array([1], np.int64), "axes"),
    ]
    outputs = []
    for index, shape in enumerate(shapes):
        nodes += [
            helper.make_node("Slice", ["flat", "starts", f"ends{index}", "axes"], [f"head{index}"]),
            helper.make_node("Reshape", [f"head{index}", f"shape{index}"], [f"output{index}"]),
        ]
        initializers += [
            numpy_helper.from_array(np.array([np.prod(shape)], np.int64), f"ends{index}"),
            numpy_helper.from_array(np.array(shape, np.int64), f"shape{index}"),
        ]
        outputs.append(helper.make_tensor_value_info(f"output{index}", TensorProto.FLOAT, list(shape)))
    return save_model(helper.make_graph(nodes, "other_head", [input_info()], outputs, initializers), path)


def scores_for(class_id: int, score: float) -> list[float]:
    row = [0.0] * NUM_CLASSES
    row[class_id] = score
    return row


def onnx_detector(path: Path, backend: str, **spec: object) -> object:
    return load_detector(DetectorSpec("onnx", model_path=path, backend=backend, **spec))


def grey_frame(height: int, width: int) -> np.ndarray:
    return np.full((height, width, 3), 60, np.uint8)


@pytest.mark.parametrize(
    ("height", "width", "gain", "left", "top"),
    [(360, 480, 4 / 3, 0, 80), (500, 300, 1.28, 128, 0), (640, 640, 1.0, 0, 0), (480, 321, 4 / 3, 106, 0)],
)
def test_letterbox_follows_ultralytics(height: int, width: int, gain: float, left: int, top: int) -> None:
    image, geometry = letterbox(grey_frame(height, width), INPUT_PX)
    assert image.shape == (INPUT_PX, INPUT_PX, 3)
    assert geometry == InputGeometry(gain, gain, left, top, width, height)
    inner_width, inner_height = round(width * gain), round(height * gain)
    assert (image[top : top + inner_height, left : left + inner_width] == 60).all()
    padding = np.ones((INPUT_PX, INPUT_PX), bool)
    padding[top : top + inner_height, left : left + inner_width] = False
    assert (image[padding] == LETTERBOX_PAD_VALUE).all()


def test_boxes_to_frame_inverts_the_letterbox_and_clips() -> None:
    geometry = InputGeometry(1.28, 1.28, 128.0, 0.0, 300, 500)
    frame_boxes = np.array([[10.0, 20.0, 110.0, 320.0], [200.0, 0.0, 300.0, 500.0]])
    input_boxes = frame_boxes * 1.28 + [128.0, 0.0, 128.0, 0.0]
    np.testing.assert_allclose(boxes_to_frame(input_boxes, geometry), frame_boxes, atol=1e-9)
    np.testing.assert_allclose(boxes_to_frame([[0.0, -10.0, 700.0, 700.0]], geometry), [[0.0, 0.0, 300.0, 500.0]])


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize(
    ("height", "width", "expected"),
    [
        # 480×360: gain 4/3, 80 px of padding above and below.
        (360, 480, [[216.0, 132.0, 264.0, 228.0], [60.0, 0.0, 90.0, 15.0]]),
        # 300×500: gain 1.28, 128 px of padding left and right.
        (500, 300, [[125.0, 200.0, 175.0, 300.0], [0.0, 15.625, 0.0, 78.125]]),
    ],
)
def test_onnx_boxes_map_back_exactly(tmp_path: Path, backend: str, height: int, width: int, expected: list) -> None:
    model = write_yolo11_model(
        tmp_path / "m.onnx",
        [[320, 320, 64, 128], [100, 60, 40, 80], [600, 10, 20, 20]],  # centre; half in padding; all in padding
        [scores_for(COCO_PERSON, 0.9), scores_for(COCO_PERSON, 0.8), scores_for(COCO_PERSON, 0.7)],
    )
    detections = onnx_detector(model, backend).detect(grey_frame(height, width))
    visible = [box for box in expected if box[2] > box[0] and box[3] > box[1]]
    np.testing.assert_allclose(detections.boxes_xyxy, visible, atol=1e-4)
    np.testing.assert_allclose(detections.scores, [0.9, 0.8][: len(visible)], atol=1e-6)
    assert detections.boxes_xyxy.dtype == np.float32 and detections.class_ids.tolist() == [COCO_PERSON] * len(visible)


@pytest.mark.parametrize("backend", BACKENDS)
def test_letterbox_content_reaches_the_model_as_rgb_in_unit_range(tmp_path: Path, backend: str) -> None:
    """Probes straddle the padding edges of a 480×360 frame (image rows 80..559 of the input)."""
    rows = [79, 80, 559, 560]
    model = write_yolo11_model(
        tmp_path / "probe.onnx",
        [[40 + 150 * i, 320, 20, 20] for i in range(len(rows))],  # disjoint boxes, so NMS keeps all
        [[0.0] * NUM_CLASSES] * len(rows),
        {(i, COCO_PERSON): (row, 320) for i, row in enumerate(rows)},
    )
    detector = onnx_detector(model, backend)
    pad = LETTERBOX_PAD_VALUE / 255
    red = np.zeros((360, 480, 3), np.uint8)
    red[..., 2] = 255  # BGR
    np.testing.assert_allclose(detector.detect(red).scores, [1.0, 1.0, pad, pad], atol=1e-6)
    blue = np.zeros((360, 480, 3), np.uint8)
    blue[..., 0] = 255
    blue_detections = detector.detect(blue)
    np.testing.assert_allclose(blue_detections.scores, [pad, pad], atol=1e-6)
    np.testing.assert_allclose(blue_detections.boxes_xyxy[:, 0], np.array([40 - 10, 490 - 10]) * 0.75, atol=1e-4)


def test_confidence_threshold_is_strict_at_tau(tmp_path: Path) -> None:
    model = write_yolo11_model(
        tmp_path / "m.onnx",
        [[100, 320, 40, 80], [300, 320, 40, 80], [500, 320, 40, 80]],
        [scores_for(COCO_PERSON, 0.39), scores_for(COCO_PERSON, 0.41), scores_for(COCO_PERSON, 0.6)],
    )
    assert DetectorSpec("onnx", model_path=model).confidence_threshold == 0.4
    assert DetectorSpec("onnx", model_path=model).resolved_nms_iou_threshold == 0.7  # Ultralytics' default
    default = onnx_detector(model, "opencv")
    np.testing.assert_allclose(default.detect(grey_frame(640, 640)).scores, [0.6, 0.41], atol=1e-6)
    strict = onnx_detector(model, "opencv", confidence_threshold=0.5)
    np.testing.assert_allclose(strict.detect(grey_frame(640, 640)).scores, [0.6], atol=1e-6)


def test_nms_is_class_aware(tmp_path: Path) -> None:
    model = write_yolo11_model(
        tmp_path / "m.onnx",
        [[320, 320, 64, 128], [322, 322, 64, 128], [320, 330, 64, 128], [100, 100, 50, 50], [100, 125, 50, 50]],
        [
            scores_for(COCO_PERSON, 0.9),
            scores_for(COCO_PERSON, 0.8),  # IoU 0.91 with the first: suppressed
            scores_for(COCO_BICYCLE, 0.7),  # IoU 0.86 with the first, another class: kept
            scores_for(COCO_PERSON, 0.6),
            scores_for(COCO_PERSON, 0.5),  # IoU 1/3 with the one above: kept
        ],
    )
    detections = onnx_detector(model, "opencv").detect(grey_frame(640, 640))
    np.testing.assert_allclose(detections.scores, [0.9, 0.7, 0.6, 0.5], atol=1e-6)
    assert detections.class_ids.tolist() == [COCO_PERSON, COCO_BICYCLE, COCO_PERSON, COCO_PERSON]
    loose = onnx_detector(model, "opencv", nms_iou_threshold=0.95).detect(grey_frame(640, 640))
    assert len(loose) == 5
    assert len(onnx_detector(model, "opencv", max_detections=2).detect(grey_frame(640, 640))) == 2


def test_each_box_takes_its_best_class_then_the_class_filter(tmp_path: Path) -> None:
    car_like = [0.5, 0.0, 0.9, 0.0]  # a person score above τ, but mostly a car
    model = write_yolo11_model(
        tmp_path / "m.onnx",
        [[100, 320, 40, 80], [300, 320, 40, 80], [500, 320, 40, 80]],
        [car_like, scores_for(COCO_MOTORCYCLE, 0.8), scores_for(COCO_BICYCLE, 0.7)],
    )
    default = onnx_detector(model, "opencv").detect(grey_frame(640, 640))
    assert default.class_ids.tolist() == [COCO_BICYCLE]
    with_motorcycles = onnx_detector(model, "opencv", class_ids=VRU_CLASS_IDS_WITH_MOTORCYCLE)
    assert with_motorcycles.detect(grey_frame(640, 640)).class_ids.tolist() == [COCO_MOTORCYCLE, COCO_BICYCLE]


def test_nms_keeps_the_best_box_first() -> None:
    boxes = np.array([[0, 0, 10, 10], [1, 1, 11, 11], [20, 20, 30, 30], [0, 0, 10, 10]], float)
    kept = nms(boxes, np.array([0.5, 0.9, 0.4, 0.3]), np.array([0, 0, 0, 1]), 0.5, max_keep=10)
    assert kept.tolist() == [1, 2, 3]
    assert nms(boxes, np.array([0.5, 0.9, 0.4, 0.3]), np.array([0, 0, 0, 1]), 0.5, max_keep=2).tolist() == [1, 2]
    assert nms(np.zeros((0, 4)), np.zeros(0), np.zeros(0), 0.5, max_keep=10).tolist() == []


def test_nms_keeps_classes_apart_at_negative_coordinates() -> None:
    """OpenCV offsets each class by its largest coordinate + 1: alone, it would let a bicycle box
    starting left of and above the input suppress a person in the opposite corner."""
    boxes = np.array([[90, 90, 100, 100], [-5, -5, 7, 7]], float)
    assert nms(boxes, np.array([0.9, 0.8]), np.array([COCO_PERSON, COCO_BICYCLE]), 0.01, max_keep=10).tolist() == [0, 1]


def greedy_nms(
    boxes: np.ndarray, scores: np.ndarray, class_ids: np.ndarray, iou_threshold: float, max_keep: int
) -> list[int]:
    """The rule spelled out: best first, a box is kept unless a kept box of its class overlaps it too much."""
    keep: list[int] = []
    for index in np.argsort(-scores, kind="stable"):
        rivals = [kept for kept in keep if class_ids[kept] == class_ids[index]]
        if len(keep) < max_keep and (not rivals or iou_matrix(boxes[[index]], boxes[rivals]).max() <= iou_threshold):
            keep.append(int(index))
    return keep


def test_nms_equals_the_greedy_rule_on_random_boxes() -> None:
    rng = np.random.default_rng(7)
    for trial in range(300):
        count = int(rng.integers(1, 120))
        centres = rng.uniform(-40, 680, (count, 2))
        if trial % 2:  # crowded: a few clusters of near duplicates, as YOLO heads give
            centres = rng.uniform(-40, 680, (4, 2))[rng.integers(0, 4, count)] + rng.normal(0, 8, (count, 2))
        sizes = rng.uniform(4, 200, (count, 2))
        boxes = np.column_stack((centres - sizes / 2, centres + sizes / 2))
        scores = rng.uniform(0, 1, count).astype(np.float32)
        class_ids = rng.integers(0, 4, count)
        iou_threshold = float(rng.choice([0.3, 0.45, 0.7]))
        max_keep = int(rng.integers(1, 150))
        expected = greedy_nms(boxes, scores, class_ids, iou_threshold, max_keep)
        assert nms(boxes, scores, class_ids, iou_threshold, max_keep).tolist() == expected, f"trial {trial}"


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("shape", [(1, 300, 6), (1, 84, 2100), (1, 8400, 84)])
def test_other_heads_are_refused_with_the_expected_layout(tmp_path: Path, backend: str, shape: tuple[int, ...]) -> None:
    model = write_shaped_model(tmp_path / "other.onnx", shape)
    with pytest.raises(ValueError, match=r"not a YOLO11 detection head; expected 1×\(4\+nc\)×8400") as error:
        onnx_detector(model, backend)
    assert str(shape) in str(error.value)


@pytest.mark.parametrize("backend", BACKENDS)
def test_a_segmentation_export_with_two_outputs_is_refused(tmp_path: Path, backend: str) -> None:
    model = write_shaped_model(tmp_path / "seg.onnx", (1, 116, 8400), (1, 32, 160, 160))
    with pytest.raises(ValueError, match="a YOLO11 detection export has one"):
        onnx_detector(model, backend)


@NEEDS_ONNXRUNTIME
def test_onnxruntime_refuses_an_export_of_another_task(tmp_path: Path) -> None:
    """A pose head (1×56×8400) passes the shape check; Ultralytics' metadata tells it apart."""
    path = write_shaped_model(tmp_path / "pose.onnx", (1, 56, ANCHORS))
    model = onnx.load(str(path))
    helper.set_model_props(model, {"task": "pose"})
    onnx.save(model, str(path))
    with pytest.raises(ValueError, match="an Ultralytics 'pose' export, not a detection model"):
        onnx_detector(path, "onnxruntime")


def test_onnxruntime_backend_without_the_package_says_how_to_get_it(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    model = write_yolo11_model(tmp_path / "m.onnx", [[320, 320, 64, 128]], [scores_for(COCO_PERSON, 0.9)])
    monkeypatch.setitem(sys.modules, "onnxruntime", None)  # what an absent package looks like to import
    with pytest.raises(ImportError, match=r"pip install 'fedvru\[onnxruntime\]'"):
        onnx_detector(model, "onnxruntime")


def test_frames_must_be_bgr_uint8(tmp_path: Path) -> None:
    model = write_yolo11_model(tmp_path / "m.onnx", [[320, 320, 64, 128]], [scores_for(COCO_PERSON, 0.9)])
    detector = onnx_detector(model, "opencv")
    with pytest.raises(ValueError, match=r"expected an H×W×3 uint8 BGR frame, got shape \(360, 480\)"):
        detector.detect(np.zeros((360, 480), np.uint8))
    with pytest.raises(ValueError, match="float32"):
        detector.detect(np.zeros((360, 480, 3), np.float32))


@pytest.mark.parametrize("backend", BACKENDS)
def test_missing_and_corrupt_onnx_files(tmp_path: Path, backend: str) -> None:
    missing = tmp_path / "absent" / "yolo11n.onnx"
    with pytest.raises(FileNotFoundError, match="absent/yolo11n.onnx"):
        onnx_detector(missing, backend)
    corrupt = tmp_path / "corrupt.onnx"
    corrupt.write_bytes(b"certainly not a protobuf")
    with pytest.raises(ValueError, match="corrupt.onnx is not an ONNX model"):
        onnx_detector(corrupt, backend)


def test_spec_is_validated() -> None:
    with pytest.raises(ValueError, match="needs model_path"):
        DetectorSpec("onnx")
    with pytest.raises(ValueError, match="needs config_path"):
        DetectorSpec("darknet", model_path=Path("m.weights"))
    with pytest.raises(ValueError, match="unknown detector kind"):
        DetectorSpec("yolo", model_path=Path("m.onnx"))  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="runs ONNX and Darknet models, not HOG"):
        DetectorSpec("hog", backend="onnxruntime")
    with pytest.raises(ValueError, match="multiple of 32"):
        DetectorSpec("onnx", model_path=Path("m.onnx"), input_size_px=600)
    assert yolo11_anchor_count(640) == ANCHORS


def test_detections_validate_and_feed_sort() -> None:
    with pytest.raises(ValueError, match="differ in length"):
        Detections(np.zeros((2, 4)), np.zeros(1), np.zeros(2))
    detections = Detections([[0, 0, 10, 20]], [0.5], [COCO_PERSON])
    assert detections.sort_input().shape == (1, 5) and len(Detections.empty()) == 0
    assert SortTracker(SortConfig(min_hits=0)).step(detections.sort_input()).track_ids.tolist() == [1]


def test_bad_darknet_files(tmp_path: Path) -> None:
    weights = tmp_path / "m.weights"
    weights.write_bytes(np.zeros(16, np.int32).tobytes())
    with pytest.raises(FileNotFoundError, match="absent.cfg"):
        load_detector(DetectorSpec("darknet", model_path=weights, config_path=tmp_path / "absent.cfg"))
    prose = tmp_path / "prose.cfg"
    prose.write_text("hello\nworld\n")
    with pytest.raises(ValueError, match="no integer width and height in a \\[net\\] section"):
        load_detector(DetectorSpec("darknet", model_path=weights, config_path=prose))
    broken = tmp_path / "broken.cfg"
    broken.write_text("[net]\nwidth=320\nheight=320\n[convolutional]\nfilters\n")
    with pytest.raises(ValueError, match="not a Darknet model OpenCV can read"):
        load_detector(DetectorSpec("darknet", model_path=weights, config_path=broken))


def yolo_fastest(name: str) -> tuple[Path, Path]:
    folder = models_root() / YOLO_FASTEST
    cfg, weights = folder / f"{name}.cfg", folder / f"{name}.weights"
    if not (cfg.is_file() and weights.is_file()):
        pytest.skip(f"YOLO-Fastest model {name} not found under {folder} (set FEDVRU_MODELS)")
    return cfg, weights


@pytest.fixture(scope="module")
def pets09_frames() -> dict[int, np.ndarray]:
    """Frames 0, 100 and 200 of the PETS09 video (480×360, people 37–96 px tall)."""
    path = datasets_root() / "pets09_vtest" / "vtest.avi"
    if not path.is_file():
        pytest.skip(f"PETS09 video not found at {path} (set FEDVRU_DATASETS)")
    capture = cv2.VideoCapture(str(path))
    frames = {}
    for index in range(201):
        ok, frame = capture.read()
        assert ok, f"cannot read frame {index} of {path}"
        if index in (0, 100, 200):
            frames[index] = frame
    capture.release()
    return frames


def assert_walkers(detections: Detections, frame: np.ndarray, minimum: int) -> None:
    height, width = frame.shape[:2]
    boxes = detections.boxes_xyxy
    assert (boxes[:, :2] >= 0).all() and (boxes[:, 2] <= width).all() and (boxes[:, 3] <= height).all()
    heights = boxes[:, 3] - boxes[:, 1]
    plausible = (detections.class_ids == COCO_PERSON) & (heights >= 25) & (heights <= 120)
    assert plausible.sum() >= minimum, f"persons of plausible height: {heights[detections.class_ids == 0]}"
    assert plausible.mean() >= 0.75


def test_darknet_input_size_and_mismatched_weights() -> None:
    cfg, _ = yolo_fastest("yolo-fastest-1.1-xl")
    _, body_weights = yolo_fastest("yolo-fastest-1.1_body")
    assert darknet_input_size(cfg) == (320, 320)
    with pytest.raises(ValueError, match="do not belong together"):
        load_detector(DetectorSpec("darknet", model_path=body_weights, config_path=cfg))


@pytest.mark.parametrize(("name", "input_size_px"), [("yolo-fastest-1.1-xl", None), ("yolo-fastest-1.1_body", 416)])
def test_darknet_finds_the_walkers_of_pets09(
    pets09_frames: dict[int, np.ndarray], name: str, input_size_px: int | None
) -> None:
    cfg, weights = yolo_fastest(name)
    detector = load_detector(DetectorSpec("darknet", model_path=weights, config_path=cfg, input_size_px=input_size_px))
    for frame in pets09_frames.values():
        detections = detector.detect(frame)
        assert_walkers(detections, frame, minimum=3)
        overlaps = iou_matrix(detections.boxes_xyxy, detections.boxes_xyxy)[np.triu_indices(len(detections), 1)]
        assert (overlaps <= 0.45).all(), "Darknet's NMS default (0.45) leaves no duplicate walker"


def same_detections(left: Detections, right: Detections) -> bool:
    fields = ("boxes_xyxy", "scores", "class_ids")
    return all(np.array_equal(getattr(left, field), getattr(right, field)) for field in fields)


@pytest.mark.parametrize("backend", [*BACKENDS, "hog"])
def test_a_replica_detects_the_same_and_shares_no_network(tmp_path: Path, backend: str) -> None:
    """A chain's detector workers each get a replica: a cv2.dnn.Net (or a session) must not be shared."""
    model = write_yolo11_model(tmp_path / "m.onnx", [[320, 320, 64, 128]], [scores_for(COCO_PERSON, 0.9)])
    spec = DetectorSpec("hog") if backend == "hog" else DetectorSpec("onnx", model_path=model, backend=backend)
    detector = load_detector(spec)
    replica = detector.replica()
    assert type(replica) is type(detector) and replica.spec == spec
    plain = (int, float, str, DetectorSpec)
    shared = [name for name, value in vars(detector).items() if value is vars(replica)[name] and not isinstance(value, plain)]
    assert shared == []
    frame = grey_frame(360, 480)
    assert same_detections(replica.detect(frame), detector.detect(frame))


def test_darknet_replicas_in_two_threads_at_once_detect_as_one_alone(pets09_frames: dict[int, np.ndarray]) -> None:
    cfg, weights = yolo_fastest("yolo-fastest-1.1_body")
    detector = load_detector(DetectorSpec("darknet", model_path=weights, config_path=cfg))
    frames = list(pets09_frames.values()) * 4
    alone = [detector.detect(frame) for frame in frames]
    replicas = [detector, detector.replica()]
    together: list[list[Detections]] = [[], []]
    threads = [
        threading.Thread(target=lambda index=index: together[index].extend(replicas[index].detect(f) for f in frames))
        for index in range(2)
    ]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert all(same_detections(a, b) for run in together for a, b in zip(alone, run, strict=True))


def test_hog_finds_people_on_pets09_at_its_defaults(pets09_frames: dict[int, np.ndarray]) -> None:
    detector = load_detector(DetectorSpec("hog"))  # upscaled so that the walkers (37–96 px) reach its window
    for frame in pets09_frames.values():
        assert_walkers(detector.detect(frame), frame, minimum=3)


class OneWindowHog:
    """Stands in for cv2.HOGDescriptor: one 64×128 window at (100, 40) of the resized frame."""

    def __init__(self) -> None:
        self.image_shape: tuple[int, ...] = ()

    def detectMultiScale(self, image: np.ndarray, **kwargs: object) -> tuple[np.ndarray, np.ndarray]:  # noqa: N802
        self.image_shape = image.shape
        return np.array([[100, 40, 64, 128]]), np.array([1.5])


def test_hog_upscales_the_smallest_person_to_its_window_by_default(monkeypatch: pytest.MonkeyPatch) -> None:
    detector, window = HogPeopleDetector(DetectorSpec("hog")), OneWindowHog()
    monkeypatch.setattr(detector, "_hog", window)
    box = detector.detect(grey_frame(360, 480)).boxes_xyxy[0]
    gain = HOG_WINDOW_PERSON_HEIGHT_PX / HOG_MIN_PERSON_HEIGHT_PX
    assert window.image_shape == (round(360 * gain), round(480 * gain), 3)
    assert box[3] - box[1] == pytest.approx(HOG_MIN_PERSON_HEIGHT_PX, rel=1e-3)


def test_hog_windows_are_tightened_to_the_person(monkeypatch: pytest.MonkeyPatch) -> None:
    detector = HogPeopleDetector(DetectorSpec("hog", input_size_px=960))
    monkeypatch.setattr(detector, "_hog", OneWindowHog())
    detections = detector.detect(grey_frame(360, 480))  # upscaled ×2, so frame box = window / 2
    margin_x, margin_y = 64 * HOG_MARGIN_X_FRAC, 128 * HOG_MARGIN_Y_FRAC
    expected = np.array([100 + margin_x, 40 + margin_y, 164 - margin_x, 168 - margin_y]) / 2
    np.testing.assert_allclose(detections.boxes_xyxy, [expected])
    assert detections.class_ids.tolist() == [COCO_PERSON] and detections.scores.tolist() == [1.5]


def test_detectors_leave_opencv_threads_to_the_chain(tmp_path: Path) -> None:
    """The chain sets cv2's thread count for all its stages; loading or running a detector must not change it."""
    model = write_yolo11_model(tmp_path / "m.onnx", [[320, 320, 64, 128]], [scores_for(COCO_PERSON, 0.9)])
    specs = [DetectorSpec("onnx", model_path=model), DetectorSpec("hog")]
    cfg, weights = (models_root() / YOLO_FASTEST / f"yolo-fastest-1.1_body.{suffix}" for suffix in ("cfg", "weights"))
    if cfg.is_file() and weights.is_file():  # Darknet too, where the shared models are
        specs.append(DetectorSpec("darknet", model_path=weights, config_path=cfg))
    threads = cv2.getNumThreads()
    cv2.setNumThreads(3)
    try:
        for spec in specs:
            load_detector(spec).detect(grey_frame(360, 480))
            assert cv2.getNumThreads() == 3, spec.kind
    finally:
        cv2.setNumThreads(threads)


def hand_made(boxes: list[list[float]], classes: list[int]) -> Detections:
    return Detections(np.array(boxes, float), np.full(len(boxes), 0.9), np.array(classes))


def test_cyclist_rule_on_hand_made_boxes() -> None:
    detections = hand_made(
        [
            [110, 40, 150, 140],  # rider: lower half over the bicycle, centred on it
            [100, 100, 180, 160],  # bicycle (side view)
            [175, 60, 205, 160],  # walker beside it: overlaps a little, centre far off
            [300, 100, 340, 200],  # person whose centre is below the second bicycle's
            [290, 60, 350, 150],  # bicycle
            [500, 50, 540, 150],  # lone walker
        ],
        [COCO_PERSON, COCO_BICYCLE, COCO_PERSON, COCO_PERSON, COCO_BICYCLE, COCO_PERSON],
    )
    assert cyclist_flags(detections).tolist() == [True, False, False, False, False, False]
    assert not cyclist_flags(detections.select(detections.class_ids == COCO_PERSON)).any()


def test_a_bicycle_carries_one_rider_and_motorcycles_count_when_asked() -> None:
    two_over_one = hand_made(
        [[110, 40, 150, 140], [112, 50, 148, 125], [100, 100, 180, 160]], [COCO_PERSON, COCO_PERSON, COCO_BICYCLE]
    )
    assert cyclist_flags(two_over_one).tolist() == [True, False, False]
    on_motorcycle = hand_made([[110, 40, 150, 140], [100, 100, 180, 160]], [COCO_PERSON, COCO_MOTORCYCLE])
    assert cyclist_flags(on_motorcycle).tolist() == [False, False]
    assert cyclist_flags(on_motorcycle, vehicle_class_ids=(COCO_BICYCLE, COCO_MOTORCYCLE)).tolist() == [True, False]


def test_voter_takes_the_majority_and_ties_go_to_pedestrian() -> None:
    voter = TrackLabelVoter()
    voter.add([1, 2, 3], [True, True, False])
    voter.add([1, 2, 3], [True, False, False])
    voter.add([1], [False])
    assert voter.labels() == {1: CYCLIST, 2: PEDESTRIAN, 3: PEDESTRIAN}
    with pytest.raises(KeyError):
        voter.label(4)
    with pytest.raises(ValueError, match="2 track ids but 1 flags"):
        voter.add([1, 2], [True])


def test_cyclists_are_labelled_per_track_through_sort() -> None:
    """The intended use: flags on all boxes, persons tracked, each track's flags voted."""
    tracker, voter = SortTracker(SortConfig(min_hits=1)), TrackLabelVoter()
    for step in range(12):
        x = 10.0 * step
        boxes = [[110 + x, 40, 150 + x, 140], [500 - x, 50, 540 - x, 150]]
        classes = [COCO_PERSON, COCO_PERSON]
        if step % 4:  # the bicycle is missed in a quarter of the frames
            boxes.append([100 + x, 100, 180 + x, 160])
            classes.append(COCO_BICYCLE)
        detections = hand_made(boxes, classes)
        persons = np.flatnonzero(detections.class_ids == COCO_PERSON)
        flags = cyclist_flags(detections)[persons]
        frame = tracker.step(detections.select(persons).sort_input())
        voter.add(frame.track_ids, flags[frame.detection_indices])
    assert sorted(voter.labels().values()) == [CYCLIST, PEDESTRIAN]
