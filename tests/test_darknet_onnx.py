"""Darknet models on onnxruntime (``fedvru.perception.darknet_onnx``): the graph built from cfg + weights
gives OpenCV DNN's region rows and detections, and what it does not support is refused by name."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from conftest import datasets_root, models_root

from fedvru.perception.detection import Detections, DetectorSpec, load_detector

pytestmark = pytest.mark.skipif(
    importlib.util.find_spec("onnxruntime") is None or importlib.util.find_spec("onnx") is None,
    reason="onnxruntime and onnx (the onnxruntime extra) not installed",
)

INPUT_PX = 64
CLASSES = 3
NET = f"[net]\nbatch=8\nwidth={INPUT_PX}\nheight={INPUT_PX}\nchannels=3\nmomentum=0.9\n"
YOLO = (
    "[yolo]\nmask = {mask}\nanchors = 4,6, 8,10, 12,20, 20,16, 24,40, 48,50\nclasses={classes}\nnum=6\n"
    "scale_x_y = {scale}\njitter=.15\nignore_thresh = .5\nrandom=0\n"
)


def conv(filters: int, size: int, stride: int = 1, groups: int = 1, bn: bool = True, activation: str = "leaky") -> str:
    return (
        f"[convolutional]\nfilters={filters}\nsize={size}\nstride={stride}\npad=1\ngroups={groups}\n"
        f"batch_normalize={int(bn)}\nactivation={activation}\n"
    )


# Every section kind the converter supports: a depthwise conv with BN, a shortcut over a dropout, a
# stride-2 maxpool, the stride-1 SPP pools (3, 5, 9), routes (one layer, several, an absolute index),
# an upsample and two heads, one with scale_x_y ≠ 1.
HEAD_FILTERS = 3 * (5 + CLASSES)
TINY_SECTIONS = [
    conv(8, 3, stride=2),  # 0: 32 × 32
    conv(8, 3, groups=8),  # 1: depthwise
    conv(8, 1, activation="linear"),  # 2
    "[dropout]\nprobability=.2\n",  # 3
    "[shortcut]\nfrom=-4\nactivation=linear\n",  # 4: + layer 0
    conv(16, 3),  # 5
    "[maxpool]\nsize=2\nstride=2\n",  # 6: 16 × 16
    "[maxpool]\nstride=1\nsize=3\n",  # 7
    "[route]\nlayers=-2\n",  # 8
    "[maxpool]\nstride=1\nsize=5\n",  # 9
    "[route]\nlayers=-4\n",  # 10
    "[maxpool]\nstride=1\nsize=9\n",  # 11
    "[route]\nlayers=-1,-3,-5,-6\n",  # 12: 64 channels
    conv(16, 1),  # 13
    conv(16, 5, groups=16),  # 14: depthwise 5 × 5
    conv(HEAD_FILTERS, 1, bn=False, activation="linear"),  # 15
    YOLO.format(mask="3,4,5", classes=CLASSES, scale="1.05"),  # 16
    "[route]\nlayers = -3\n",  # 17: layer 14
    "[upsample]\nstride=2\n",  # 18: 32 × 32
    "[route]\nlayers = -1, 4\n",  # 19
    conv(16, 3),  # 20
    conv(HEAD_FILTERS, 1, bn=False, activation="linear"),  # 21
    YOLO.format(mask="0,1,2", classes=CLASSES, scale="1.0"),  # 22
]
# (input channels, filters, size, groups, batch norm) of each conv above, in order: what the weights hold
TINY_CONVS = [
    (3, 8, 3, 1, True), (8, 8, 3, 8, True), (8, 8, 1, 1, True), (8, 16, 3, 1, True), (64, 16, 1, 1, True),
    (16, 16, 5, 16, True), (16, HEAD_FILTERS, 1, 1, False), (24, 16, 3, 1, True), (16, HEAD_FILTERS, 1, 1, False),
]


def write_weights(path: Path, seed: int = 0, version: tuple[int, int] = (0, 2), drop: int = 0) -> Path:
    """Darknet's layout: header, then per conv biases, [scales, rolling mean, rolling variance,] weights."""
    rng = np.random.default_rng(seed)
    parts: list[np.ndarray] = []
    for channels, filters, size, groups, bn in TINY_CONVS:
        parts.append(rng.normal(0.0, 0.3, filters))  # biases
        if bn:
            parts += [rng.uniform(0.5, 1.5, filters), rng.normal(0.0, 0.2, filters), rng.uniform(0.5, 1.5, filters)]
        fan_in = channels // groups * size * size
        parts.append(rng.normal(0.0, 1.5 / np.sqrt(fan_in), filters * fan_in))
    floats = np.concatenate(parts).astype("<f4")
    seen = np.array([1000], "<i8" if version[0] * 10 + version[1] >= 2 else "<i4")
    path.write_bytes(np.array([*version, 0], "<i4").tobytes() + seen.tobytes() + floats[: len(floats) - drop].tobytes())
    return path


def tiny_model(tmp_path: Path, sections: list[str] = TINY_SECTIONS, **weights: object) -> tuple[Path, Path]:
    cfg = tmp_path / "tiny.cfg"
    cfg.write_text(NET + "\n" + "\n".join(sections))
    return cfg, write_weights(tmp_path / "tiny.weights", **weights)  # type: ignore[arg-type]


def random_frames(count: int, seed: int = 1) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    smooth = [cv2.GaussianBlur(rng.integers(0, 256, (90, 120, 3), dtype=np.uint8), (0, 0), 3) for _ in range(count)]
    return [cv2.normalize(frame, None, 0, 255, cv2.NORM_MINMAX) for frame in smooth]


def detector(cfg: Path, weights: Path, backend: str, **spec: object):
    return load_detector(DetectorSpec("darknet", model_path=weights, config_path=cfg, backend=backend, **spec))  # type: ignore[arg-type]


def assert_same(left: Detections, right: Detections) -> None:
    assert len(left) == len(right)
    np.testing.assert_array_equal(left.class_ids, right.class_ids)
    np.testing.assert_allclose(left.boxes_xyxy, right.boxes_xyxy, rtol=1e-4, atol=1e-3)
    np.testing.assert_allclose(left.scores, right.scores, rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("version", [(0, 2), (0, 1)])  # seen as int64, then as int32
def test_tiny_graph_gives_opencvs_region_rows(tmp_path: Path, version: tuple[int, int]) -> None:
    from fedvru.perception.darknet_onnx import INPUT_NAME, darknet_graph, region_rows
    from fedvru.perception.detection import _import_onnxruntime, _onnxruntime_session

    cfg, weights = tiny_model(tmp_path, version=version)
    net = cv2.dnn.readNetFromDarknet(str(cfg), str(weights))
    graph = darknet_graph(cfg, weights)
    assert [len(head.anchors_px) for head in graph.heads] == [3, 3] and graph.heads[0].scale_x_y == 1.05
    session = _onnxruntime_session(_import_onnxruntime("onnx"), graph.model.SerializeToString(), 1)
    for frame in random_frames(3):
        blob = cv2.dnn.blobFromImage(cv2.resize(frame, (INPUT_PX, INPUT_PX)), 1 / 255.0, swapRB=True)
        net.setInput(blob)
        expected = [out.reshape(-1, 5 + CLASSES) for out in net.forward(net.getUnconnectedOutLayersNames())]
        heads = session.run([head.output for head in graph.heads], {INPUT_NAME: blob})
        got = [region_rows(out, head, INPUT_PX, INPUT_PX, -1.0) for out, head in zip(heads, graph.heads)]
        assert [rows.shape for rows in got] == [rows.shape for rows in expected] == [(16 * 16 * 3, 8), (32 * 32 * 3, 8)]
        for mine, theirs in zip(got, expected):
            np.testing.assert_allclose(mine, theirs, rtol=1e-4, atol=2e-6)
            assert ((theirs[:, 5:] > 0) == (mine[:, 5:] > 0)).all()  # the same class scores cut at thresh 0.2
        assert 0.05 < (expected[1][:, 4] > 0.5).mean() < 0.95, "objectness spread on both sides of the threshold"


@pytest.mark.parametrize("input_size_px", [None, 96])
def test_tiny_detections_equal_on_both_backends(tmp_path: Path, input_size_px: int | None) -> None:
    cfg, weights = tiny_model(tmp_path)
    spec = dict(input_size_px=input_size_px, confidence_threshold=0.3, class_ids=tuple(range(CLASSES)))
    opencv, onnxruntime = detector(cfg, weights, "opencv", **spec), detector(cfg, weights, "onnxruntime", **spec)
    replica = onnxruntime.replica()
    assert replica._run is not onnxruntime._run  # a session of its own
    counts = []
    for frame in random_frames(4, seed=2):
        expected = opencv.detect(frame)
        assert_same(onnxruntime.detect(frame), expected)
        assert_same(replica.detect(frame), expected)
        counts.append(len(expected))
    assert sum(counts) > 0


def test_weights_one_float_short_are_refused(tmp_path: Path) -> None:
    cfg, weights = tiny_model(tmp_path, drop=1)
    needed = sum(f + 3 * f * bn + f * c // g * s * s for c, f, s, g, bn in TINY_CONVS)
    with pytest.raises(ValueError, match=rf"tiny.weights holds {needed - 1} parameters but .*tiny.cfg needs {needed}: "):
        detector(cfg, weights, "onnxruntime")


@pytest.mark.parametrize(
    ("replace", "by", "message"),
    [
        ("[dropout]\nprobability=.2\n", "[reorg]\nstride=2\n", r"tiny.cfg:\d+ \[reorg\]: section not supported"),
        ("[route]\nlayers=-2\n", "[route]\nlayers=-2\ngroups=2\ngroup_id=1\n", r"\[route\]: key\(s\) group_id, groups not"),
        (conv(16, 3), conv(16, 3, activation="mish"), r"\[convolutional\]: activation=mish not supported"),
        ("[shortcut]\nfrom=-4\n", "[shortcut]\nfrom=-4\nweights_type=per_channel\n", r"\[shortcut\]: key\(s\) weights_type"),
        ("random=0\n", "random=0\nnms_threshold=0.45\n", r"\[yolo\]: nms_threshold > 0"),
    ],
)
def test_unsupported_cfg_is_refused_by_name(tmp_path: Path, replace: str, by: str, message: str) -> None:
    sections = [section.replace(replace, by, 1) for section in TINY_SECTIONS]
    assert sections != TINY_SECTIONS
    cfg, weights = tiny_model(tmp_path, sections)
    with pytest.raises(ValueError, match=message):
        detector(cfg, weights, "onnxruntime")


def test_missing_onnx_names_the_extra(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    cfg, weights = tiny_model(tmp_path)
    monkeypatch.setitem(sys.modules, "onnx", None)  # import onnx now raises ImportError
    with pytest.raises(ImportError, match=r"needs onnxruntime and onnx .*pip install 'fedvru\[onnxruntime\]'"):
        detector(cfg, weights, "onnxruntime")


def test_session_threads_come_from_the_spec(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from fedvru.perception import detection

    cfg, weights = tiny_model(tmp_path)
    with pytest.raises(ValueError, match="threads must be >= 1"):
        DetectorSpec("darknet", model_path=weights, config_path=cfg, backend="onnxruntime", threads=0)
    options = []
    original = detection._onnxruntime_session

    def spy(onnxruntime, model, threads):
        session = original(onnxruntime, model, threads)
        options.append(session.get_session_options())
        return session

    monkeypatch.setattr(detection, "_onnxruntime_session", spy)
    detector(cfg, weights, "onnxruntime", threads=2).replica()
    assert [(o.intra_op_num_threads, o.inter_op_num_threads) for o in options] == [(2, 1), (2, 1)]


def test_yolo_fastest_xl_608_on_pets09_equals_opencv() -> None:
    folder = models_root() / "yolo-fastest-1.1"
    cfg, weights = folder / "yolo-fastest-1.1-xl.cfg", folder / "yolo-fastest-1.1-xl.weights"
    video = datasets_root() / "pets09_vtest" / "vtest.avi"
    if not (cfg.is_file() and weights.is_file()):
        pytest.skip(f"YOLO-Fastest XL not found under {folder} (set FEDVRU_MODELS)")
    if not video.is_file():
        pytest.skip(f"PETS09 video not found at {video} (set FEDVRU_DATASETS)")
    capture = cv2.VideoCapture(str(video))
    frames = []
    for index in range(301):
        ok, frame = capture.read()
        assert ok, f"cannot read frame {index} of {video}"
        if index % 100 == 0:
            frames.append(frame)
    capture.release()
    spec = dict(input_size_px=608, confidence_threshold=0.1)  # down to the tracker's floor, as in the chain
    opencv, onnxruntime = detector(cfg, weights, "opencv", **spec), detector(cfg, weights, "onnxruntime", **spec)
    for frame in frames:
        expected = opencv.detect(frame)
        assert len(expected) >= 3
        assert_same(onnxruntime.detect(frame), expected)
