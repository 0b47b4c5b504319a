"""Aggregation strategies: pure functions of model state, never of the transport.

The same strategy objects run behind the gRPC service and in process (benchmarks), so what is
measured in one is what runs in the other.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import torch

from fedvru.server.config import EncodingName

State = dict[str, torch.Tensor]


@dataclass(frozen=True)
class ClientFitSettings:
    """What a client is told to do in one fit task."""

    proximal_mu: float
    local_epochs: int
    batch_size: int
    learning_rate: float
    update_encoding: EncodingName
    topk_fraction: float
    update_kind: str  # "delta" or "full"


class DeltaAccumulator:
    """Running sums Σ nᵢ·Δᵢ and Σ nᵢ, so memory stays O(model) whatever the number of clients.

    Sums and mean have the model's precision, at least float32: adding a float32 delta into a
    float64 sum costs four times a float32 add and was the largest part of the server's
    per-update work, while the rounding it avoids, about n·2⁻²⁴ relative after n updates, is far
    below the noise between clients' deltas.
    """

    def __init__(self, reference: Mapping[str, torch.Tensor]) -> None:
        self._weighted_sum: State = {
            name: torch.zeros_like(t, dtype=torch.promote_types(t.dtype, torch.float32)) for name, t in reference.items()
        }
        self.total_examples = 0
        self.num_updates = 0

    def add(self, delta: Mapping[str, torch.Tensor], num_examples: int) -> None:
        if num_examples <= 0:
            raise ValueError(f"num_examples must be positive, got {num_examples}")
        if delta.keys() != self._weighted_sum.keys():
            raise ValueError("delta tensors do not match the model's tensors")
        for name, total in self._weighted_sum.items():
            total.add_(delta[name], alpha=float(num_examples))
        self.total_examples += num_examples
        self.num_updates += 1

    def weighted_mean(self) -> State:
        """Σ nᵢ·Δᵢ / Σ nᵢ, as new tensors."""
        if self.total_examples == 0:
            raise ValueError("no update was accumulated")
        return {name: total / self.total_examples for name, total in self._weighted_sum.items()}


class FedAvg:
    """Federated averaging (McMahan et al., AISTATS 2017) of client deltas.

    The new global model is ``w + η·v`` with ``v`` the ``num_examples``-weighted mean delta, or
    with server momentum ``v ← β·v + mean`` (FedAvgM, Hsu et al. 2019); η is the server
    learning rate. The momentum buffer is the strategy state that must survive a restart.
    """

    name = "fedavg"

    def __init__(self, settings: ClientFitSettings, server_learning_rate: float = 1.0, server_momentum: float = 0.0) -> None:
        self._settings = settings
        self.server_learning_rate = server_learning_rate
        self.server_momentum = server_momentum
        self._momentum: State = {}

    def fit_settings(self) -> ClientFitSettings:
        return ClientFitSettings(**{**self._settings.__dict__, "proximal_mu": 0.0})

    def aggregate(self, global_state: Mapping[str, torch.Tensor], accumulator: DeltaAccumulator) -> State:
        """The next global model from the current one and the round's accumulated deltas."""
        step = accumulator.weighted_mean()  # new tensors, updated in place below
        if self.server_momentum > 0.0:
            for name, mean in step.items():
                previous = self._momentum.get(name)
                self._momentum[name] = mean if previous is None else previous.mul_(self.server_momentum).add_(mean)
            step = {name: momentum.clone() for name, momentum in self._momentum.items()}
        return {
            name: step[name].mul_(self.server_learning_rate).add_(tensor).to(tensor.dtype)
            for name, tensor in global_state.items()
        }

    def state_dict(self) -> State:
        return {name: tensor.clone() for name, tensor in self._momentum.items()}

    def load_state_dict(self, state: Mapping[str, torch.Tensor]) -> None:
        self._momentum = {name: tensor.clone() for name, tensor in state.items()}


class FedProx(FedAvg):
    """FedProx (Li et al., MLSys 2020): FedAvg aggregation, clients add μ/2·‖w − w_global‖².

    The server's only part is to send μ with the round settings; tolerance of partial work is
    the client's (it sends what it finished within its time budget).
    """

    name = "fedprox"

    def fit_settings(self) -> ClientFitSettings:
        return self._settings


def build_strategy(
    name: str, settings: ClientFitSettings, server_learning_rate: float = 1.0, server_momentum: float = 0.0
) -> FedAvg:
    strategies: dict[str, type[FedAvg]] = {FedAvg.name: FedAvg, FedProx.name: FedProx}
    if name not in strategies:
        raise ValueError(f"unknown strategy {name!r}; choose one of {', '.join(strategies)}")
    return strategies[name](settings, server_learning_rate, server_momentum)
