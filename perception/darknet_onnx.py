"""A Darknet YOLO (cfg + weights) as an ONNX graph built in memory, for onnxruntime.

No file and no training framework: the cfg is parsed here, the .weights read as Darknet writes
them, batch normalisation folded into the convolutions, and the graph assembled with
``onnx.helper`` from NumPy arrays. The graph ends at each [yolo] head's raw convolution output
(1 × A·(5+nc) × H × W); ``region_rows`` decodes it in NumPy into OpenCV DNN's region rows, so that
``DarknetDetector`` gives the same detections on either runtime.

What OpenCV's importer does, and so what is reproduced here (OpenCV 4.x, ``darknet_io.cpp`` and
``region_layer.cpp``): batch norm with ε = 1e-6 under the square root; ``pad=1`` means
padding = size // 2, else ``padding``; leaky slope 0.1; a maxpool pads ``padding`` (default
size − 1) split floor/ceil between the leading and trailing side, so a stride-1 SPP pool keeps the
size; upsample is nearest; dropout is the identity. A [yolo] row is [cx, cy, w, h relative to the
input, objectness, class scores] in (cell row, cell column, anchor) order, with
cx = (column + (σ(tx) − ½)·scale_x_y + ½) / columns, w = e^tw · anchor_w / input width,
objectness σ(to), and each class score σ(to)·σ(tc), set to 0 unless it exceeds the head's
``thresh`` (0.2 when the cfg gives none). OpenCV's in-layer NMS runs only when a [yolo] section
sets ``nms_threshold`` above 0; such a cfg is refused, as is every section and key not listed
in ``SECTION_KEYS`` or ``TRAINING_KEYS``, with the section and its line named.

This module needs ``onnx`` (the ``onnxruntime`` extra); ``fedvru.perception.detection`` imports it
only when a Darknet model is run on onnxruntime.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

from fedvru.perception.detection import _check_darknet_weight_count, _darknet_header_bytes

OPSET = 13
BATCH_NORM_EPSILON = 1e-6  # OpenCV's (Darknet adds .000001 to the standard deviation instead)
LEAKY_SLOPE = 0.1
DEFAULT_CLASS_THRESHOLD = 0.2  # OpenCV's [yolo] thresh when the cfg gives none
INPUT_NAME = "data"

# What each supported section's keys mean here; keys only the trainer reads are in TRAINING_KEYS.
SECTION_KEYS: dict[str, frozenset[str]] = {
    "net": frozenset({"width", "height", "channels"}),
    "convolutional": frozenset({"filters", "size", "stride", "pad", "padding", "groups", "batch_normalize", "activation"}),
    "shortcut": frozenset({"from", "activation"}),
    "route": frozenset({"layers"}),
    "maxpool": frozenset({"size", "stride", "padding"}),
    "upsample": frozenset({"stride"}),
    "dropout": frozenset(),
    "yolo": frozenset({"mask", "anchors", "classes", "num", "scale_x_y", "thresh", "nms_threshold"}),
}
TRAINING_KEYS: dict[str, frozenset[str]] = {
    "net": frozenset({
        "batch", "subdivisions", "momentum", "decay", "angle", "saturation", "exposure", "hue", "learning_rate",
        "burn_in", "max_batches", "policy", "steps", "scales", "mosaic", "letter_box", "flip", "blur", "mixup",
        "cutmix", "max_chart_loss", "power", "gamma", "step", "adam", "B1", "B2", "eps",
    }),
    "dropout": frozenset({"probability", "dropblock", "dropblock_size_abs", "dropblock_size_rel"}),
    "yolo": frozenset({
        "jitter", "ignore_thresh", "truth_thresh", "random", "iou_thresh", "cls_normalizer", "iou_normalizer",
        "iou_loss", "nms_kind", "beta_nms", "max_delta", "obj_normalizer", "resize", "counters_per_class",
        "label_smooth_eps", "focal_loss", "objectness_smooth", "max",
    }),
}
ACTIVATIONS = ("leaky", "linear")


@dataclass(frozen=True)
class Section:
    kind: str
    options: dict[str, str]
    line: int  # where its [header] is in the cfg, 1-based

    def where(self, cfg_path: Path) -> str:
        return f"{cfg_path}:{self.line} [{self.kind}]"


@dataclass(frozen=True)
class YoloHead:
    """One [yolo] section: which graph output it decodes and how."""

    output: str
    anchors_px: np.ndarray  # (A, 2) width, height in input pixels: the masked anchors
    classes: int
    scale_x_y: float
    class_threshold: float


@dataclass(frozen=True)
class DarknetGraph:
    model: onnx.ModelProto
    width_px: int
    height_px: int
    heads: tuple[YoloHead, ...]


def parse_cfg(cfg_path: Path) -> list[Section]:
    """The cfg's sections in order, [net] first; a key outside a section, or a line that is no
    ``key=value``, is a ValueError naming the line."""
    sections: list[Section] = []
    for number, raw_line in enumerate(cfg_path.read_text(errors="replace").splitlines(), start=1):
        line = raw_line.split("#", 1)[0].split(";", 1)[0].strip()
        if not line:
            continue
        if line.startswith("["):
            if not line.endswith("]"):
                raise ValueError(f"{cfg_path}:{number}: unterminated section header {line!r}")
            kind = line[1:-1].strip()
            sections.append(Section("net" if kind == "network" else kind, {}, number))
        elif "=" in line and sections:
            key, value = (part.strip() for part in line.split("=", 1))
            sections[-1].options[key] = value
        else:
            raise ValueError(f"{cfg_path}:{number}: expected [section] or key=value, got {line!r}")
    if not sections or sections[0].kind != "net":
        raise ValueError(f"{cfg_path}: a Darknet cfg starts with a [net] section")
    return sections


def _check_keys(section: Section, cfg_path: Path) -> None:
    if section.kind not in SECTION_KEYS:
        raise ValueError(
            f"{section.where(cfg_path)}: section not supported by the onnxruntime backend "
            f"(supported: {', '.join(sorted(SECTION_KEYS))}); run this model with --backend opencv"
        )
    unknown = set(section.options) - SECTION_KEYS[section.kind] - TRAINING_KEYS.get(section.kind, frozenset())
    if unknown:
        raise ValueError(
            f"{section.where(cfg_path)}: key(s) {', '.join(sorted(unknown))} not supported by the onnxruntime backend; "
            "run this model with --backend opencv"
        )


def _int(section: Section, key: str, default: int | None, cfg_path: Path) -> int:
    value = section.options.get(key)
    if value is None:
        if default is None:
            raise ValueError(f"{section.where(cfg_path)}: needs {key}=")
        return default
    try:
        return int(value)
    except ValueError:
        raise ValueError(f"{section.where(cfg_path)}: {key}={value!r} is not an integer") from None


def _float(section: Section, key: str, default: float, cfg_path: Path) -> float:
    value = section.options.get(key)
    try:
        return default if value is None else float(value)
    except ValueError:
        raise ValueError(f"{section.where(cfg_path)}: {key}={value!r} is not a number") from None


def _numbers(section: Section, key: str, cfg_path: Path, kind: type = int) -> list:
    value = section.options.get(key)
    if not value:
        raise ValueError(f"{section.where(cfg_path)}: needs {key}=")
    try:
        return [kind(part) for part in value.split(",") if part.strip()]
    except ValueError:
        raise ValueError(f"{section.where(cfg_path)}: {key}={value!r} is not a list of numbers") from None


def _activation(section: Section, cfg_path: Path) -> str:
    activation = section.options.get("activation", "linear")
    allowed = ACTIVATIONS if section.kind == "convolutional" else ("linear",)
    if activation not in allowed:
        raise ValueError(
            f"{section.where(cfg_path)}: activation={activation} not supported by the onnxruntime backend "
            f"(supported: {', '.join(allowed)})"
        )
    return activation


def _layer_index(section: Section, index: int, relative_to: int, count: int, cfg_path: Path) -> int:
    """A route's or shortcut's layer reference: negative counts back from ``relative_to``."""
    absolute = index + relative_to if index < 0 else index
    if not 0 <= absolute < count:
        raise ValueError(f"{section.where(cfg_path)}: refers to layer {index}, which does not precede it")
    return absolute


def darknet_graph(cfg_path: Path, weights_path: Path, width_px: int | None = None, height_px: int | None = None) -> DarknetGraph:
    """The ONNX graph of a cfg + weights pair at an input of width × height (None: the cfg's).

    Raises ValueError for what is not supported (named by section, line and key) and for a weights
    file whose parameter count differs from what the cfg needs."""
    sections = parse_cfg(cfg_path)
    for section in sections:
        _check_keys(section, cfg_path)
    net = sections[0]
    width = width_px or _int(net, "width", None, cfg_path)
    height = height_px or _int(net, "height", None, cfg_path)
    channels = _int(net, "channels", 3, cfg_path)
    # All of it now (3.7 MB for XL); the count is checked against the cfg's need once that is known.
    weights = np.fromfile(weights_path, dtype="<f4", offset=_darknet_header_bytes(weights_path))
    offset = 0

    def take(count: int) -> np.ndarray:
        """The next ``count`` parameters; zeros past the end, so that the whole need is counted."""
        nonlocal offset
        part = weights[offset : offset + count] if offset + count <= len(weights) else np.zeros(count, np.float32)
        offset += count
        return part

    nodes: list[onnx.NodeProto] = []
    initializers: list[onnx.TensorProto] = []
    outputs: list[str] = []  # each Darknet layer's output tensor
    shapes: list[tuple[int, int, int]] = []  # each layer's (channels, height, width)
    heads: list[YoloHead] = []
    graph_outputs: list[onnx.ValueInfoProto] = []
    current, shape = INPUT_NAME, (channels, height, width)

    def constant(name: str, array: np.ndarray) -> str:
        initializers.append(numpy_helper.from_array(np.ascontiguousarray(array), name))
        return name

    for index, section in enumerate(sections[1:]):
        name = f"{section.kind}_{index}"
        kind = section.kind
        if kind == "convolutional":
            filters = _int(section, "filters", None, cfg_path)
            size = _int(section, "size", None, cfg_path)
            stride = _int(section, "stride", 1, cfg_path)
            groups = _int(section, "groups", 1, cfg_path)
            padding = size // 2 if _int(section, "pad", 0, cfg_path) else _int(section, "padding", 0, cfg_path)
            batch_normalize = _int(section, "batch_normalize", 0, cfg_path) == 1
            activation = _activation(section, cfg_path)
            if min(filters, size, stride, groups) < 1 or shape[0] % groups or filters % groups:
                raise ValueError(
                    f"{section.where(cfg_path)}: filters={filters}, size={size}, stride={stride}, groups={groups} "
                    f"do not fit its {shape[0]} input channels"
                )
            kernel_count = filters * (shape[0] // groups) * size * size
            biases = take(filters)
            if batch_normalize:
                scales, mean, variance = take(filters), take(filters), take(filters)
            kernel = take(kernel_count)
            kernel = kernel.reshape(filters, shape[0] // groups, size, size).astype(np.float32)
            if batch_normalize:
                gain = scales / np.sqrt(variance + BATCH_NORM_EPSILON)
                kernel = kernel * gain[:, None, None, None]
                biases = biases - mean * gain
            nodes.append(helper.make_node(
                "Conv", [current, constant(f"{name}.weight", kernel), constant(f"{name}.bias", biases.astype(np.float32))],
                [name], kernel_shape=[size, size], strides=[stride, stride], pads=[padding] * 4, group=groups,
            ))
            if activation == "leaky":
                nodes.append(helper.make_node("LeakyRelu", [name], [f"{name}.leaky"], alpha=LEAKY_SLOPE))
                name = f"{name}.leaky"
            out_height = (shape[1] + 2 * padding - size) // stride + 1
            out_width = (shape[2] + 2 * padding - size) // stride + 1
            current, shape = name, (filters, out_height, out_width)
        elif kind == "shortcut":
            _activation(section, cfg_path)
            source = _layer_index(section, _int(section, "from", None, cfg_path), index, index, cfg_path)
            if shapes[source] != shape:
                raise ValueError(
                    f"{section.where(cfg_path)}: adds layer {source} of shape {shapes[source]} to {shape}; "
                    "only equal shapes are supported"
                )
            nodes.append(helper.make_node("Add", [current, outputs[source]], [name]))
            current = name
        elif kind == "route":
            sources = [_layer_index(section, i, index, index, cfg_path) for i in _numbers(section, "layers", cfg_path)]
            if len({shapes[s][1:] for s in sources}) != 1:
                raise ValueError(f"{section.where(cfg_path)}: joins layers of different sizes {[shapes[s] for s in sources]}")
            if len(sources) == 1:
                current, shape = outputs[sources[0]], shapes[sources[0]]
            else:
                nodes.append(helper.make_node("Concat", [outputs[s] for s in sources], [name], axis=1))
                current = name
                shape = (sum(shapes[s][0] for s in sources), *shapes[sources[0]][1:])
        elif kind == "maxpool":
            size = _int(section, "size", 2, cfg_path)
            stride = _int(section, "stride", 2, cfg_path)
            padding = _int(section, "padding", size - 1, cfg_path)
            if min(size, stride) < 1 or padding < 0:
                raise ValueError(f"{section.where(cfg_path)}: size={size}, stride={stride}, padding={padding}")
            before, after = padding // 2, padding - padding // 2
            nodes.append(helper.make_node(
                "MaxPool", [current], [name], kernel_shape=[size, size], strides=[stride, stride],
                pads=[before, before, after, after],
            ))
            current = name
            shape = (shape[0], (shape[1] + padding - size) // stride + 1, (shape[2] + padding - size) // stride + 1)
        elif kind == "upsample":
            stride = _int(section, "stride", 2, cfg_path)
            if stride < 1:
                raise ValueError(f"{section.where(cfg_path)}: stride={stride}; only upsampling (stride ≥ 1) is supported")
            scales = constant(f"{name}.scales", np.array([1, 1, stride, stride], np.float32))
            nodes.append(helper.make_node(
                "Resize", [current, "", scales], [name], mode="nearest",
                coordinate_transformation_mode="asymmetric", nearest_mode="floor",
            ))
            current, shape = name, (shape[0], shape[1] * stride, shape[2] * stride)
        elif kind == "dropout":
            pass  # the identity at inference
        elif kind == "yolo":
            heads.append(_yolo_head(section, current, shape, cfg_path))
            graph_outputs.append(helper.make_tensor_value_info(current, TensorProto.FLOAT, [1, *shape]))
        outputs.append(current)
        shapes.append(shape)
    _check_darknet_weight_count(cfg_path, weights_path, offset)
    if not heads:
        raise ValueError(f"{cfg_path}: no [yolo] section, so nothing to detect with")
    graph = helper.make_graph(
        nodes,
        cfg_path.stem,
        [helper.make_tensor_value_info(INPUT_NAME, TensorProto.FLOAT, [1, channels, height, width])],
        graph_outputs,
        initializers,
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)], producer_name="fedvru")
    model.ir_version = 8
    return DarknetGraph(model, width, height, tuple(heads))


def _yolo_head(section: Section, output: str, shape: tuple[int, int, int], cfg_path: Path) -> YoloHead:
    classes = _int(section, "classes", None, cfg_path)
    anchors = np.array(_numbers(section, "anchors", cfg_path, float), dtype=np.float32)
    number = _int(section, "num", len(anchors) // 2, cfg_path)
    mask = _numbers(section, "mask", cfg_path) if "mask" in section.options else list(range(number))
    if classes < 1 or len(anchors) != 2 * number or not all(0 <= m < number for m in mask):
        raise ValueError(
            f"{section.where(cfg_path)}: classes={classes}, num={number}, {len(anchors)} anchor values and mask {mask} "
            "do not fit together"
        )
    if _float(section, "nms_threshold", 0.0, cfg_path) > 0:
        raise ValueError(
            f"{section.where(cfg_path)}: nms_threshold > 0 (OpenCV's NMS inside the layer) is not supported by the "
            "onnxruntime backend; the detector runs its own NMS"
        )
    if shape[0] != len(mask) * (5 + classes):
        raise ValueError(
            f"{section.where(cfg_path)}: its input has {shape[0]} channels, {len(mask)} anchors × (5 + {classes}) expected"
        )
    return YoloHead(
        output,
        anchors.reshape(-1, 2)[mask],
        classes,
        _float(section, "scale_x_y", 1.0, cfg_path),
        _float(section, "thresh", DEFAULT_CLASS_THRESHOLD, cfg_path),
    )


def _sigmoid(values: np.ndarray) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-values))


def region_rows(output: np.ndarray, head: YoloHead, width_px: int, height_px: int, min_objectness: float) -> np.ndarray:
    """OpenCV DNN's region rows of one head's raw output (1 × A·(5+nc) × H × W), only those whose
    objectness exceeds ``min_objectness``, in OpenCV's (cell row, cell column, anchor) order."""
    anchors = len(head.anchors_px)
    rows, columns = output.shape[2:]
    cells = output.reshape(anchors, 5 + head.classes, rows, columns)
    objectness = _sigmoid(cells[:, 4].transpose(1, 2, 0))  # (rows, columns, anchors)
    y, x, a = np.nonzero(objectness > min_objectness)
    picked = _sigmoid(cells[a, :, y, x])  # (K, 5 + nc)
    scale_x_y, half = np.float32(head.scale_x_y), np.float32(0.5)
    picked[:, 0] = (x + ((picked[:, 0] - half) * scale_x_y + half)) / np.float32(columns)
    picked[:, 1] = (y + ((picked[:, 1] - half) * scale_x_y + half)) / np.float32(rows)
    picked[:, 2] = np.exp(cells[a, 2, y, x]) * head.anchors_px[a, 0] / np.float32(width_px)
    picked[:, 3] = np.exp(cells[a, 3, y, x]) * head.anchors_px[a, 1] / np.float32(height_px)
    scores = picked[:, 4:5] * picked[:, 5:]
    picked[:, 5:] = np.where(scores > head.class_threshold, scores, np.float32(0))
    return picked
