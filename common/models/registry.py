"""Trajectory forecasters and the registry the federation uses to build them by name.

The server names an architecture and sends its hyper-parameters as JSON; every vehicle rebuilds the
identical module with :func:`build_model`, so models take only keyword arguments with JSON-plain
defaults, and the registry validates names and values against the constructor's signature.
"""

from __future__ import annotations

import inspect
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, TypeVar

import numpy as np
import torch
from torch import Tensor, nn

from fedvru.common.data.windows import OBS_LEN, PRED_LEN, SEQ_LEN, SceneWindow


@dataclass(frozen=True)
class TrajectoryBatch:
    """The agents of several windows stacked along one axis.

    ``window_index`` records each agent's window so that social models can pool over neighbours
    (agents of the same window) without padding.
    """

    observed_m: Tensor  # (A, OBS_LEN, 2) float32
    future_m: Tensor  # (A, PRED_LEN, 2) float32
    window_index: Tensor  # (A,) int64

    @property
    def num_agents(self) -> int:
        return int(self.observed_m.shape[0])


def collate_windows(windows: Sequence[SceneWindow]) -> TrajectoryBatch:
    """Stack the agents of ``windows`` into one batch, keeping each window's agents together."""
    if not windows:
        raise ValueError("cannot collate an empty sequence of windows")
    for window in windows:
        if window.positions_m.ndim != 3 or window.positions_m.shape[1:] != (SEQ_LEN, 2):
            raise ValueError(
                f"window {window.scene}@{window.start_frame} has positions of shape "
                f"{window.positions_m.shape}, expected (A, {SEQ_LEN}, 2)"
            )
    positions_m = torch.from_numpy(
        np.concatenate([window.positions_m for window in windows]).astype(np.float32, copy=False)
    )
    counts = [window.num_agents for window in windows]
    window_index = torch.from_numpy(np.repeat(np.arange(len(windows), dtype=np.int64), counts))
    return TrajectoryBatch(
        observed_m=positions_m[:, :OBS_LEN].contiguous(),
        future_m=positions_m[:, OBS_LEN:].contiguous(),
        window_index=window_index,
    )


class TrajectoryModel(nn.Module):
    """Base of all forecasters: ``forward`` maps a batch to ``(A, PRED_LEN, 2)`` absolute positions.

    Deterministic models only implement ``forward``; generative ones (e.g. Social GAN's variety loss)
    override ``loss`` and make ``predict`` return their deterministic or best-of estimate.
    """

    def forward(self, batch: TrajectoryBatch) -> Tensor:  # pragma: no cover - abstract
        raise NotImplementedError

    def loss(self, batch: TrajectoryBatch) -> Tensor:
        """Scalar training loss: MSE of predicted positions in m², which directly targets ADE."""
        return nn.functional.mse_loss(self(batch), batch.future_m)

    def predict(self, batch: TrajectoryBatch) -> Tensor:
        """Deterministic ``(A, PRED_LEN, 2)`` forecast in absolute metres, in eval mode without grad."""
        was_training = self.training
        self.eval()
        try:
            with torch.no_grad():
                return self(batch)
        finally:
            self.train(was_training)

    def sample(self, batch: TrajectoryBatch, num_samples: int, generator: torch.Generator | None = None) -> Tensor:
        """``(num_samples, A, PRED_LEN, 2)`` forecasts for best-of-K evaluation, drawn with ``generator``.

        A deterministic forecaster repeats :meth:`predict`; probabilistic ones override this.
        """
        return self.predict(batch).expand(num_samples, -1, -1, -1)


ModelT = TypeVar("ModelT", bound=type[TrajectoryModel])

_REGISTRY: dict[str, type[TrajectoryModel]] = {}
_JSON_SCALARS = (bool, int, float, str)


def register_model(name: str) -> Callable[[ModelT], ModelT]:
    """Class decorator adding a :class:`TrajectoryModel` to the registry under ``name``.

    Every constructor parameter must be keyword-only with a JSON scalar default, so that the
    hyper-parameters sent as JSON fully determine the architecture.
    """

    def decorator(cls: ModelT) -> ModelT:
        if name in _REGISTRY:
            raise ValueError(f"model name {name!r} is already registered to {_REGISTRY[name].__qualname__}")
        if not issubclass(cls, TrajectoryModel):
            raise TypeError(f"{cls.__qualname__} must subclass TrajectoryModel to be registered")
        for parameter in _hparam_parameters(cls).values():
            if parameter.kind is not inspect.Parameter.KEYWORD_ONLY or not isinstance(
                parameter.default, _JSON_SCALARS
            ):
                raise TypeError(
                    f"{cls.__qualname__}.__init__ parameter {parameter.name!r} must be keyword-only "
                    "with a bool/int/float/str default"
                )
        _REGISTRY[name] = cls
        return cls

    return decorator


def model_names() -> list[str]:
    """Registered architecture names, sorted."""
    return sorted(_REGISTRY)


def build_model(name: str, hparams: Mapping[str, Any] | None = None) -> TrajectoryModel:
    """Build the registered model ``name``; unspecified hyper-parameters take their defaults.

    Values must have the type of the default (an int is accepted for a float), so that a JSON
    round trip cannot silently change the architecture.
    """
    if name not in _REGISTRY:
        raise ValueError(f"unknown model {name!r}; known models: {', '.join(model_names())}")
    cls = _REGISTRY[name]
    parameters = _hparam_parameters(cls)
    kwargs: dict[str, Any] = {}
    for key, value in (hparams or {}).items():
        if key not in parameters:
            raise ValueError(
                f"unknown hyper-parameter {key!r} for model {name!r}; known: {', '.join(sorted(parameters))}"
            )
        kwargs[key] = _checked_hparam(name, key, value, parameters[key].default)
    return cls(**kwargs)


def _hparam_parameters(cls: type[TrajectoryModel]) -> dict[str, inspect.Parameter]:
    parameters = inspect.signature(cls.__init__).parameters
    return {key: parameter for key, parameter in parameters.items() if key != "self"}


def _checked_hparam(model: str, key: str, value: Any, default: bool | int | float | str) -> Any:
    expected = type(default)
    if expected is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if type(value) is not expected:
        raise ValueError(
            f"hyper-parameter {key!r} of model {model!r} must be {expected.__name__}, "
            f"got {type(value).__name__} {value!r}"
        )
    return value


def _displacements_m(observed_m: Tensor) -> Tensor:
    """Per-step displacements of ``(A, T, 2)`` tracks, the first zero: models never see absolute positions."""
    return torch.cat([torch.zeros_like(observed_m[:, :1]), observed_m.diff(dim=1)], dim=1)


@register_model("lstm-ed")
class LstmEncoderDecoder(TrajectoryModel):
    """LSTM encoder–decoder on displacements (the vanilla-LSTM baseline of Alahi et al., CVPR 2016).

    The encoder reads the embedded observed displacements; the decoder, started from the encoder's
    state, rolls out ``PRED_LEN`` displacements feeding each prediction back as its next input.
    Working in relative coordinates makes the model invariant to where in the world the scene is.
    """

    def __init__(self, *, embedding_dim: int = 32, hidden_dim: int = 64) -> None:
        super().__init__()
        self.embedding = nn.Sequential(nn.Linear(2, embedding_dim), nn.ReLU())
        self.encoder = nn.LSTM(embedding_dim, hidden_dim, batch_first=True)
        self.decoder = nn.LSTMCell(embedding_dim, hidden_dim)
        self.head = nn.Linear(hidden_dim, 2)

    def forward(self, batch: TrajectoryBatch) -> Tensor:
        observed_displacements_m = _displacements_m(batch.observed_m)
        _, (hidden, cell) = self.encoder(self.embedding(observed_displacements_m))
        state = (hidden[0], cell[0])
        displacement_m = observed_displacements_m[:, -1]
        predicted_displacements_m = []
        for _ in range(PRED_LEN):
            state = self.decoder(self.embedding(displacement_m), state)
            displacement_m = self.head(state[0])
            predicted_displacements_m.append(displacement_m)
        last_observed_m = batch.observed_m[:, -1:]
        return last_observed_m + torch.stack(predicted_displacements_m, dim=1).cumsum(dim=1)


# Registers the Social-LSTM family and the constant-velocity baseline; last, because that module
# builds on the names above.
from fedvru.common.models import social_lstm as _social_lstm  # noqa: E402,F401
