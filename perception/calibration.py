"""How a camera's pixels become trajectory positions: a homography to metres, or pixels as they are."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from fedvru.perception.trajectories import read_homography

Units = Literal["m", "px"]


@dataclass(frozen=True)
class Calibration:
    """How a camera's pixels become trajectory positions; the units travel with the matrix because
    the ETH/UCY layout has no place to state them."""

    world_from_image: np.ndarray  # 3×3 image→world homography
    units: Units


PIXELS = Calibration(np.eye(3), "px")  # no calibration: trajectories stay in image pixels


def load_calibration(homography_path: Path | None, metres_per_pixel: float | None) -> Calibration:
    """The calibration a homography file or a metres-per-pixel scale gives.

    A scale alone suits a top-down camera: it maps pixels to metres with y negated (image y points
    down), as ``fedvru.common.data.sdd`` does, so the world frame is right-handed. Without either,
    positions stay in pixels.
    """
    if homography_path is not None and metres_per_pixel is not None:
        raise ValueError("give a homography or a metres-per-pixel scale, not both")
    if homography_path is not None:
        return Calibration(read_homography(homography_path), "m")
    if metres_per_pixel is not None:
        if not (np.isfinite(metres_per_pixel) and metres_per_pixel > 0):
            raise ValueError(f"metres_per_pixel must be positive and finite, got {metres_per_pixel}")
        return Calibration(np.diag([metres_per_pixel, -metres_per_pixel, 1.0]), "m")
    return PIXELS
