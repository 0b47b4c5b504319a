"""What a vehicle may send: checks of model updates against the model, before anything is decoded.

A fleet server faces vehicles it does not control, so nothing in a message is trusted for an
allocation or a loop bound: an update's size, its tensors' names, dtypes, shapes and data
lengths are checked against the global model first, and the values only then decoded, in the
model's own dtype, so that "finite" means finite in the precision they are summed in.

Undeclared content is refused, not dropped. An update is journaled as the bytes it arrived in;
refusing keeps those bytes exactly what the server understood, and tells the vehicle its extra
data was not taken instead of letting it believe it was. The protocol grows by version
(``fedvru.v1`` → ``fedvru.v2``, served side by side), never by fields a v1 server would have to
store without understanding them.

Pure functions of messages and tensors: no transport, no locks, no store.
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterable, Mapping

import torch
from google.protobuf import unknown_fields
from google.protobuf.message import DecodeError, Message

from fedvru.common.codec import CodecError, all_finite, decode_concatenated, dtype_proto
from fedvru.proto import tensor_pb2
from fedvru.server.errors import ErrorKind, RequestRejected

CLIENT_ID_PATTERN = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,63}")
# What a vehicle's `domain` may look like: it reaches the store and the log.
DOMAIN_PATTERN = re.compile(r"[A-Za-z0-9._-]{0,64}")
# The scalar metrics a fedvru.v1 update may carry; values must be finite.
DECLARED_METRICS = frozenset({"train_loss", "epochs_completed", "train_duration_s", "budget_exhausted"})
# Evaluation results beyond this are not displacements of anything a vehicle can see.
MAX_DISPLACEMENT_M = 1e6
# Room for an update's scalar fields, task id and declared metrics on top of its tensors.
_UPDATE_FIELDS_BYTES = 4096
# Per tensor: tags and length prefixes of its fields, dtype, encoding, int8 scale / zero point.
_TENSOR_FIELDS_BYTES = 64
_VARINT_MAX_BYTES = 10
_TOPK_VALUE_BYTES = 4  # float32


def _refuse(reason: str, message: str) -> RequestRejected:
    return RequestRejected(ErrorKind.INVALID_ARGUMENT, reason, message)


def _varint_bytes(value: int) -> int:
    return max(1, (value.bit_length() + 6) // 7)


def update_size_bound(reference: Mapping[str, torch.Tensor]) -> int:
    """The most bytes any valid serialized update of this model can take.

    The largest encoding of a tensor is RAW in its own dtype, or top-k keeping every value
    (float32 values plus one varint index each); whatever is larger cannot be a valid update, so
    a vehicle's upload is refused at its header and costs the server at most one model's worth
    of memory and parsing.
    """
    total = _UPDATE_FIELDS_BYTES
    for name, tensor in reference.items():
        numel = tensor.numel()
        raw = numel * tensor.element_size()
        topk = numel * (_TOPK_VALUE_BYTES + _varint_bytes(max(numel - 1, 0)))
        fields = len(name.encode()) + _VARINT_MAX_BYTES * (tensor.dim() + 3) + _TENSOR_FIELDS_BYTES
        total += max(raw, topk) + fields
    return total


def parse_update(payload: bytes) -> tensor_pb2.ModelUpdate:
    try:
        return tensor_pb2.ModelUpdate.FromString(payload)
    except DecodeError:
        raise _refuse("malformed_message", "update bytes are not a ModelUpdate message") from None


def _unknown_field_numbers(message: Message) -> list[int]:
    return sorted({field.field_number for field in unknown_fields.UnknownFieldSet(message)})


def check_update_message(update: tensor_pb2.ModelUpdate, reference: Mapping[str, torch.Tensor]) -> None:
    """Refuse an update unless it holds exactly the model's tensors and only declared content.

    Checks names, dtypes and shapes against ``reference`` without decoding any value, so a
    message declaring a shape of 2^28 values costs nothing.
    """
    if update.kind not in (tensor_pb2.UPDATE_KIND_DELTA, tensor_pb2.UPDATE_KIND_FULL):
        raise _refuse("bad_update_kind", f"update kind {update.kind} is neither FULL nor DELTA")
    unknown = _unknown_field_numbers(update)
    if unknown:
        raise _refuse("unknown_field", f"update carries field number(s) {unknown} that fedvru.v1 does not declare")
    undeclared = sorted(set(update.metrics) - DECLARED_METRICS)
    if undeclared:
        shown = ", ".join(repr(key[:40]) for key in undeclared[:3])
        raise _refuse(
            "undeclared_metric",
            f"update carries {len(undeclared)} undeclared metric(s) ({shown}); declared: {', '.join(sorted(DECLARED_METRICS))}",
        )
    for key, value in update.metrics.items():
        if not math.isfinite(value):
            raise _refuse("non_finite", f"metric {key} is NaN or Inf")
    seen: set[str] = set()  # names are known and unique, so at most len(reference) + 1 tensors are looked at
    for message in update.tensors:
        _check_tensor_message(message, reference, seen)
    if len(seen) < len(reference):
        missing = sorted(set(reference) - seen)
        raise _refuse("missing_tensor", f"update lacks tensor(s): {', '.join(missing[:5])}")


def _check_tensor_message(message: tensor_pb2.Tensor, reference: Mapping[str, torch.Tensor], seen: set[str]) -> None:
    name = message.name
    expected = reference.get(name)
    if expected is None:
        raise _refuse("unknown_tensor", f"update has unknown tensor {name[:80]!r}")
    if name in seen:
        raise _refuse("duplicate_tensor", f"tensor {name} appears more than once")
    seen.add(name)
    unknown = _unknown_field_numbers(message)
    if unknown:
        raise _refuse("unknown_field", f"tensor {name} carries field number(s) {unknown} that fedvru.v1 does not declare")
    if message.dtype != dtype_proto(expected.dtype):
        dtype_name = tensor_pb2.DType.Name(message.dtype) if message.dtype in tensor_pb2.DType.values() else message.dtype
        raise _refuse("wrong_dtype", f"tensor {name} has dtype {dtype_name}, the model's is {expected.dtype}")
    if tuple(message.shape) != tuple(expected.shape):
        shown = list(message.shape[:8]) + (["..."] if len(message.shape) > 8 else [])
        raise _refuse("wrong_shape", f"tensor {name} has shape {shown}, the model has {list(expected.shape)}")


def check_local_steps(local_steps: int, num_examples: int, local_epochs: int, batch_size: int) -> None:
    """Refuse a step count no vehicle could have run for this update: FedNova divides a delta by it
    and scales the round's step by the mean count, so one inflated count would amplify every delta.

    A vehicle that ran no step sends nothing; one runs at most ``local_epochs`` epochs of
    ⌈windows / batch_size⌉ steps, and each window holds at least one of its ``num_examples`` agents.
    """
    most = local_epochs * math.ceil(num_examples / batch_size)
    if not 1 <= local_steps <= most:
        raise _refuse(
            "bad_local_steps",
            f"local_steps {local_steps} is outside 1..{most} ({local_epochs} epoch(s) of {num_examples} examples "
            f"in batches of {batch_size})",
        )


def decode_delta(
    update: tensor_pb2.ModelUpdate, reference: Mapping[str, torch.Tensor], max_l2_norm: float
) -> dict[str, torch.Tensor]:
    """The update's delta against ``reference``, refused unless finite and of L2 norm <= ``max_l2_norm``.

    Call after :func:`check_update_message`: every tensor then has the model's dtype and shape,
    so decoding allocates exactly one model's worth (one flat buffer per dtype, of which the
    returned tensors are views) and the finiteness check runs in the dtype the values are summed in. The norm bound keeps one vehicle's pull on the model bounded and
    the weighted sum Σ nᵢ·Δᵢ far from overflow.
    """
    messages = {message.name: message for message in update.tensors}
    names_by_dtype: dict[torch.dtype, list[str]] = {}
    for name, tensor in reference.items():
        names_by_dtype.setdefault(tensor.dtype, []).append(name)
    flat: dict[torch.dtype, torch.Tensor] = {}
    delta: dict[str, torch.Tensor] = {}
    for dtype, names in names_by_dtype.items():
        try:
            values = decode_concatenated([messages[name] for name in names], dtype)
        except CodecError as error:
            raise _refuse("malformed_tensor", str(error)) from None
        if update.kind == tensor_pb2.UPDATE_KIND_FULL:
            values.sub_(torch.cat([reference[name].reshape(-1) for name in names]))
        flat[dtype] = values
        parts = values.split([reference[name].numel() for name in names])
        # a tuple of ints: viewing with a torch.Size costs three times as much
        delta.update((name, part.view(tuple(reference[name].shape))) for name, part in zip(names, parts))
    norm = l2_norm(flat.values())
    if not math.isfinite(norm):  # NaN or infinity among the values, which propagate into the norm
        name = first_non_finite(delta)
        if name is not None:
            raise _refuse("non_finite", f"tensor {name} holds NaN or Inf values in the model's {reference[name].dtype}")
    if not norm <= max_l2_norm:
        raise RequestRejected(
            ErrorKind.INVALID_ARGUMENT, "update_norm", f"update has L2 norm {norm:.4g}, above the server's limit of {max_l2_norm:g}"
        )
    return delta


def l2_norm(tensors: Iterable[torch.Tensor]) -> float:
    """‖·‖₂ over several tensors without overflow: per-tensor norms combined by hypot.

    A float32 norm squares its values, so beyond ~1.8e19 it reads Inf; only then is the tensor
    measured again in float64, so that the refusal names the real norm.
    """
    norms = []
    for tensor in tensors:
        norm = float(torch.linalg.vector_norm(tensor, dtype=torch.promote_types(tensor.dtype, torch.float32)))
        if math.isinf(norm):
            norm = float(torch.linalg.vector_norm(tensor, dtype=torch.float64))
        norms.append(norm)
    return math.hypot(*norms)


def first_non_finite(state: Mapping[str, torch.Tensor]) -> str | None:
    """The name of a floating tensor holding NaN or infinity, if any: a model that must not be committed."""
    return next((name for name, t in state.items() if t.is_floating_point() and not all_finite(t)), None)


def check_registration(client_id: str, domain: str, example_counts: Iterable[int], max_examples: int) -> None:
    """Free strings to a safe alphabet and length (they reach logs and disk); counts to the server's cap."""
    if not CLIENT_ID_PATTERN.fullmatch(client_id):
        raise _refuse("bad_client_id", f"client id {client_id[:80]!r} is not 1-64 of [A-Za-z0-9._-]")
    if not DOMAIN_PATTERN.fullmatch(domain):
        raise _refuse("bad_domain", f"domain {domain[:80]!r} is not 0-64 of [A-Za-z0-9._-]")
    for count in example_counts:
        if not 0 <= count <= max_examples:
            raise _refuse(
                "bad_example_count", f"example count {count} is outside 0..{max_examples} (the server's max_examples_per_client)"
            )


def check_evaluation_values(ade_m: float, fde_m: float, loss: float) -> None:
    values = (ade_m, fde_m, loss)
    if not all(math.isfinite(v) for v in values) or not (0 <= ade_m <= MAX_DISPLACEMENT_M and 0 <= fde_m <= MAX_DISPLACEMENT_M):
        raise _refuse("non_finite", f"evaluation values {values} must be finite, ADE/FDE in [0, {MAX_DISPLACEMENT_M:g}] m")
