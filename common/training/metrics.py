"""Trajectory forecasting metrics: ADE and FDE, standard since Social LSTM (Alahi et al., CVPR 2016)."""

from __future__ import annotations

from torch import Tensor


def displacement_errors(predicted: Tensor, true: Tensor) -> tuple[Tensor, Tensor]:
    """Per-agent average and final displacement error in metres.

    ``predicted`` and ``true`` are ``(A, T, 2)`` positions in metres; returns ``(ade_m, fde_m)``, each
    ``(A,)``: the Euclidean error averaged over all ``T`` steps, and at the last step.
    """
    if predicted.shape != true.shape or predicted.dim() != 3 or predicted.shape[-1] != 2:
        raise ValueError(
            f"expected predicted and true of equal shape (A, T, 2), got predicted {tuple(predicted.shape)} "
            f"and true {tuple(true.shape)}"
        )
    step_errors_m = (predicted - true).norm(dim=-1)
    return step_errors_m.mean(dim=-1), step_errors_m[:, -1]
