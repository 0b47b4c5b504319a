"""The names of perception's choices, importable without OpenCV, SciPy or torch.

A vehicle's configuration names its detector, frame source and tracker; loading that configuration (and
every command that does, ``--help`` included) must not pay for the libraries that run them.
"""

from __future__ import annotations

from typing import Literal

DetectorKind = Literal["onnx", "darknet", "hog"]
Backend = Literal["opencv", "onnxruntime"]  # the runtime of an ONNX or Darknet model
SourceKind = Literal["video", "camera", "images", "det", "emulated"]
SOURCE_KINDS: tuple[SourceKind, ...] = ("video", "camera", "images", "det", "emulated")
TrackerKind = Literal["ocbyte", "sort"]
TRACKER_KINDS: tuple[TrackerKind, ...] = ("ocbyte", "sort")
