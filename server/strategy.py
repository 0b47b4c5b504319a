"""Aggregation strategies: pure functions of model state, never of the transport.

A :class:`Strategy` says what clients are asked to do (``configure_fit``, ``configure_evaluate``),
supplies the streaming :class:`Aggregator` a round's updates flow into as they arrive, and turns
the aggregate into the next global model (``aggregate_fit``) and the clients' evaluations into
the round's figures (``aggregate_evaluate``). The same objects run behind the gRPC service and
in memory, so what is measured in one is what runs in the other (Flower's design).
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from typing import Any, ClassVar

import torch

from fedvru.common.training.local import ClientOptimizerName, EvaluationResult, OptimizerStatePolicy, ProximalMode
from fedvru.server.config import EncodingName, LrScheduleName
from fedvru.server.server_optimizers import ServerOptimizer, build_server_optimizer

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
    client_optimizer: ClientOptimizerName = "adam"
    client_optimizer_state: OptimizerStatePolicy = "reset"
    topk_error_feedback: bool = True  # top-k deltas only: the vehicle carries what top-k dropped into its next delta
    topk_dense_max_values: int = 0  # top-k only: floating tensors of at most this many values go RAW
    proximal_mode: ProximalMode = "coupled"  # fedprox: the pull through the loss gradient, or after each step
    dp_clip_norm: float = 0.0  # > 0 (DP on): the vehicle clips its delta to this L2 norm (fedvru.server.privacy)
    dp_noise_stddev: float = 0.0  # > 0 (distributed DP): the vehicle adds N(0, σ²) per coordinate to its clipped delta


@dataclass(frozen=True)
class LearningRateSchedule:
    """The client learning rate of each round, as a fraction of ``learning_rate``.

    ``constant`` keeps it; ``cosine`` decays it along a half cosine from the full rate in round 1
    to ``min_fraction`` of it in round ``num_rounds`` (Loshchilov & Hutter, ICLR 2017, without
    restarts); ``step`` multiplies it by ``step_gamma`` every ``step_rounds`` rounds. A vehicle
    trains each round at the rate its round config carries, so a schedule over rounds is how a
    federation anneals its clients' steps.
    """

    kind: LrScheduleName = "constant"
    num_rounds: int = 0  # the federation's; cosine needs it
    min_fraction: float = 0.1
    step_rounds: int = 10
    step_gamma: float = 0.5

    def __post_init__(self) -> None:
        if self.kind == "cosine" and self.num_rounds < 1:
            raise ValueError("lr_schedule cosine decays over num_rounds, which must then be >= 1")
        if not 0.0 < self.min_fraction <= 1.0:
            raise ValueError(f"lr_min_fraction must be in (0, 1], got {self.min_fraction}")
        if self.step_rounds < 1:
            raise ValueError(f"lr_step_rounds must be >= 1, got {self.step_rounds}")
        if not 0.0 < self.step_gamma <= 1.0:
            raise ValueError(f"lr_step_gamma must be in (0, 1], got {self.step_gamma}")

    def learning_rate(self, base_learning_rate: float, round_number: int) -> float:
        """The rate of round ``round_number`` (1-based); rounds past ``num_rounds`` stay at cosine's minimum."""
        if self.kind == "cosine":
            progress = min(1.0, (round_number - 1) / (self.num_rounds - 1)) if self.num_rounds > 1 else 0.0
            fraction = self.min_fraction + (1.0 - self.min_fraction) * (1.0 + math.cos(math.pi * progress)) / 2.0
            return base_learning_rate * fraction
        if self.kind == "step":
            return base_learning_rate * self.step_gamma ** ((round_number - 1) // self.step_rounds)
        return base_learning_rate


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
    matter beyond float rounding. ``local_steps`` is the update's count of local optimiser steps
    (``ModelUpdate.local_steps``, checked by the server before); only FedNova uses it. Each rule
    states the memory it holds.
    """

    def __init__(self, reference: Mapping[str, torch.Tensor]) -> None:
        self._names = tuple(reference)
        self.total_examples = 0
        self.num_updates = 0

    def add(self, delta: Mapping[str, torch.Tensor], num_examples: int, local_steps: int | None = None) -> None:
        if num_examples <= 0:
            raise ValueError(f"num_examples must be positive, got {num_examples}")
        if delta.keys() != set(self._names):
            raise ValueError("delta tensors do not match the model's tensors")
        self._add(delta, num_examples, local_steps)
        self.total_examples += num_examples
        self.num_updates += 1

    @abstractmethod
    def _add(self, delta: Mapping[str, torch.Tensor], num_examples: int, local_steps: int | None) -> None: ...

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

    def _add(self, delta: Mapping[str, torch.Tensor], num_examples: int, local_steps: int | None) -> None:
        for name, total in self._weighted_sum.items():
            total.add_(delta[name], alpha=float(num_examples))

    def _result(self) -> State:
        return {name: total / self.total_examples for name, total in self._weighted_sum.items()}


class NormalisedMean(Aggregator):
    """FedNova's τ_eff·Σ pᵢ·Δᵢ/τᵢ, pᵢ = nᵢ/Σn and τ_eff = Σ pᵢτᵢ (Wang et al., NeurIPS 2020).

    A client that ran τᵢ local steps moved about τᵢ times as far as one that ran one step, so
    FedAvg's mean follows the clients that ran most (stragglers that stopped early on their
    budget pull less, big shards more). Averaging the per-step directions Δᵢ/τᵢ and taking τ_eff
    steps along their mean removes that objective inconsistency. Running sums Σ nᵢ·Δᵢ/τᵢ and
    Σ nᵢ·τᵢ: one model's worth of memory. With equal τᵢ it is FedAvg's weighted mean. The
    derivation is for local SGD; with Adam or RMSprop clients the same normalisation is applied
    to steps that are not gradient steps of equal size.
    """

    def __init__(self, reference: Mapping[str, torch.Tensor]) -> None:
        super().__init__(reference)
        self._direction_sum: State = {name: torch.zeros_like(t, dtype=sum_dtype(t.dtype)) for name, t in reference.items()}
        self._weighted_steps = 0  # Σ nᵢ·τᵢ, exact

    def _add(self, delta: Mapping[str, torch.Tensor], num_examples: int, local_steps: int | None) -> None:
        if local_steps is None or local_steps <= 0:
            raise ValueError(f"FedNova needs each update's positive local_steps, got {local_steps}")
        for name, total in self._direction_sum.items():
            total.add_(delta[name], alpha=num_examples / local_steps)
        self._weighted_steps += num_examples * local_steps

    def _result(self) -> State:
        effective_steps = self._weighted_steps / self.total_examples  # τ_eff
        return {name: total * effective_steps / self.total_examples for name, total in self._direction_sum.items()}


class Strategy(ABC):
    """One federated optimisation rule: client settings, aggregation rule and server step.

    The server step is the server optimiser's (:mod:`fedvru.server.server_optimizers`) along
    the aggregate delta: ``w + η·Δ`` by default, FedAvgM with ``server_momentum``, or FedAdam,
    FedYogi, FedAdagrad; any aggregation rule composes with any optimiser. The optimiser's
    buffers are the strategy state that must survive a restart.
    """

    name: ClassVar[str]
    sends_proximal_mu: ClassVar[bool] = False  # FedProx's μ reaches clients; the other rules send 0

    def __init__(
        self,
        settings: ClientFitSettings,
        server_learning_rate: float = 1.0,
        server_momentum: float = 0.0,
        eval_every: int = 1,
        *,
        server_optimizer: str = "sgd",
        server_beta1: float = 0.9,
        server_beta2: float = 0.99,
        server_tau: float = 1e-3,
        lr_schedule: LearningRateSchedule = LearningRateSchedule(),
    ) -> None:
        self._settings = settings
        self.server_learning_rate = server_learning_rate
        self.server_momentum = server_momentum
        self.eval_every = eval_every
        self.lr_schedule = lr_schedule
        self.server_optimizer: ServerOptimizer = build_server_optimizer(
            server_optimizer,
            learning_rate=server_learning_rate,
            momentum=server_momentum,
            beta1=server_beta1,
            beta2=server_beta2,
            tau=server_tau,
        )

    def configure_fit(self, round_number: int) -> ClientFitSettings:
        """What the clients of this round's fit tasks are told to do: the settings at this round's learning rate."""
        return replace(
            self._settings,
            learning_rate=self.lr_schedule.learning_rate(self._settings.learning_rate, round_number),
            proximal_mu=self._settings.proximal_mu if self.sends_proximal_mu else 0.0,
        )

    @abstractmethod
    def aggregator(self, reference: Mapping[str, torch.Tensor]) -> Aggregator:
        """A fresh aggregator for one round's deltas against the model ``reference``."""

    def aggregate_fit(self, global_state: Mapping[str, torch.Tensor], aggregator: Aggregator) -> State:
        """The next global model: one server optimiser step along the round's aggregate delta."""
        return self.server_optimizer.step(global_state, aggregator.result())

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
        """The server optimiser's buffers, persisted with every committed model."""
        return self.server_optimizer.state_dict()

    def load_state_dict(self, state: Mapping[str, torch.Tensor]) -> None:
        self.server_optimizer.load_state_dict(state)


class FedAvg(Strategy):
    """Federated averaging (McMahan et al., AISTATS 2017): the example-weighted mean delta."""

    name = "fedavg"

    def aggregator(self, reference: Mapping[str, torch.Tensor]) -> Aggregator:
        return WeightedMean(reference)


class FedProx(FedAvg):
    """FedProx (Li et al., MLSys 2020): FedAvg aggregation, clients add μ/2·‖w − w_global‖².

    The server's only part is to send μ with the round settings; tolerance of partial work is
    the client's (it sends what it finished within its time budget).
    """

    name = "fedprox"
    sends_proximal_mu = True


class FedNova(FedAvg):
    """FedNova (Wang et al., NeurIPS 2020): FedAvg's client settings, the step-normalised mean of :class:`NormalisedMean`.

    The server refuses an update whose ``local_steps`` is not positive or exceeds what the
    round's settings allow (``fedvru.server.validation.check_local_steps``).
    """

    name = "fednova"

    def aggregator(self, reference: Mapping[str, torch.Tensor]) -> Aggregator:
        return NormalisedMean(reference)


STRATEGIES: dict[str, type[Strategy]] = {rule.name: rule for rule in (FedAvg, FedProx, FedNova)}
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
    server_optimizer: str = "sgd",
    server_beta1: float = 0.9,
    server_beta2: float = 0.99,
    server_tau: float = 1e-3,
    lr_schedule: LearningRateSchedule = LearningRateSchedule(),
) -> Strategy:
    """The named rule with the named server optimiser; the keyword settings are as ServerConfig documents them."""
    from fedvru.server.robust import ROBUST_RULES, RobustSettings  # imported here: robust.py imports this module

    common: dict[str, Any] = dict(
        server_optimizer=server_optimizer, server_beta1=server_beta1, server_beta2=server_beta2, server_tau=server_tau,
        lr_schedule=lr_schedule,
    )
    if name in ROBUST_RULES:
        robust = RobustSettings(trim_fraction, krum_byzantine, krum_select)
        return ROBUST_RULES[name](settings, server_learning_rate, server_momentum, eval_every, robust=robust, **common)
    if name not in STRATEGIES:
        raise ValueError(f"unknown strategy {name!r}; choose one of {', '.join([*STRATEGIES, *ROBUST_RULES])}")
    return STRATEGIES[name](settings, server_learning_rate, server_momentum, eval_every, **common)
