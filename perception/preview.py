"""The annotated preview of a run: each frame with its tracks' boxes and ids, as a video or PNG files."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

import cv2
import numpy as np

from fedvru.perception.chain import TrackedFrame
from fedvru.perception.detection import CYCLIST
from fedvru.perception.sort import SortFrame

PreviewMode = Literal["video", "frames", "none"]
PREVIEW_MODES: tuple[PreviewMode, ...] = ("video", "frames", "none")

# Pedestrians in colours told apart by id, cyclists all in red so they stand out.
_PEDESTRIAN_PALETTE_BGR = ((75, 180, 60), (25, 225, 255), (200, 130, 0), (48, 130, 245), (180, 30, 145), (240, 240, 70))
_CYCLIST_BGR = (0, 0, 255)


def draw_tracks(image_bgr: np.ndarray, reported: SortFrame, labels: dict[int, str]) -> np.ndarray:
    """A copy of the frame with each reported track's box and id; cyclists (by the vote so far) in red."""
    canvas = image_bgr.copy()
    for box, track_id in zip(reported.boxes, reported.track_ids):
        label = labels[int(track_id)]
        palette = _PEDESTRIAN_PALETTE_BGR
        colour = _CYCLIST_BGR if label == CYCLIST else palette[int(track_id) % len(palette)]
        x1, y1, x2, y2 = (int(round(v)) for v in box)
        cv2.rectangle(canvas, (x1, y1), (x2, y2), colour, 2)
        text = f"{track_id} {CYCLIST}" if label == CYCLIST else str(track_id)  # neighbours' labels would overlap
        cv2.putText(canvas, text, (x1, max(y1 - 4, 10)), cv2.FONT_HERSHEY_SIMPLEX, 0.4, colour, 1, cv2.LINE_AA)
    return canvas


class PreviewWriter:
    """The annotated frames as one video (mp4v) or as numbered PNG files; frames without pixels are skipped."""

    def __init__(self, path: Path, mode: Literal["video", "frames"], fps: float) -> None:
        self.path = path
        self._mode = mode
        self._fps = fps
        self._video: cv2.VideoWriter | None = None
        self._size: tuple[int, int] | None = None
        self.frames_written = 0

    def __call__(self, tracked: TrackedFrame) -> None:
        item = tracked.source
        if item.image_bgr is None:
            return
        canvas = draw_tracks(item.image_bgr, tracked.reported, tracked.labels)
        if self._mode == "frames":
            self.path.mkdir(parents=True, exist_ok=True)
            if not cv2.imwrite(str(self.path / f"{item.frame:06d}.png"), canvas):
                raise ValueError(f"cannot write a preview frame into {self.path}")
        else:
            size = (canvas.shape[1], canvas.shape[0])
            if self._video is None:
                self._video = cv2.VideoWriter(str(self.path), cv2.VideoWriter_fourcc(*"mp4v"), self._fps, size)
                if not self._video.isOpened():
                    raise ValueError(f"OpenCV cannot write an mp4v video at {self.path}")
                self._size = size
            elif size != self._size:
                raise ValueError(f"frame {item.frame} is {size} but the preview video is {self._size}: use frames")
            self._video.write(canvas)
        self.frames_written += 1

    def close(self) -> None:
        if self._video is not None:
            self._video.release()
