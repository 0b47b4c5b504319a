"""Federated training without a network, on the same code path as the gRPC service.

Clients are sampled with ``sample_clients``, train with ``compute_update`` (the vehicle client's
function), their updates go through the same codec encoding and decoding as on the wire, and
the same strategy object aggregates them. Only the transport and the durability are missing,
which is what benchmarks of accuracy want.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import torch

from fedvru.common.codec import ENCODING_BY_NAME, decode_state, encode_state
from fedvru.common.models import TrajectoryModel, build_model
from fedvru.common.training import LocalTrainingConfig, compute_update, evaluate
from fedvru.common.windows import SceneWindow
from fedvru.server.selection import sample_clients
from fedvru.server.strategy import Strategy


@dataclass(frozen=True)
class SimulatedClient:
    """One participant's local data (it never leaves the participant on the real path)."""

    name: str
    train_windows: Sequence[SceneWindow]
    test_windows: Sequence[SceneWindow]


@dataclass(frozen=True)
class InProcessPlan:
    rounds: int
    fraction_fit: float = 1.0
    min_fit_clients: int = 1
    eval_every: int = 1
    seed: int = 0
    # Return the global model of the round with the lowest federated-evaluation ADE rather than
    # the last one: model selection on the clients' held-out data, as a server can do.
    select_best: bool = False


def _weighted_evaluation(model: TrajectoryModel, clients: Sequence[SimulatedClient]) -> dict[str, float]:
    results = [evaluate(model, client.test_windows) for client in clients if client.test_windows]
    examples = sum(r.num_examples for r in results)
    return {
        "ade": sum(r.ade_m * r.num_examples for r in results) / examples,
        "fde": sum(r.fde_m * r.num_examples for r in results) / examples,
    }


def run_inprocess_federation(
    model_name: str,
    model_hparams: Mapping[str, object],
    clients: Sequence[SimulatedClient],
    strategy: Strategy,
    plan: InProcessPlan,
    on_round: Callable[[dict[str, object]], None] | None = None,
) -> tuple[TrajectoryModel, list[dict[str, object]]]:
    """Run ``plan.rounds`` rounds; return the final (or, with ``plan.select_best``, the best-evaluated)
    global model and one history entry per round."""
    if not clients:
        raise ValueError("a federation needs at least one client")
    if plan.select_best and not plan.eval_every:
        raise ValueError("select_best needs federated evaluation (eval_every >= 1)")
    torch.manual_seed(plan.seed)
    hparams = json.loads(json.dumps(dict(model_hparams)))  # exactly what the network would carry
    global_model = build_model(model_name, hparams)
    global_state = {name: tensor.detach().clone() for name, tensor in global_model.state_dict().items()}
    by_name = {client.name: client for client in clients}
    history: list[dict[str, object]] = []
    states_by_round: dict[int, dict[str, torch.Tensor]] = {}
    for round_number in range(1, plan.rounds + 1):
        selection = sample_clients(
            list(by_name),
            fraction=plan.fraction_fit,
            minimum=plan.min_fit_clients,
            over_selection=1.0,
            seed=plan.seed,
            round_number=round_number,
            attempt=1,
            phase="fit",
        )
        settings = strategy.configure_fit(round_number)
        accumulator = strategy.aggregator(global_state)
        loss_sum = 0.0
        for index, name in enumerate(selection.client_ids):
            local_model = build_model(model_name, hparams)
            local_model.load_state_dict(global_state)
            local = compute_update(
                local_model,
                by_name[name].train_windows,
                LocalTrainingConfig(
                    epochs=settings.local_epochs,
                    batch_size=settings.batch_size,
                    learning_rate=settings.learning_rate,
                    proximal_mu=settings.proximal_mu,
                    seed=plan.seed * 100_003 + round_number * 1_000 + index,
                ),
                send_delta=True,
            )
            wire = encode_state(local.tensors, ENCODING_BY_NAME[settings.update_encoding], topk_fraction=settings.topk_fraction)
            accumulator.add(decode_state(wire), local.result.num_examples)
            loss_sum += local.result.mean_loss * local.result.num_examples
        global_state = strategy.aggregate_fit(global_state, accumulator)
        global_model.load_state_dict(global_state)
        entry: dict[str, object] = {
            "round": round_number,
            "selected": len(selection.client_ids),
            "num_examples": accumulator.total_examples,
            "train_loss": loss_sum / accumulator.total_examples,
            "ade": None,
            "fde": None,
        }
        if plan.eval_every and round_number % plan.eval_every == 0:
            entry.update(_weighted_evaluation(global_model, clients))
            if plan.select_best:
                states_by_round[round_number] = global_state
        history.append(entry)
        if on_round is not None:
            on_round(entry)
    if plan.select_best:
        global_model.load_state_dict(states_by_round[best_round(history)])
    return global_model, history


def best_round(history: Sequence[Mapping[str, object]]) -> int:
    """The evaluated round with the lowest federated ADE (the earliest on a tie)."""
    evaluated = [entry for entry in history if entry.get("ade") is not None]
    if not evaluated:
        raise ValueError("no round of this history was evaluated")
    return int(min(evaluated, key=lambda entry: float(entry["ade"]))["round"])  # type: ignore[arg-type,call-overload]

