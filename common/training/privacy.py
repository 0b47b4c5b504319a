"""Clipping and noising of one update: the part of DP-FedAvg a vehicle and the server share.

DP-FedAvg (McMahan et al., "Learning Differentially Private Recurrent Language Models", ICLR
2018) bounds each vehicle's influence on a round by scaling its whole update, all tensors taken
together, to an L2 norm of at most C, so that Gaussian noise of standard deviation z·C on the sum
hides any one vehicle.
"""

from __future__ import annotations

import secrets
from collections.abc import Mapping

import torch

State = dict[str, torch.Tensor]


def l2_norm(tensors: Mapping[str, torch.Tensor]) -> float:
    """The L2 norm of all tensors taken together as one vector (in float64, whatever their dtype)."""
    return float(torch.sqrt(sum((t.double().pow(2).sum() for t in tensors.values()), torch.zeros((), dtype=torch.float64))))


def clip_update(delta: Mapping[str, torch.Tensor], clip_norm: float) -> tuple[State, float]:
    """``Δ·min(1, C/‖Δ‖₂)`` over all tensors, and ``‖Δ‖₂`` before clipping."""
    if not clip_norm > 0:
        raise ValueError(f"clip_norm must be > 0, got {clip_norm}")
    norm = l2_norm(delta)
    scale = min(1.0, clip_norm / norm) if norm > 0 else 1.0
    return {name: t * scale if scale < 1.0 else t.clone() for name, t in delta.items()}, norm


def noise_like(tensor: torch.Tensor, stddev: float, generator: torch.Generator) -> torch.Tensor:
    """Gaussian noise N(0, stddev²) of ``tensor``'s shape, in its dtype (at least float32)."""
    dtype = torch.promote_types(tensor.dtype, torch.float32)
    return torch.randn(tensor.shape, generator=generator, dtype=dtype) * stddev


def private_update(delta: Mapping[str, torch.Tensor], clip_norm: float, noise_stddev: float) -> State:
    """A vehicle's update under DP: clipped to ``clip_norm``, plus its own share of the noise if ``noise_stddev`` > 0.

    The noise is drawn from a generator seeded by the operating system's entropy: the vehicle's
    noise must be as unknown to the server (distributed mode) as to anyone else.
    """
    clipped, _ = clip_update(delta, clip_norm)
    if noise_stddev <= 0:
        return clipped
    generator = torch.Generator().manual_seed(secrets.randbits(63))
    return {name: t + noise_like(t, noise_stddev, generator).to(t.dtype) for name, t in clipped.items()}
