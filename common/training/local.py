"""Local training and evaluation, shared by the vehicle client and in-process benchmarks.

Each vehicle minimises the FedProx objective (Li et al., "Federated Optimization in Heterogeneous
Networks", MLSys 2020) ``loss + mu/2 * ||w - w_global||^2`` with Adam (or SGD, RMSprop, as the
server says), starting from the received global weights; ``mu = 0`` is plain FedAvg local
training (McMahan et al., AISTATS 2017). A time budget lets slow vehicles return partial work
instead of becoming stragglers, as FedProx allows.
"""

from __future__ import annotations

import copy
import math
import time
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import torch
from torch import Tensor, nn

from fedvru.common.training.metrics import displacement_errors
from fedvru.common.models.registry import TrajectoryBatch, TrajectoryModel, collate_windows
from fedvru.common.data.windows import SceneWindow

ClientOptimizerName = Literal["sgd", "adam", "rmsprop"]
OptimizerStatePolicy = Literal["reset", "keep"]  # a fresh local optimiser every round, or the last round's buffers
ProximalMode = Literal["coupled", "decoupled"]  # FedProx's pull through the loss gradient, or outside the optimiser
PROXIMAL_MODES: tuple[str, ...] = ("coupled", "decoupled")
CLIENT_OPTIMIZERS: dict[str, Callable[..., torch.optim.Optimizer]] = {
    "adam": torch.optim.Adam,
    "sgd": torch.optim.SGD,  # plain: no momentum, no weight decay
    "rmsprop": torch.optim.RMSprop,
}


@dataclass(frozen=True)
class LocalTrainingConfig:
    """How one vehicle trains in one round."""

    epochs: int = 1
    batch_size: int = 16  # windows per batch (agents of a window stay together)
    learning_rate: float = 1e-3
    proximal_mu: float = 0.0  # FedProx mu; 0 = FedAvg
    proximal_mode: ProximalMode = "coupled"  # how the proximal pull reaches the weights (see _fedprox_step)
    time_budget_s: float | None = None  # stop early, keep the partial work
    grad_clip_norm: float | None = 1.0
    seed: int = 0
    slowdown: float = 1.0  # simulated slower hardware: sleep (slowdown - 1) x step time after each step
    optimizer: ClientOptimizerName = "adam"
    # One rate per epoch, replacing learning_rate (empty: learning_rate throughout): how centralised
    # training follows, over its epochs, the schedule a federation follows over its rounds.
    epoch_learning_rates: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        if self.proximal_mode not in PROXIMAL_MODES:
            raise ValueError(f"proximal_mode must be one of {', '.join(PROXIMAL_MODES)}, got {self.proximal_mode!r}")
        if self.optimizer not in CLIENT_OPTIMIZERS:
            raise ValueError(f"optimizer must be one of {', '.join(CLIENT_OPTIMIZERS)}, got {self.optimizer!r}")
        if self.epoch_learning_rates and (
            len(self.epoch_learning_rates) != self.epochs or min(self.epoch_learning_rates) <= 0
        ):
            raise ValueError(
                f"epoch_learning_rates needs one rate > 0 per epoch ({self.epochs}), got {self.epoch_learning_rates}"
            )
        if self.epochs < 1 or self.batch_size < 1:
            raise ValueError(f"epochs and batch_size must be >= 1, got {self.epochs} and {self.batch_size}")
        if self.learning_rate <= 0 or self.proximal_mu < 0 or self.slowdown < 1:
            raise ValueError(
                "need learning_rate > 0, proximal_mu >= 0 and slowdown >= 1, got "
                f"{self.learning_rate}, {self.proximal_mu} and {self.slowdown}"
            )


@dataclass
class OptimizerMemory:
    """A vehicle's local optimiser buffers (Adam's moments, RMSprop's square averages) kept between rounds.

    What ``client_optimizer_state = "keep"`` keeps: held in the vehicle's memory only, never sent
    and never written to disk, so it is lost when the vehicle restarts. Buffers of another
    optimiser or of other parameter shapes are not reused: training then starts afresh.
    """

    optimizer: ClientOptimizerName | None = None
    parameter_shapes: tuple[tuple[int, ...], ...] = ()
    state: dict[str, Any] | None = None

    def restore(self, optimizer: torch.optim.Optimizer, name: ClientOptimizerName, learning_rate: float) -> None:
        """Load the kept buffers into ``optimizer`` if they are ``name``'s for its parameters, at this round's rate."""
        if self.state is None or self.optimizer != name or self.parameter_shapes != _shapes(optimizer):
            return
        optimizer.load_state_dict(copy.deepcopy(self.state))  # a copy: an undone step must leave the kept buffers as they were
        for group in optimizer.param_groups:
            group["lr"] = learning_rate  # the saved groups carry the last round's (scheduled) rate

    def keep(self, optimizer: torch.optim.Optimizer, name: ClientOptimizerName) -> None:
        self.optimizer, self.parameter_shapes, self.state = name, _shapes(optimizer), optimizer.state_dict()


def _shapes(optimizer: torch.optim.Optimizer) -> tuple[tuple[int, ...], ...]:
    return tuple(tuple(param.shape) for group in optimizer.param_groups for param in group["params"])


@dataclass(frozen=True)
class LocalTrainingResult:
    """What a vehicle reports with its update."""

    num_examples: int  # agent trajectories in the training windows (the aggregation weight)
    local_steps: int
    epochs_completed: float
    mean_loss: float  # mean task loss (without the proximal term) over the steps; NaN if no step
    duration_s: float
    budget_exhausted: bool


@dataclass(frozen=True)
class EvaluationResult:
    """Agent-weighted means over an evaluation set."""

    num_examples: int
    ade_m: float
    fde_m: float
    loss: float


def snapshot_parameters(model: nn.Module) -> dict[str, Tensor]:
    """Detached copies of the trainable parameters: the FedProx anchor ``w_global``.

    A copy is essential: aliasing the live parameters (or keeping them in the autograd graph)
    makes the proximal term identically zero or gradient-free.
    """
    return {name: param.detach().clone() for name, param in model.named_parameters() if param.requires_grad}


def proximal_term(model: nn.Module, global_params: Mapping[str, Tensor]) -> Tensor:
    """FedProx's ``sum_layers ||w - w_global||^2`` (squared L2) over the trainable parameters.

    Its gradient is ``2 (w - w_global)``: ``mu/2`` times it pulls each weight back by ``mu (w - w_global)``.
    """
    terms = []
    for name, param in model.named_parameters():
        if not param.requires_grad:
            continue
        if name not in global_params:
            raise KeyError(f"global parameters lack trainable parameter {name!r}")
        terms.append((param - global_params[name].detach()).pow(2).sum())
    return torch.stack(terms).sum()


def train_local(
    model: TrajectoryModel,
    windows: Sequence[SceneWindow],
    config: LocalTrainingConfig,
    on_epoch_end: Callable[[int], None] | None = None,
    optimizer_memory: OptimizerMemory | None = None,
) -> LocalTrainingResult:
    """Train ``model`` in place on ``windows``, starting from its current (global) weights.

    The optimiser (``config.optimizer``) starts afresh, or from the buffers ``optimizer_memory``
    kept from the vehicle's last round, which then keeps this round's (optimiser state is never
    federated). ``local_steps`` counts the optimiser steps actually run. Windows are reshuffled
    every epoch by a NumPy generator seeded with ``config.seed`` (the process RNGs are untouched).
    Before each step, training stops if the elapsed time plus the mean step time so far would exceed
    the budget; the first step, having no estimate, is undone if it overruns the budget, so a budget
    too short for one step yields ``local_steps == 0``. The budget and ``duration_s`` cover the
    training loop, not the setup: a process's first Adam construction imports ``torch._dynamo``
    (over a second), which must not eat a vehicle's first round. ``on_epoch_end(epoch)`` is called
    after each completed epoch (1-based), e.g. for checkpoint selection on validation data. With
    ``config.epoch_learning_rates`` every epoch starts by setting the optimiser to its rate.
    """
    if not windows:
        raise ValueError("train_local needs at least one training window")
    global_params = snapshot_parameters(model)
    initial_state = copy.deepcopy(model.state_dict())
    trainable = [param for param in model.parameters() if param.requires_grad]
    optimizer = _build_optimizer(config.optimizer, trainable, config.learning_rate)
    if optimizer_memory is not None:
        optimizer_memory.restore(optimizer, config.optimizer, config.learning_rate)
    started_s = time.perf_counter()
    rng = np.random.default_rng(config.seed)
    orders = (rng.permutation(len(windows)) for _ in range(config.epochs))
    batches = (chunk for order in orders for chunk in _chunks(order, config.batch_size))
    steps_per_epoch = math.ceil(len(windows) / config.batch_size)
    losses: list[float] = []
    steps_duration_s = 0.0
    budget_exhausted = False
    was_training = model.training
    model.train()
    for batch_indices in batches:
        step_estimate_s = steps_duration_s / len(losses) if losses else 0.0
        elapsed_s = time.perf_counter() - started_s
        if config.time_budget_s is not None and elapsed_s + step_estimate_s > config.time_budget_s:
            budget_exhausted = True
            break
        step_started_s = time.perf_counter()
        if config.epoch_learning_rates and len(losses) % steps_per_epoch == 0:
            for group in optimizer.param_groups:
                group["lr"] = config.epoch_learning_rates[len(losses) // steps_per_epoch]
        batch = collate_windows([windows[index] for index in batch_indices])
        losses.append(_fedprox_step(model, batch, optimizer, global_params, config))
        if config.slowdown > 1:
            time.sleep((config.slowdown - 1) * (time.perf_counter() - step_started_s))
        steps_duration_s += time.perf_counter() - step_started_s
        first_step_overran = (
            len(losses) == 1
            and config.time_budget_s is not None
            and time.perf_counter() - started_s > config.time_budget_s
        )
        if first_step_overran:
            model.load_state_dict(initial_state)
            losses.clear()
            budget_exhausted = True
            break
        if on_epoch_end is not None and len(losses) % steps_per_epoch == 0:
            on_epoch_end(len(losses) // steps_per_epoch)
    model.train(was_training)
    if optimizer_memory is not None and losses:
        optimizer_memory.keep(optimizer, config.optimizer)
    return LocalTrainingResult(
        num_examples=sum(window.num_agents for window in windows),
        local_steps=len(losses),
        epochs_completed=len(losses) / steps_per_epoch,
        mean_loss=float(np.mean(losses)) if losses else math.nan,
        duration_s=time.perf_counter() - started_s,
        budget_exhausted=budget_exhausted,
    )


def _build_optimizer(name: ClientOptimizerName, parameters: Iterable[nn.Parameter], learning_rate: float) -> torch.optim.Optimizer:
    return CLIENT_OPTIMIZERS[name](parameters, lr=learning_rate)


def _fedprox_step(
    model: TrajectoryModel,
    batch: TrajectoryBatch,
    optimizer: torch.optim.Optimizer,
    global_params: Mapping[str, Tensor],
    config: LocalTrainingConfig,
) -> float:
    """One optimiser step on the FedProx objective; returns the task loss (without the proximal term).

    ``coupled``: the term's gradient ``mu (w - w_global)`` joins the loss gradient, as in the paper,
    whose local solver is SGD. Adam and RMSprop divide each coordinate's gradient by its own running
    scale, so wherever the loss gradient is small the pull is taken at a full step whatever mu is.
    ``decoupled``: each weight is moved by ``-lr mu (w - w_global)``, the pull SGD applies, and the
    optimiser then steps on the loss gradient alone, the way AdamW decouples weight decay from Adam
    (Loshchilov & Hutter, ICLR 2019). Under SGD without clipping the two are the same step.
    """
    optimizer.zero_grad(set_to_none=True)
    task_loss = model.loss(batch)
    objective = task_loss
    coupled = config.proximal_mu > 0 and config.proximal_mode == "coupled"
    if coupled:
        objective = task_loss + config.proximal_mu / 2 * proximal_term(model, global_params)
    objective.backward()
    if config.grad_clip_norm is not None:
        nn.utils.clip_grad_norm_(model.parameters(), config.grad_clip_norm)
    if config.proximal_mu > 0 and not coupled:
        _pull_towards(model, global_params, optimizer.param_groups[0]["lr"] * config.proximal_mu)
    optimizer.step()
    return float(task_loss.detach())


def _pull_towards(model: nn.Module, global_params: Mapping[str, Tensor], fraction: float) -> None:
    """Move every trainable weight ``fraction`` of the way back to its global value."""
    with torch.no_grad():
        for name, param in model.named_parameters():
            if param.requires_grad:
                param.sub_(param - global_params[name], alpha=fraction)


def evaluate(
    model: TrajectoryModel, windows: Sequence[SceneWindow], batch_size: int = 64
) -> EvaluationResult:
    """Agent-weighted ADE, FDE (metres) and loss of ``model.predict`` over ``windows``, in order."""
    if not windows:
        raise ValueError("evaluate needs at least one window")
    ade_sum_m = fde_sum_m = loss_sum = 0.0
    num_agents = 0
    was_training = model.training
    model.eval()
    with torch.no_grad():
        for batch_indices in _chunks(np.arange(len(windows)), batch_size):
            batch = collate_windows([windows[index] for index in batch_indices])
            ade_m, fde_m = displacement_errors(model.predict(batch), batch.future_m)
            ade_sum_m += float(ade_m.sum())
            fde_sum_m += float(fde_m.sum())
            loss_sum += float(model.loss(batch)) * batch.num_agents
            num_agents += batch.num_agents
    model.train(was_training)
    if num_agents == 0:
        raise ValueError("evaluate needs windows holding at least one agent")
    return EvaluationResult(
        num_examples=num_agents,
        ade_m=ade_sum_m / num_agents,
        fde_m=fde_sum_m / num_agents,
        loss=loss_sum / num_agents,
    )


def _chunks(indices: np.ndarray, size: int) -> Iterator[np.ndarray]:
    for start in range(0, len(indices), size):
        yield indices[start : start + size]


@dataclass(frozen=True)
class LocalUpdate:
    """A vehicle's contribution to a round: the new weights or their change, and how they came about."""

    tensors: dict[str, Tensor]
    is_delta: bool
    result: LocalTrainingResult


def compute_update(
    model: TrajectoryModel,
    windows: Sequence[SceneWindow],
    config: LocalTrainingConfig,
    *,
    send_delta: bool = True,
    optimizer_memory: OptimizerMemory | None = None,
) -> LocalUpdate:
    """Train from the model's current (global) weights and return the delta (or the full weights).

    The one function behind both the gRPC client and the in-process federation, so both
    send exactly the same thing for the same inputs.
    """
    base = {name: tensor.detach().clone() for name, tensor in model.state_dict().items()}
    result = train_local(model, windows, config, optimizer_memory=optimizer_memory)
    new = {name: tensor.detach() for name, tensor in model.state_dict().items()}
    tensors = {name: new[name] - base[name] for name in new} if send_delta else new
    return LocalUpdate(tensors=tensors, is_delta=send_delta, result=result)
