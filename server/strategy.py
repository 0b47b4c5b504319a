"""Aggregation strategies: pure functions of model state, never of the transport.

A :class:`Strategy` says what clients are asked to do (``configure_fit``, ``configure_evaluate``),
supplies the streaming :class:`Aggregator` a round's updates flow into as they arrive, and turns
the aggregate into the next global model (``aggregate_fit``) and the clients' evaluations into
the round's figures (``aggregate_evaluate``). The same objects run behind the gRPC service and
in memory, so what is measured in one is what runs in the other (Flower's design).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import ClassVar

import torch

from fedvru.common.training import EvaluationResult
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


@dataclass(frozen=True)
class EvaluationSummary:
    ade_m: float | None
    fde_m: float | None
    evaluated: int


def sum_dtype(dtype: torch.dtype) -> torch.dtype:
    """The precision an aggregate is computed in: the model's, at least float32.

    Adding a float32 delta into a float64 sum costs four times a float32 add and was the largest
    part of the server's per-update work, while the rounding it avoids, about n·2⁻²⁴ relative
    after n updates, is far below the noise between clients' deltas.
    """
    return torch.promote_types(dtype, torch.float32)


class AggregationError(ValueError):
    """A round's updates cannot be aggregated by the rule (e.g. too few for Krum); the attempt fails."""


class Aggregator(ABC):
    """Streams one round's client deltas into the round's aggregate delta.

    ``add`` is called once per accepted update as it arrives (and again for each journaled
    update when a restarted server replays its open round), so the order of arrival must not
    matter beyond float rounding. Each rule states the memory it holds.
    """

    def __init__(self, reference: Mapping[str, torch.Tensor]) -> None:
        self._names = tuple(reference)
        self.total_examples = 0
        self.num_updates = 0

    def add(self, delta: Mapping[str, torch.Tensor], num_examples: int) -> None:
        if num_examples <= 0:
            raise ValueError(f"num_examples must be positive, got {num_examples}")
        if delta.keys() != set(self._names):
            raise ValueError("delta tensors do not match the model's tensors")
        self._add(delta, num_examples)
        self.total_examples += num_examples
        self.num_updates += 1

    @abstractmethod
    def _add(self, delta: Mapping[str, torch.Tensor], num_examples: int) -> None: ...

    def result(self) -> State:
        """The round's aggregate delta, as new tensors."""
        if self.num_updates == 0:
            raise ValueError("no update was accumulated")
        return self._result()

    @abstractmethod
    def _result(self) -> State: ...


class WeightedMean(Aggregator):
    """Σ nᵢ·Δᵢ / Σ nᵢ from running sums: one model's worth of memory, whatever the number of clients."""

    def __init__(self, reference: Mapping[str, torch.Tensor]) -> None:
        super().__init__(reference)
        self._weighted_sum: State = {name: torch.zeros_like(t, dtype=sum_dtype(t.dtype)) for name, t in reference.items()}

    def _add(self, delta: Mapping[str, torch.Tensor], num_examples: int) -> None:
        for name, total in self._weighted_sum.items():
            total.add_(delta[name], alpha=float(num_examples))

    def _result(self) -> State:
        return {name: total / self.total_examples for name, total in self._weighted_sum.items()}


class Strategy(ABC):
    """One federated optimisation rule: client settings, aggregation rule and server step.

    The server step is ``w + η·v`` with ``v`` the aggregate delta, or with server momentum
    ``v ← β·v + aggregate`` (FedAvgM, Hsu et al. 2019); η is the server learning rate. The
    momentum buffer is the strategy state that must survive a restart.
    """

    name: ClassVar[str]

    def __init__(
        self,
        settings: ClientFitSettings,
        server_learning_rate: float = 1.0,
        server_momentum: float = 0.0,
        eval_every: int = 1,
    ) -> None:
        self._settings = settings
        self.server_learning_rate = server_learning_rate
        self.server_momentum = server_momentum
        self.eval_every = eval_every
        self._momentum: State = {}

    def configure_fit(self, round_number: int) -> ClientFitSettings:
        """What the clients of this round's fit tasks are told to do."""
        return self._settings

    @abstractmethod
    def aggregator(self, reference: Mapping[str, torch.Tensor]) -> Aggregator:
        """A fresh aggregator for one round's deltas against the model ``reference``."""

    def aggregate_fit(self, global_state: Mapping[str, torch.Tensor], aggregator: Aggregator) -> State:
        """The next global model from the current one and the round's aggregated deltas."""
        step = aggregator.result()  # new tensors, updated in place below
        if self.server_momentum > 0.0:
            for name, mean in step.items():
                previous = self._momentum.get(name)
                self._momentum[name] = mean if previous is None else previous.mul_(self.server_momentum).add_(mean)
            step = {name: momentum.clone() for name, momentum in self._momentum.items()}
        return {
            name: step[name].mul_(self.server_learning_rate).add_(tensor).to(tensor.dtype)
            for name, tensor in global_state.items()
        }

    def configure_evaluate(self, round_number: int) -> bool:
        """Whether the model committed in this round is evaluated by clients."""
        return self.eval_every > 0 and round_number % self.eval_every == 0

    def aggregate_evaluate(self, results: Sequence[EvaluationResult]) -> EvaluationSummary:
        """ADE / FDE averaged over clients, weighted by their test examples."""
        examples = sum(r.num_examples for r in results)
        if not examples:
            return EvaluationSummary(None, None, 0)
        ade = sum(r.ade_m * r.num_examples for r in results) / examples
        fde = sum(r.fde_m * r.num_examples for r in results) / examples
        return EvaluationSummary(ade, fde, len(results))

    def state_dict(self) -> State:
        return {name: tensor.clone() for name, tensor in self._momentum.items()}

    def load_state_dict(self, state: Mapping[str, torch.Tensor]) -> None:
        self._momentum = {name: tensor.clone() for name, tensor in state.items()}


class FedAvg(Strategy):
    """Federated averaging (McMahan et al., AISTATS 2017): the example-weighted mean delta."""

    name = "fedavg"

    def configure_fit(self, round_number: int) -> ClientFitSettings:
        return ClientFitSettings(**{**self._settings.__dict__, "proximal_mu": 0.0})

    def aggregator(self, reference: Mapping[str, torch.Tensor]) -> Aggregator:
        return WeightedMean(reference)


class FedProx(FedAvg):
    """FedProx (Li et al., MLSys 2020): FedAvg aggregation, clients add μ/2·‖w − w_global‖².

    The server's only part is to send μ with the round settings; tolerance of partial work is
    the client's (it sends what it finished within its time budget).
    """

    name = "fedprox"

    def configure_fit(self, round_number: int) -> ClientFitSettings:
        return self._settings


STRATEGIES: dict[str, type[Strategy]] = {FedAvg.name: FedAvg, FedProx.name: FedProx}
"""The weighted-mean rules; the robust ones are ``fedvru.server.robust.ROBUST_RULES`` (that module builds on this one)."""


def build_strategy(
    name: str,
    settings: ClientFitSettings,
    server_learning_rate: float = 1.0,
    server_momentum: float = 0.0,
    eval_every: int = 1,
    *,
    trim_fraction: float = 0.1,
    krum_byzantine: int = 1,
    krum_select: int = 1,
) -> Strategy:
    """The named rule; the keyword settings are those of the robust rules, as ServerConfig documents them."""
    from fedvru.server.robust import ROBUST_RULES, RobustSettings  # imported here: robust.py imports this module

    if name in ROBUST_RULES:
        robust = RobustSettings(trim_fraction, krum_byzantine, krum_select)
        return ROBUST_RULES[name](settings, server_learning_rate, server_momentum, eval_every, robust=robust)
    if name not in STRATEGIES:
        raise ValueError(f"unknown strategy {name!r}; choose one of {', '.join([*STRATEGIES, *ROBUST_RULES])}")
    return STRATEGIES[name](settings, server_learning_rate, server_momentum, eval_every)
