"""Server optimisers: the step from the round's aggregate client delta to the next global model.

The aggregate delta Δₜ of a round (whatever rule produced it) is a pseudo-gradient: the server
takes one optimiser step along it (Reddi et al., ICLR 2021, "Adaptive Federated Optimization").
``sgd`` is ``x + η·Δ``, with server momentum FedAvgM (Hsu et al. 2019); ``adam``, ``yogi`` and
``adagrad`` are the paper's FedAdam, FedYogi and FedAdagrad, which scale each coordinate by its
own history, so η is then about the step each coordinate takes (the paper grid-searches it).

An optimiser's moments are the strategy state the server persists with every committed model
(``Strategy.state_dict``), so a restarted server continues with the same m, v.
Pure tensors in, tensors out: no transport, no store.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Mapping
from typing import Literal

import torch

from fedvru.common.config import ConfigError

State = dict[str, torch.Tensor]
ServerOptimizerName = Literal["sgd", "adam", "yogi", "adagrad"]

FIRST_MOMENT_PREFIX = "m/"
SECOND_MOMENT_PREFIX = "v/"


class ServerOptimizer(ABC):
    """Turns the global model and the round's pseudo-gradient into the next global model."""

    def __init__(self, learning_rate: float) -> None:
        if not learning_rate > 0:
            raise ValueError(f"server_learning_rate must be > 0, got {learning_rate}")
        self.learning_rate = learning_rate

    @abstractmethod
    def step(self, global_state: Mapping[str, torch.Tensor], pseudo_gradient: State) -> State:
        """The next global model, in the global model's dtypes.

        ``pseudo_gradient`` (the aggregate delta, new tensors of at least float32) is the
        optimiser's to consume: it may be updated in place or kept.
        """

    @abstractmethod
    def state_dict(self) -> State:
        """Copies of the optimiser's buffers: what must survive a restart."""

    @abstractmethod
    def load_state_dict(self, state: Mapping[str, torch.Tensor]) -> None:
        """Continue from buffers ``state_dict`` returned; another optimiser's are a ConfigError (a run's setting changed)."""


class ServerSGD(ServerOptimizer):
    """``x + η·v`` with ``v`` the pseudo-gradient, or with momentum ``v ← β·v + Δ`` (FedAvgM).

    Its state is the momentum buffer, keyed by the model's tensor names (empty without momentum).
    """

    def __init__(self, learning_rate: float, momentum: float) -> None:
        super().__init__(learning_rate)
        if not 0.0 <= momentum < 1.0:
            raise ValueError(f"server_momentum must be in [0, 1), got {momentum}")
        self.momentum = momentum
        self._velocity: State = {}

    def step(self, global_state: Mapping[str, torch.Tensor], pseudo_gradient: State) -> State:
        step = pseudo_gradient
        if self.momentum > 0.0:
            for name, mean in step.items():
                previous = self._velocity.get(name)
                self._velocity[name] = mean if previous is None else previous.mul_(self.momentum).add_(mean)
            step = {name: velocity.clone() for name, velocity in self._velocity.items()}
        return {
            name: step[name].mul_(self.learning_rate).add_(tensor).to(tensor.dtype) for name, tensor in global_state.items()
        }

    def state_dict(self) -> State:
        return {name: tensor.clone() for name, tensor in self._velocity.items()}

    def load_state_dict(self, state: Mapping[str, torch.Tensor]) -> None:
        adaptive = [name for name in state if name.startswith((FIRST_MOMENT_PREFIX, SECOND_MOMENT_PREFIX))]
        if adaptive:
            raise ConfigError(
                f"the stored strategy state holds adaptive moments ({adaptive[0]}, ...): the run was started with "
                "server_optimizer adam, yogi or adagrad, not sgd"
            )
        self._velocity = {name: tensor.clone() for name, tensor in state.items()}


class AdaptiveServerOptimizer(ServerOptimizer):
    """Reddi et al.'s FedOpt template: mₜ = β₁mₜ₋₁ + (1 − β₁)Δₜ, vₜ from the rule, xₜ₊₁ = xₜ + η·mₜ/(√vₜ + τ).

    As in the paper's Algorithm 2, m₋₁ = 0 and v₋₁ = τ², and there is no bias correction. The
    moments are kept in the pseudo-gradient's precision; their state is ``m/NAME`` and ``v/NAME``.
    """

    def __init__(self, learning_rate: float, beta1: float, beta2: float, tau: float) -> None:
        super().__init__(learning_rate)
        if not 0.0 <= beta1 < 1.0:
            raise ValueError(f"server_beta1 must be in [0, 1), got {beta1}")
        if not 0.0 <= beta2 < 1.0:
            raise ValueError(f"server_beta2 must be in [0, 1), got {beta2}")
        if not 0 < tau < math.inf:
            raise ValueError(f"server_tau must be finite and > 0, got {tau}")
        self.beta1, self.beta2, self.tau = beta1, beta2, tau
        self._first: State = {}
        self._second: State = {}

    @abstractmethod
    def _update_second_moment(self, second: torch.Tensor, squared: torch.Tensor) -> None:
        """vₜ from vₜ₋₁ (``second``, updated in place) and Δₜ² (``squared``)."""

    def step(self, global_state: Mapping[str, torch.Tensor], pseudo_gradient: State) -> State:
        new: State = {}
        for name, tensor in global_state.items():
            delta = pseudo_gradient[name]
            first = self._first.get(name)
            if first is None:
                first = self._first[name] = torch.zeros_like(delta)
                self._second[name] = torch.full_like(delta, self.tau**2)
            second = self._second[name]
            first.mul_(self.beta1).add_(delta, alpha=1.0 - self.beta1)
            self._update_second_moment(second, delta.square())
            step = first / second.sqrt().add_(self.tau)
            new[name] = step.mul_(self.learning_rate).add_(tensor).to(tensor.dtype)
        return new

    def state_dict(self) -> State:
        return {
            **{FIRST_MOMENT_PREFIX + name: tensor.clone() for name, tensor in self._first.items()},
            **{SECOND_MOMENT_PREFIX + name: tensor.clone() for name, tensor in self._second.items()},
        }

    def load_state_dict(self, state: Mapping[str, torch.Tensor]) -> None:
        first = {name.removeprefix(FIRST_MOMENT_PREFIX): t.clone() for name, t in state.items() if name.startswith(FIRST_MOMENT_PREFIX)}
        second = {
            name.removeprefix(SECOND_MOMENT_PREFIX): t.clone() for name, t in state.items() if name.startswith(SECOND_MOMENT_PREFIX)
        }
        if len(first) + len(second) != len(state) or first.keys() != second.keys():
            raise ConfigError(
                "the stored strategy state is not a pair of m/, v/ moments per tensor: the run was started with "
                "another server_optimizer (sgd keeps a momentum buffer per tensor)"
            )
        self._first, self._second = first, second


class FedAdam(AdaptiveServerOptimizer):
    """FedAdam: vₜ = β₂vₜ₋₁ + (1 − β₂)Δₜ²."""

    def _update_second_moment(self, second: torch.Tensor, squared: torch.Tensor) -> None:
        second.mul_(self.beta2).add_(squared, alpha=1.0 - self.beta2)


class FedYogi(AdaptiveServerOptimizer):
    """FedYogi: vₜ = vₜ₋₁ − (1 − β₂)Δₜ²·sign(vₜ₋₁ − Δₜ²); v grows additively, so it forgets large steps slowly."""

    def _update_second_moment(self, second: torch.Tensor, squared: torch.Tensor) -> None:
        second.addcmul_(squared, torch.sign(second - squared), value=-(1.0 - self.beta2))


class FedAdagrad(AdaptiveServerOptimizer):
    """FedAdagrad: vₜ = vₜ₋₁ + Δₜ² (β₂ unused); the step size only shrinks."""

    def _update_second_moment(self, second: torch.Tensor, squared: torch.Tensor) -> None:
        second.add_(squared)


ADAPTIVE_OPTIMIZERS: dict[str, type[AdaptiveServerOptimizer]] = {"adam": FedAdam, "yogi": FedYogi, "adagrad": FedAdagrad}


def build_server_optimizer(
    name: str, *, learning_rate: float, momentum: float, beta1: float, beta2: float, tau: float
) -> ServerOptimizer:
    """The named optimiser; ``momentum`` is sgd's (FedAvgM), ``beta1``, ``beta2`` and ``tau`` the adaptive ones'."""
    if name == "sgd":
        return ServerSGD(learning_rate, momentum)
    if name not in ADAPTIVE_OPTIMIZERS:
        raise ValueError(f"unknown server_optimizer {name!r}; choose one of sgd, {', '.join(ADAPTIVE_OPTIMIZERS)}")
    if momentum != 0.0:
        raise ValueError(f"server_momentum is sgd's (FedAvgM); {name} takes its momentum from server_beta1")
    return ADAPTIVE_OPTIMIZERS[name](learning_rate, beta1, beta2, tau)
