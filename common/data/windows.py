"""Trajectory windows: the sample format every forecaster and data source shares.

A window is ``OBS_LEN + PRED_LEN`` consecutive steps at ``FRAME_RATE_HZ`` of one scene, holding
every agent present at all of them (the Social GAN protocol for ETH/UCY). Agents of one window
are each other's neighbours.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

OBS_LEN = 8
PRED_LEN = 12
SEQ_LEN = OBS_LEN + PRED_LEN
FRAME_RATE_HZ = 2.5


@dataclass(frozen=True)
class SceneWindow:
    """All agents fully present in one ``SEQ_LEN``-step window of a scene."""

    scene: str
    start_frame: float
    agent_ids: np.ndarray  # (A,) int64
    positions_m: np.ndarray  # (A, SEQ_LEN, 2) float32, world metres
    agent_labels: tuple[str, ...] | None = None  # (A,) class of each agent, when the source has one

    @property
    def num_agents(self) -> int:
        return int(self.agent_ids.shape[0])
