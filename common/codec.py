"""Model state <-> protobuf: the only way tensors cross the network (never pickle).

Decoding validates every field before touching the payload, because the bytes come from another
machine; every problem raises :class:`CodecError` naming the tensor.

Lossy encodings apply to floating tensors only and need finite input; their error bounds, for a
tensor ``x`` and its decoded ``y`` (tested in ``tests/test_codec.py``):

* ``ENCODING_FP16``: ``|y - x| <= 2**-11 * |x|`` for ``|x|`` in float16's normal range
  (``6.1e-5 <= |x| <= 65504``); a finite value beyond ±65504 is a :class:`CodecError`.
* ``ENCODING_INT8_AFFINE``: ``|y - x| <= scale / 2`` plus float32 rounding, where
  ``scale = (max(x, 0) - min(x, 0)) / 255``. The range always includes 0 so the zero point fits in
  int8 and zero stays exact; constant and empty tensors need no special case.
* ``ENCODING_TOPK_SPARSE``: the ``k = max(1, ceil(fraction * numel))`` largest magnitudes are kept
  as float32 (exact for float32, float16 and bfloat16 tensors; float64 rounds to float32), every
  other value becomes 0, so no dropped magnitude exceeds the smallest kept one.

``ENCODING_RAW`` is exact for every dtype, bfloat16 included (its bit pattern travels as int16,
since numpy has no bfloat16). Decoded floating tensors carry the original ``dtype``.
"""

from __future__ import annotations

import hashlib
import math
import struct
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import torch

from fedvru.proto import tensor_pb2

# Far beyond any fedvru model, far below an allocation that would take a host down: a sparse
# message a few bytes long must not make the receiver allocate gigabytes.
MAX_NUMEL = 1 << 28
MAX_NDIM = 64
_INT8_LEVELS = 255
_FLOAT32_TINY = float(np.finfo(np.float32).tiny)
_FLOAT32_MAX = float(np.finfo(np.float32).max)
_HASH_DOMAIN = b"fedvru.state_sha256.v1\0"


# The short names settings and the CLI use for each wire encoding.
ENCODING_BY_NAME: dict[str, int] = {
    "raw": tensor_pb2.ENCODING_RAW,
    "fp16": tensor_pb2.ENCODING_FP16,
    "int8": tensor_pb2.ENCODING_INT8_AFFINE,
    "topk": tensor_pb2.ENCODING_TOPK_SPARSE,
}


class CodecError(ValueError):
    """A tensor or message that cannot be encoded or decoded as asked."""


@dataclass(frozen=True)
class _DTypeSpec:
    """One logical dtype: its enum value, torch dtype and little-endian RAW layout."""

    proto: int
    torch_dtype: torch.dtype
    bits: torch.dtype  # same-size torch dtype that numpy understands (bfloat16 -> int16)
    wire: np.dtype  # little-endian numpy dtype of the RAW bytes

    @property
    def floating(self) -> bool:
        return self.torch_dtype.is_floating_point


_DTYPES: tuple[_DTypeSpec, ...] = (
    _DTypeSpec(tensor_pb2.DTYPE_FLOAT32, torch.float32, torch.float32, np.dtype("<f4")),
    _DTypeSpec(tensor_pb2.DTYPE_FLOAT16, torch.float16, torch.float16, np.dtype("<f2")),
    _DTypeSpec(tensor_pb2.DTYPE_BFLOAT16, torch.bfloat16, torch.int16, np.dtype("<i2")),
    _DTypeSpec(tensor_pb2.DTYPE_FLOAT64, torch.float64, torch.float64, np.dtype("<f8")),
    _DTypeSpec(tensor_pb2.DTYPE_INT64, torch.int64, torch.int64, np.dtype("<i8")),
    _DTypeSpec(tensor_pb2.DTYPE_INT32, torch.int32, torch.int32, np.dtype("<i4")),
    _DTypeSpec(tensor_pb2.DTYPE_INT8, torch.int8, torch.int8, np.dtype("i1")),
    _DTypeSpec(tensor_pb2.DTYPE_UINT8, torch.uint8, torch.uint8, np.dtype("u1")),
    _DTypeSpec(tensor_pb2.DTYPE_BOOL, torch.bool, torch.bool, np.dtype("?")),
)
_BY_PROTO: dict[int, _DTypeSpec] = {spec.proto: spec for spec in _DTYPES}
_BY_TORCH: dict[torch.dtype, _DTypeSpec] = {spec.torch_dtype: spec for spec in _DTYPES}
_FP16 = _BY_TORCH[torch.float16]
_FP32 = _BY_TORCH[torch.float32]
_INT8 = _BY_TORCH[torch.int8]


def dtype_proto(dtype: torch.dtype) -> int:
    """The ``tensor_pb2.DType`` value of a torch dtype (DTYPE_UNSPECIFIED if it has none)."""
    spec = _BY_TORCH.get(dtype)
    return spec.proto if spec is not None else tensor_pb2.DTYPE_UNSPECIFIED


def _error(name: str, problem: str) -> CodecError:
    return CodecError(f"tensor {name!r}: {problem}")


def _spec_of(name: str, tensor: torch.Tensor) -> _DTypeSpec:
    spec = _BY_TORCH.get(tensor.dtype)
    if spec is None:
        raise _error(name, f"dtype {tensor.dtype} has no wire representation")
    return spec


def _cpu(tensor: torch.Tensor) -> torch.Tensor:
    return tensor.detach().cpu().contiguous()


def _raw_array(spec: _DTypeSpec, tensor: torch.Tensor) -> np.ndarray:
    """The tensor's values in RAW wire layout (no copy on little-endian hosts)."""
    return _cpu(tensor).view(spec.bits).numpy().astype(spec.wire, copy=False)


def _compute_dtype(dtype: torch.dtype) -> torch.dtype:
    """float32 arithmetic for float32 and narrower, float64 for float64."""
    return torch.promote_types(dtype, torch.float32)


def all_finite(tensor: torch.Tensor) -> bool:
    """No NaN or infinity, via one NaN-propagating sum: 0·x is NaN exactly where x is not finite.

    Several times faster than ``isfinite(x).all()``, which materialises a bool tensor.
    """
    return not math.isnan(tensor.mul(0).sum())


def _narrow(name: str, spec: _DTypeSpec, values: torch.Tensor) -> bytes:
    """Finite values cast to a narrower float type as wire bytes, refusing overflow to infinity."""
    narrowed = values.to(spec.torch_dtype)
    if not all_finite(narrowed):
        raise _error(name, f"a value exceeds the {spec.torch_dtype} range; use ENCODING_RAW")
    return _raw_array(spec, narrowed).tobytes()


def _buffer(msg: tensor_pb2.Tensor, wire: np.dtype, count: int, what: str) -> np.ndarray:
    """``msg.data`` as ``count`` values of ``wire``, after checking its length."""
    data = msg.data
    if len(data) != count * wire.itemsize:
        raise _error(msg.name, f"data is {len(data)} bytes, expected {count} {what} of {wire.itemsize} bytes")
    return np.frombuffer(data, dtype=wire)


def _from_numpy(values: np.ndarray, shape: tuple[int, ...]) -> torch.Tensor:
    """A new tensor owning a native-endian copy of (read-only, wire-order) ``values``."""
    return torch.from_numpy(values.astype(values.dtype.newbyteorder("="), copy=True)).reshape(shape)


# --- encoders: fill msg.data (and scale / zero_point / indices) from a CPU tensor ---------------


def _encode_raw(msg: tensor_pb2.Tensor, spec: _DTypeSpec, tensor: torch.Tensor, fraction: float) -> None:
    msg.data = _raw_array(spec, tensor).tobytes()


def _encode_fp16(msg: tensor_pb2.Tensor, spec: _DTypeSpec, tensor: torch.Tensor, fraction: float) -> None:
    msg.data = _narrow(msg.name, _FP16, tensor)


def _encode_int8(msg: tensor_pb2.Tensor, spec: _DTypeSpec, tensor: torch.Tensor, fraction: float) -> None:
    values = tensor.to(_compute_dtype(spec.torch_dtype)).numpy().reshape(-1)
    low, high = float(values.min(initial=0.0)), float(values.max(initial=0.0))
    step = (high - low) / _INT8_LEVELS
    if step > _FLOAT32_MAX:
        raise _error(msg.name, "value range too wide for a float32 int8 scale; use ENCODING_RAW")
    # An all-zero tensor has no range; any positive scale then encodes it exactly.
    scale = max(float(np.float32(step)), _FLOAT32_TINY)
    zero_point = int(np.clip(np.rint(-128.0 - low / scale), -128, 127))
    q = values / values.dtype.type(scale)
    np.rint(q, out=q)
    q += zero_point
    np.clip(q, -128, 127, out=q)
    msg.data = q.astype(np.int8).tobytes()
    msg.scale = scale
    msg.zero_point = zero_point


def _encode_topk(msg: tensor_pb2.Tensor, spec: _DTypeSpec, tensor: torch.Tensor, fraction: float) -> None:
    if not 0.0 < fraction <= 1.0:
        raise _error(msg.name, f"topk_fraction must be in (0, 1], got {fraction}")
    flat = tensor.to(_compute_dtype(spec.torch_dtype)).numpy().reshape(-1)
    k = min(flat.size, max(1, math.ceil(fraction * flat.size)))
    cut = flat.size - k
    kept = np.sort(np.argpartition(np.abs(flat), cut)[cut:]) if k else np.empty(0, dtype=np.int64)
    msg.data = _narrow(msg.name, _FP32, torch.from_numpy(flat[kept]))
    msg.indices.extend(kept.tolist())


# --- decoders: a new CPU tensor of the logical dtype and shape from a validated message ---------


def _decode_raw(msg: tensor_pb2.Tensor, spec: _DTypeSpec, shape: tuple[int, ...], numel: int) -> torch.Tensor:
    values = _buffer(msg, spec.wire, numel, "values")
    if spec.torch_dtype is torch.bool and values.view(np.uint8).max(initial=0) > 1:
        raise _error(msg.name, "bool data holds a byte other than 0 or 1")
    return _from_numpy(values, shape).view(spec.torch_dtype)


def _decode_fp16(msg: tensor_pb2.Tensor, spec: _DTypeSpec, shape: tuple[int, ...], numel: int) -> torch.Tensor:
    return _from_numpy(_buffer(msg, _FP16.wire, numel, "values"), shape).to(spec.torch_dtype)


def _decode_int8(msg: tensor_pb2.Tensor, spec: _DTypeSpec, shape: tuple[int, ...], numel: int) -> torch.Tensor:
    if not (math.isfinite(msg.scale) and msg.scale > 0.0):
        raise _error(msg.name, f"int8 scale must be finite and > 0, got {msg.scale}")
    if not -128 <= msg.zero_point <= 127:
        raise _error(msg.name, f"int8 zero_point {msg.zero_point} is outside [-128, 127]")
    q = _from_numpy(_buffer(msg, _INT8.wire, numel, "values"), shape)
    return q.to(_compute_dtype(spec.torch_dtype)).sub_(msg.zero_point).mul_(msg.scale).to(spec.torch_dtype)


def _decode_topk(msg: tensor_pb2.Tensor, spec: _DTypeSpec, shape: tuple[int, ...], numel: int) -> torch.Tensor:
    indices = np.array(msg.indices, dtype=np.int64)
    values = _buffer(msg, _FP32.wire, indices.size, "values (one per index)")
    if indices.size and (indices.min() < 0 or indices.max() >= numel):
        raise _error(msg.name, f"sparse indices must lie in [0, {numel})")
    if (np.diff(indices) <= 0).any():
        raise _error(msg.name, "sparse indices must be strictly ascending")
    dense = torch.zeros(numel, dtype=spec.torch_dtype)
    dense[torch.from_numpy(indices)] = _from_numpy(values, (indices.size,)).to(spec.torch_dtype)
    return dense.reshape(shape)


_Encoder = Callable[[tensor_pb2.Tensor, _DTypeSpec, torch.Tensor, float], None]
_Decoder = Callable[[tensor_pb2.Tensor, _DTypeSpec, tuple[int, ...], int], torch.Tensor]


# Tensor fields beyond name/dtype/shape/encoding/data; each encoding owns some, the rest stay unset.
_PARAMETER_FIELDS = ("scale", "zero_point", "indices")


@dataclass(frozen=True)
class _Codec:
    encode: _Encoder
    decode: _Decoder
    lossy: bool  # floating tensors only, finite input only
    owns: frozenset[str] = frozenset()  # of _PARAMETER_FIELDS


_CODECS: dict[int, _Codec] = {
    tensor_pb2.ENCODING_RAW: _Codec(_encode_raw, _decode_raw, lossy=False),
    tensor_pb2.ENCODING_FP16: _Codec(_encode_fp16, _decode_fp16, lossy=True),
    tensor_pb2.ENCODING_INT8_AFFINE: _Codec(
        _encode_int8, _decode_int8, lossy=True, owns=frozenset({"scale", "zero_point"})
    ),
    tensor_pb2.ENCODING_TOPK_SPARSE: _Codec(_encode_topk, _decode_topk, lossy=True, owns=frozenset({"indices"})),
}


def _encoding_name(encoding: int) -> str:
    return tensor_pb2.Encoding.Name(encoding) if encoding in tensor_pb2.Encoding.values() else str(encoding)


def _codec_for(name: str, encoding: int, spec: _DTypeSpec) -> _Codec:
    codec = _CODECS.get(encoding)
    if codec is None:
        raise _error(name, f"unknown encoding {_encoding_name(encoding)}")
    if codec.lossy and not spec.floating:
        raise _error(name, f"{_encoding_name(encoding)} needs a floating dtype, not {spec.torch_dtype}")
    return codec


def encode_tensor(
    name: str, tensor: torch.Tensor, encoding: int, *, topk_fraction: float = 0.01
) -> tensor_pb2.Tensor:
    """One tensor as a message; ``encoding`` is a ``tensor_pb2.Encoding`` value."""
    spec = _spec_of(name, tensor)
    codec = _codec_for(name, encoding, spec)
    tensor = _cpu(tensor)
    if codec.lossy and not all_finite(tensor):
        raise _error(name, f"{_encoding_name(encoding)} needs finite values; use ENCODING_RAW")
    msg = tensor_pb2.Tensor(name=name, dtype=spec.proto, shape=tensor.shape, encoding=encoding)
    codec.encode(msg, spec, tensor, topk_fraction)
    return msg


def _shape_of(msg: tensor_pb2.Tensor) -> tuple[tuple[int, ...], int]:
    shape = tuple(msg.shape)
    if len(shape) > MAX_NDIM:
        raise _error(msg.name, f"{len(shape)} dimensions exceed the limit of {MAX_NDIM}")
    if any(dim < 0 for dim in shape):
        raise _error(msg.name, f"negative dimension in shape {list(shape)}")
    numel = math.prod(shape)
    if numel > MAX_NUMEL:
        raise _error(msg.name, f"shape {list(shape)} has {numel} elements, above the limit of {MAX_NUMEL}")
    return shape, numel


def _checked_message(msg: tensor_pb2.Tensor) -> tuple[_DTypeSpec, _Codec, tuple[int, ...], int]:
    """A message's dtype, codec, shape and element count, refusing fields its encoding does not use."""
    spec = _BY_PROTO.get(msg.dtype)
    if spec is None:
        raise _error(msg.name, f"unknown dtype {msg.dtype}")
    codec = _codec_for(msg.name, msg.encoding, spec)
    stray = [field for field in _PARAMETER_FIELDS if field not in codec.owns and getattr(msg, field)]
    if stray:
        raise _error(msg.name, f"{', '.join(stray)} set, which {_encoding_name(msg.encoding)} does not use")
    shape, numel = _shape_of(msg)
    return spec, codec, shape, numel


def decode_concatenated(messages: Sequence[tensor_pb2.Tensor], dtype: torch.dtype) -> torch.Tensor:
    """The values of several messages of one dtype, flattened and concatenated in order, as one new tensor.

    A server checks and measures a whole update at once this way, in a few operations over the
    model instead of a few per tensor; RAW messages, the common case, are joined as bytes and
    converted once.
    """
    checked = [_checked_message(msg) for msg in messages]
    for msg, (spec, _, _, _) in zip(messages, checked):
        if spec.torch_dtype != dtype:
            raise _error(msg.name, f"dtype {spec.torch_dtype}, expected {dtype}")
    spec = _BY_TORCH[dtype]
    if not messages:
        return torch.empty(0, dtype=dtype)
    if all(msg.encoding == tensor_pb2.ENCODING_RAW for msg in messages):
        for msg, (_, _, _, numel) in zip(messages, checked):
            if len(msg.data) != numel * spec.wire.itemsize:
                raise _error(msg.name, f"data is {len(msg.data)} bytes, expected {numel} values of {spec.wire.itemsize} bytes")
        values = np.frombuffer(b"".join(msg.data for msg in messages), dtype=spec.wire)
        if dtype is torch.bool and values.view(np.uint8).max(initial=0) > 1:
            raise CodecError("bool data holds a byte other than 0 or 1")
        return _from_numpy(values, (values.size,)).view(dtype)
    return torch.cat([codec.decode(msg, spec, shape, numel).reshape(-1) for msg, (spec, codec, shape, numel) in zip(messages, checked)])


def decode_tensor(msg: tensor_pb2.Tensor, *, require_finite: bool = True) -> torch.Tensor:
    """A new contiguous CPU tensor from a message, rejecting anything malformed.

    ``require_finite`` also rejects NaN and infinity in floating results: an update that diverged
    on the client must not poison the aggregate.
    """
    spec, codec, shape, numel = _checked_message(msg)
    tensor = codec.decode(msg, spec, shape, numel)
    if require_finite and spec.floating and not all_finite(tensor):
        raise _error(msg.name, "decoded values include NaN or infinity")
    return tensor


def encode_state(
    state: Mapping[str, torch.Tensor], encoding: int, *, topk_fraction: float = 0.01, topk_dense_max_values: int = 0
) -> list[tensor_pb2.Tensor]:
    """Every tensor of a state, in its order; non-floating tensors always go RAW (lossless).

    Under top-k, floating tensors of at most ``topk_dense_max_values`` values go RAW too: cut per
    tensor, a 5-value output bias keeps one value a round and a 640-value output layer a handful,
    so the few parameters every prediction passes through would learn at a fraction of the rest's
    pace, for a saving of a few kilobytes.
    """
    return [encode_tensor(name, tensor, _encoding_of(tensor, encoding, topk_dense_max_values), topk_fraction=topk_fraction)
            for name, tensor in state.items()]


def _encoding_of(tensor: torch.Tensor, encoding: int, topk_dense_max_values: int) -> int:
    if not tensor.dtype.is_floating_point:
        return tensor_pb2.ENCODING_RAW
    if encoding == tensor_pb2.ENCODING_TOPK_SPARSE and tensor.numel() <= topk_dense_max_values:
        return tensor_pb2.ENCODING_RAW
    return encoding


def decode_state(tensors: Iterable[tensor_pb2.Tensor], *, require_finite: bool = True) -> dict[str, torch.Tensor]:
    """A state from its messages; empty or repeated names are malformed."""
    state: dict[str, torch.Tensor] = {}
    for msg in tensors:
        if not msg.name:
            raise CodecError("tensor without a name")
        if msg.name in state:
            raise _error(msg.name, "name appears more than once")
        state[msg.name] = decode_tensor(msg, require_finite=require_finite)
    return state


def state_sha256(state: Mapping[str, torch.Tensor]) -> str:
    """Hex SHA-256 of a state's content: the model version's identity.

    Covers names (sorted, so insertion order does not matter), wire dtypes, shapes and RAW
    bytes, each length-prefixed so no two different states share an input stream. Device,
    strides and ``requires_grad`` do not count.
    """
    digest = hashlib.sha256(_HASH_DOMAIN)
    for name in sorted(state):
        tensor = state[name]
        spec = _spec_of(name, tensor)
        encoded_name = name.encode("utf-8")
        data = _raw_array(spec, tensor)
        digest.update(struct.pack("<Q", len(encoded_name)) + encoded_name)
        digest.update(struct.pack(f"<II{tensor.dim()}q", spec.proto, tensor.dim(), *tensor.shape))
        digest.update(struct.pack("<Q", data.nbytes))
        digest.update(data.reshape(-1).view(np.uint8))
    return digest.hexdigest()


def split_bytes(data: bytes, chunk_bytes: int) -> Iterator[bytes]:
    """Consecutive slices of at most ``chunk_bytes`` for streaming one large serialized message.

    Empty ``data`` yields one empty chunk, so every stream carries at least one chunk (and with
    it the chunk message's header fields such as ``total_bytes``).
    """
    if chunk_bytes < 1:
        raise ValueError(f"chunk_bytes must be >= 1, got {chunk_bytes}")
    return (data[offset : offset + chunk_bytes] for offset in range(0, max(len(data), 1), chunk_bytes))
