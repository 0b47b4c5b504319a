"""The wire codec: exact and lossy round trips, their error bounds, and rejection of bad messages."""

from __future__ import annotations

import math
from collections.abc import Callable

import pytest
import torch

from fedvru.common.codec import (
    MAX_NDIM,
    MAX_NUMEL,
    CodecError,
    decode_concatenated,
    decode_state,
    decode_tensor,
    encode_state,
    encode_tensor,
    split_bytes,
    state_sha256,
)
from fedvru.proto import tensor_pb2

RAW = tensor_pb2.ENCODING_RAW
FP16 = tensor_pb2.ENCODING_FP16
INT8 = tensor_pb2.ENCODING_INT8_AFFINE
TOPK = tensor_pb2.ENCODING_TOPK_SPARSE
LOSSY = (FP16, INT8, TOPK)
FLOAT_DTYPES = (torch.float32, torch.float16, torch.bfloat16, torch.float64)
INT_DTYPES = (torch.int64, torch.int32, torch.int8, torch.uint8, torch.bool)
SHAPES = ((), (0,), (3, 0, 2), (7,), (3, 4, 5))
FP16_UNIT_ROUNDOFF = 2.0**-11


def _sample(dtype: torch.dtype, shape: tuple[int, ...], seed: int = 0) -> torch.Tensor:
    """Values spanning the dtype's sign and a few magnitudes, deterministic per seed."""
    generator = torch.Generator().manual_seed(seed)
    if dtype.is_floating_point:
        return (torch.randn(shape, generator=generator, dtype=torch.float64) * 3).to(dtype)
    if dtype is torch.bool:
        return torch.randint(0, 2, shape, generator=generator).bool()
    info = torch.iinfo(dtype)
    return torch.randint(info.min, info.max, shape, generator=generator, dtype=torch.int64).to(dtype)


def _wire(msg: tensor_pb2.Tensor) -> tensor_pb2.Tensor:
    """The message as the peer sees it: serialized and parsed again."""
    return tensor_pb2.Tensor.FromString(msg.SerializeToString())


def _round_trip(tensor: torch.Tensor, encoding: int, **kwargs: float) -> torch.Tensor:
    return decode_tensor(_wire(encode_tensor("w", tensor, encoding, **kwargs)))


def _int8_bound(x: torch.Tensor, msg: tensor_pb2.Tensor) -> float:
    """scale/2 plus float32 rounding of x/scale and of scale·(q − zp)."""
    return msg.scale / 2 * (1 + 1e-4) + float(x.abs().max()) * 2.0**-22


# --- round trips -----------------------------------------------------------------------------


@pytest.mark.parametrize("shape", SHAPES, ids=str)
@pytest.mark.parametrize("dtype", FLOAT_DTYPES + INT_DTYPES, ids=str)
def test_raw_round_trip_is_exact_for_every_dtype(dtype: torch.dtype, shape: tuple[int, ...]) -> None:
    original = _sample(dtype, shape)
    decoded = _round_trip(original, RAW)
    assert decoded.dtype == dtype and decoded.shape == original.shape
    assert decoded.is_contiguous() and torch.equal(decoded, original)
    assert original.numel() == 0 or decoded.data_ptr() != original.data_ptr()


@pytest.mark.parametrize("encoding", LOSSY, ids=tensor_pb2.Encoding.Name)
@pytest.mark.parametrize("shape", SHAPES, ids=str)
@pytest.mark.parametrize("dtype", FLOAT_DTYPES, ids=str)
def test_lossy_round_trip_keeps_logical_dtype_and_shape(
    dtype: torch.dtype, shape: tuple[int, ...], encoding: int
) -> None:
    original = _sample(dtype, shape)
    msg = _wire(encode_tensor("w", original, encoding, topk_fraction=0.5))
    decoded = decode_tensor(msg)
    assert msg.dtype == encode_tensor("w", original, RAW).dtype
    assert decoded.dtype == dtype and decoded.shape == original.shape and decoded.is_contiguous()


def test_bfloat16_raw_keeps_every_bit_pattern() -> None:
    patterns = torch.arange(-(2**15), 2**15, dtype=torch.int32).to(torch.int16)
    original = patterns.view(torch.bfloat16)
    decoded = decode_tensor(_wire(encode_tensor("w", original, RAW)), require_finite=False)
    assert decoded.dtype == torch.bfloat16
    assert torch.equal(decoded.view(torch.int16), patterns)


def test_raw_carries_non_finite_values_only_when_allowed() -> None:
    original = torch.tensor([1.0, math.nan, math.inf, -math.inf, -0.0])
    msg = _wire(encode_tensor("w", original, RAW))
    decoded = decode_tensor(msg, require_finite=False)
    assert torch.equal(decoded.view(torch.int32), original.view(torch.int32))
    with pytest.raises(CodecError, match="'w'.*NaN or infinity"):
        decode_tensor(msg)


def test_encoding_accepts_views_gradients_and_non_contiguous_tensors() -> None:
    base = torch.randn(6, 8, requires_grad=True)
    view = base.t()[::2]
    assert not view.is_contiguous()
    assert torch.equal(_round_trip(view, RAW), view.detach())


# --- lossy error bounds ----------------------------------------------------------------------


@pytest.mark.parametrize("magnitude", [2.0**-13, 1e-3, 1.0, 300.0, 3e4])
def test_fp16_relative_error_bound_in_normal_range(magnitude: float) -> None:
    x = torch.randn(20_000, generator=torch.Generator().manual_seed(1)) * magnitude
    normal = (x.abs() >= 2.0**-14) & (x.abs() <= 65504)
    x = x[normal]
    y = _round_trip(x, FP16)
    assert ((y - x).abs() <= FP16_UNIT_ROUNDOFF * x.abs()).all()


def test_fp16_is_exact_for_float16_tensors() -> None:
    x = _sample(torch.float16, (1000,))
    assert torch.equal(_round_trip(x, FP16), x)


def test_fp16_refuses_values_beyond_its_range() -> None:
    with pytest.raises(CodecError, match="'w'.*float16 range"):
        encode_tensor("w", torch.tensor([1.0, 70000.0]), FP16)


@pytest.mark.parametrize("magnitude", [1e-30, 1e-6, 1.0, 1e6, 1e30])
@pytest.mark.parametrize("offset", [0.0, 5.0, -5.0])
def test_int8_error_bound_at_many_scales(magnitude: float, offset: float) -> None:
    x = (torch.randn(50_000, generator=torch.Generator().manual_seed(2)) + offset) * magnitude
    msg = _wire(encode_tensor("w", x, INT8))
    y = decode_tensor(msg)
    low, high = min(float(x.min()), 0.0), max(float(x.max()), 0.0)
    assert msg.scale == pytest.approx((high - low) / 255, rel=1e-6)
    assert -128 <= msg.zero_point <= 127
    assert float((y - x).abs().max()) <= _int8_bound(x, msg)


@pytest.mark.parametrize(
    ("dtype", "value"),
    [
        (dtype, value)
        for dtype in FLOAT_DTYPES
        for value in (0.0, 3.7, -2.5, 1e-40, 1e30)
        if math.isfinite(torch.tensor(value, dtype=dtype))
    ],
)
def test_int8_constant_tensor(dtype: torch.dtype, value: float) -> None:
    x = torch.full((4, 5), value, dtype=torch.float64).to(dtype)
    msg = _wire(encode_tensor("w", x, INT8))
    y = decode_tensor(msg)
    assert math.isfinite(msg.scale) and msg.scale > 0
    exact = x.to(torch.float64)
    tolerance = _int8_bound(exact, msg) + float(exact.abs().max()) * 2.0**-7  # bfloat16 rounding
    assert float((y.to(torch.float64) - exact).abs().max()) <= tolerance


def test_int8_keeps_zero_exact() -> None:
    x = torch.randn(1000)
    x[::3] = 0.0
    assert (_round_trip(x, INT8)[::3] == 0).all()


def test_int8_refuses_a_range_wider_than_a_float32_scale() -> None:
    with pytest.raises(CodecError, match="'w'.*too wide"):
        encode_tensor("w", torch.tensor([-1e300, 1e300], dtype=torch.float64), INT8)


@pytest.mark.parametrize("fraction", [1e-4, 0.01, 0.3, 1.0])
def test_topk_keeps_the_largest_magnitudes_exactly(fraction: float) -> None:
    x = torch.randn(40, 250, generator=torch.Generator().manual_seed(3)) * torch.logspace(-3, 3, 250)
    msg = _wire(encode_tensor("w", x, TOPK, topk_fraction=fraction))
    y = decode_tensor(msg)
    indices = torch.tensor(list(msg.indices), dtype=torch.int64)
    assert len(indices) == max(1, math.ceil(fraction * x.numel()))
    assert (indices.diff() > 0).all()
    flat_x, flat_y = x.reshape(-1), y.reshape(-1)
    kept = torch.zeros(x.numel(), dtype=torch.bool)
    kept[indices] = True
    assert torch.equal(flat_y[kept], flat_x[kept])
    assert (flat_y[~kept] == 0).all()
    if not kept.all():
        assert flat_x[~kept].abs().max() <= flat_x[kept].abs().min()


def test_topk_keeps_at_least_one_value_and_none_of_an_empty_tensor() -> None:
    assert len(encode_tensor("w", torch.tensor([0.5, -2.0, 1.0]), TOPK, topk_fraction=1e-9).indices) == 1
    empty = encode_tensor("w", torch.zeros(0, 4), TOPK)
    assert len(empty.indices) == 0 and decode_tensor(_wire(empty)).shape == (0, 4)


@pytest.mark.parametrize("fraction", [0.0, -0.1, 1.5, math.nan])
def test_topk_refuses_a_bad_fraction(fraction: float) -> None:
    with pytest.raises(CodecError, match="'w'.*topk_fraction"):
        encode_tensor("w", torch.randn(10), TOPK, topk_fraction=fraction)


def test_topk_float64_kept_values_round_to_float32() -> None:
    x = torch.randn(100, dtype=torch.float64)
    y = _round_trip(x, TOPK, topk_fraction=1.0)
    assert y.dtype == torch.float64 and torch.equal(y, x.to(torch.float32).to(torch.float64))


# --- what may be encoded how -----------------------------------------------------------------


@pytest.mark.parametrize("encoding", LOSSY, ids=tensor_pb2.Encoding.Name)
@pytest.mark.parametrize("dtype", INT_DTYPES, ids=str)
def test_lossy_encodings_refuse_non_floating_tensors(dtype: torch.dtype, encoding: int) -> None:
    with pytest.raises(CodecError, match="'counter'.*floating dtype"):
        encode_tensor("counter", _sample(dtype, (4,)), encoding)


@pytest.mark.parametrize("encoding", LOSSY, ids=tensor_pb2.Encoding.Name)
@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_lossy_encodings_refuse_non_finite_input(encoding: int, bad: float) -> None:
    x = torch.ones(100)
    x[42] = bad
    with pytest.raises(CodecError, match="'w'.*finite"):
        encode_tensor("w", x, encoding)


@pytest.mark.parametrize("encoding", [0, 99])
def test_encode_refuses_unknown_encodings(encoding: int) -> None:
    with pytest.raises(CodecError, match="'w'.*unknown encoding"):
        encode_tensor("w", torch.ones(2), encoding)


def test_encode_refuses_dtypes_without_wire_form() -> None:
    with pytest.raises(CodecError, match="'z'.*complex64"):
        encode_tensor("z", torch.ones(2, dtype=torch.complex64), RAW)


@pytest.mark.parametrize("encoding", [RAW, *LOSSY], ids=tensor_pb2.Encoding.Name)
def test_state_round_trip_sends_non_floating_tensors_raw(encoding: int) -> None:
    state = {
        "layer.weight": torch.randn(8, 4),
        "layer.bias": torch.randn(8, dtype=torch.float64),
        "norm.num_batches_tracked": torch.tensor(17),
        "mask": torch.tensor([True, False, True]),
        "half": torch.randn(3, 3).to(torch.bfloat16),
    }
    messages = [_wire(msg) for msg in encode_state(state, encoding, topk_fraction=0.5)]
    assert [msg.name for msg in messages] == list(state)
    assert {msg.name for msg in messages if msg.encoding == RAW} >= {"norm.num_batches_tracked", "mask"}
    decoded = decode_state(messages)
    assert list(decoded) == list(state)
    for name, tensor in state.items():
        assert decoded[name].dtype == tensor.dtype and decoded[name].shape == tensor.shape
    assert torch.equal(decoded["norm.num_batches_tracked"], state["norm.num_batches_tracked"])
    assert torch.equal(decoded["mask"], state["mask"])


@pytest.mark.parametrize("encoding", [RAW, *LOSSY], ids=tensor_pb2.Encoding.Name)
def test_top_k_sends_tensors_up_to_the_dense_limit_whole_and_only_top_k(encoding: int) -> None:
    state = {"small": torch.randn(4), "large": torch.randn(10)}
    messages = {msg.name: _wire(msg) for msg in encode_state(state, encoding, topk_fraction=0.2, topk_dense_max_values=4)}
    assert messages["small"].encoding == (RAW if encoding == TOPK else encoding)  # other encodings ignore the limit
    assert messages["large"].encoding == encoding
    if encoding == TOPK:
        assert torch.equal(decode_tensor(messages["small"]), state["small"])
        assert len(messages["large"].indices) == 2
    at_limit_zero = [_wire(msg) for msg in encode_state(state, TOPK, topk_fraction=0.2)]
    assert [msg.encoding for msg in at_limit_zero] == [TOPK, TOPK]


# --- sizes and speed -------------------------------------------------------------------------


def test_encoded_sizes_of_a_million_floats() -> None:
    x = torch.randn(1000, 1000)
    raw = encode_tensor("w", x, RAW).ByteSize()
    assert 4_000_000 <= raw <= 4_000_100
    assert encode_tensor("w", x, INT8).ByteSize() <= 0.26 * raw
    assert encode_tensor("w", x, FP16).ByteSize() == pytest.approx(0.5 * raw, rel=0.01)
    assert encode_tensor("w", x, TOPK, topk_fraction=0.01).ByteSize() <= 0.02 * raw


# --- malformed messages ----------------------------------------------------------------------


def _valid(encoding: int, dtype: torch.dtype = torch.float32) -> tensor_pb2.Tensor:
    return _wire(encode_tensor("w", _sample(dtype, (2, 3)), encoding, topk_fraction=0.5))


def _set(field: str, value: object) -> Callable[[tensor_pb2.Tensor], None]:
    return lambda msg: setattr(msg, field, value)


def _replace(field: str, values: list[int]) -> Callable[[tensor_pb2.Tensor], None]:
    def mutate(msg: tensor_pb2.Tensor) -> None:
        msg.ClearField(field)
        getattr(msg, field).extend(values)

    return mutate


def _truncate(msg: tensor_pb2.Tensor) -> None:
    msg.data = msg.data[:-1]


def _extend(msg: tensor_pb2.Tensor) -> None:
    msg.data += b"\0" * 4


MALFORMED: dict[str, tuple[int, Callable[[tensor_pb2.Tensor], None], str]] = {
    "unknown dtype": (RAW, _set("dtype", 99), "unknown dtype 99"),
    "unspecified dtype": (RAW, _set("dtype", tensor_pb2.DTYPE_UNSPECIFIED), "unknown dtype 0"),
    "unknown encoding": (RAW, _set("encoding", 99), "unknown encoding 99"),
    "unspecified encoding": (RAW, _set("encoding", 0), "unknown encoding ENCODING_UNSPECIFIED"),
    "negative dimension": (RAW, _replace("shape", [-2, -3]), "negative dimension"),
    "too many dimensions": (RAW, _replace("shape", [1] * (MAX_NDIM + 1)), "dimensions exceed"),
    "absurd sparse shape": (TOPK, _replace("shape", [MAX_NUMEL, 2]), "above the limit"),
    "raw data too short": (RAW, _truncate, "data is 23 bytes, expected 6 values of 4 bytes"),
    "raw data too long": (RAW, _extend, "data is 28 bytes"),
    "fp16 data too short": (FP16, _truncate, "data is 11 bytes, expected 6 values of 2 bytes"),
    "int8 data too long": (INT8, _extend, "data is 10 bytes, expected 6 values of 1 bytes"),
    "shape disagrees with data": (RAW, _replace("shape", [3, 3]), "expected 9 values"),
    "scale NaN": (INT8, _set("scale", math.nan), "scale must be finite"),
    "scale infinite": (INT8, _set("scale", math.inf), "scale must be finite"),
    "scale zero": (INT8, _set("scale", 0.0), "scale must be finite and > 0"),
    "scale negative": (INT8, _set("scale", -0.5), "scale must be finite and > 0"),
    "zero_point too high": (INT8, _set("zero_point", 128), "zero_point 128 is outside"),
    "zero_point too low": (INT8, _set("zero_point", -129), "zero_point -129 is outside"),
    "index out of range": (TOPK, _replace("indices", [0, 2, 6]), r"must lie in \[0, 6\)"),
    "negative index": (TOPK, _replace("indices", [-1, 2, 3]), r"must lie in \[0, 6\)"),
    "indices descending": (TOPK, _replace("indices", [3, 2, 1]), "strictly ascending"),
    "indices repeated": (TOPK, _replace("indices", [1, 1, 2]), "strictly ascending"),
    "fewer indices than values": (TOPK, _replace("indices", [0, 1]), "expected 2 values .one per index."),
    "more indices than values": (TOPK, _replace("indices", [0, 1, 2, 3]), "expected 4 values .one per index."),
    "scale on a raw tensor": (RAW, _set("scale", 1.0), "scale set, which ENCODING_RAW does not use"),
    "NaN scale on a raw tensor": (RAW, _set("scale", math.nan), "scale set"),
    "zero_point on a sparse tensor": (TOPK, _set("zero_point", 3), "zero_point set"),
    "indices on a dense tensor": (FP16, _replace("indices", [0]), "indices set, which ENCODING_FP16"),
}


@pytest.mark.parametrize("case", MALFORMED)
def test_malformed_messages_raise_codec_error_naming_the_tensor(case: str) -> None:
    encoding, mutate, problem = MALFORMED[case]
    msg = _valid(encoding)
    mutate(msg)
    with pytest.raises(CodecError, match=f"^tensor 'w': .*{problem}"):
        decode_tensor(_wire(msg))


@pytest.mark.parametrize("encoding", LOSSY, ids=tensor_pb2.Encoding.Name)
def test_a_lossy_encoding_of_an_integer_tensor_is_malformed(encoding: int) -> None:
    msg = _valid(RAW, torch.int64)
    msg.encoding = encoding
    with pytest.raises(CodecError, match=f"^tensor 'w': {tensor_pb2.Encoding.Name(encoding)} needs a floating dtype"):
        decode_tensor(_wire(msg))


def test_codec_error_is_a_value_error() -> None:
    assert issubclass(CodecError, ValueError)


def test_bool_bytes_other_than_zero_or_one_are_malformed() -> None:
    msg = encode_tensor("flags", torch.tensor([True, False]), RAW)
    msg.data = b"\x01\x02"
    with pytest.raises(CodecError, match="'flags'.*bool"):
        decode_tensor(msg)


@pytest.mark.parametrize(
    ("dtype", "encoding", "mutate"),
    [
        (torch.float32, RAW, lambda msg: setattr(msg, "data", msg.data[:-4] + b"\x00\x00\xc0\x7f")),
        (torch.float16, INT8, lambda msg: setattr(msg, "scale", 1e6)),
        (torch.float32, INT8, lambda msg: setattr(msg, "scale", 3e38)),
        (torch.float32, TOPK, lambda msg: setattr(msg, "data", msg.data[:-4] + b"\x00\x00\x80\x7f")),
        (torch.bfloat16, FP16, lambda msg: setattr(msg, "data", msg.data[:-2] + b"\x00\x7c")),
    ],
)
def test_non_finite_decoded_values_are_rejected_unless_allowed(
    dtype: torch.dtype, encoding: int, mutate: Callable[[tensor_pb2.Tensor], None]
) -> None:
    msg = _valid(encoding, dtype)
    mutate(msg)
    with pytest.raises(CodecError, match="^tensor 'w': decoded values include NaN or infinity"):
        decode_tensor(msg)
    assert not torch.isfinite(decode_tensor(msg, require_finite=False)).all()


@pytest.mark.parametrize("encodings", [(tensor_pb2.ENCODING_RAW,) * 3, (tensor_pb2.ENCODING_RAW, tensor_pb2.ENCODING_INT8_AFFINE,
                                                                  tensor_pb2.ENCODING_TOPK_SPARSE)])
def test_decode_concatenated_equals_the_tensors_decoded_one_by_one(encodings: tuple[int, ...]) -> None:
    generator = torch.Generator().manual_seed(3)
    tensors = [torch.randn(shape, generator=generator) for shape in ((4, 5), (7,), (2, 3, 2))]
    messages = [encode_tensor(f"t{i}", t, e, topk_fraction=0.5) for i, (t, e) in enumerate(zip(tensors, encodings))]
    joined = decode_concatenated(messages, torch.float32)
    assert torch.equal(joined, torch.cat([decode_tensor(m).reshape(-1) for m in messages]))
    joined[0] = 99.0  # a new tensor: it owns its memory, the messages are untouched
    assert decode_tensor(messages[0]).reshape(-1)[0] != 99.0


def test_decode_concatenated_refuses_a_short_tensor_and_a_foreign_dtype() -> None:
    good = encode_tensor("good", torch.ones(3), tensor_pb2.ENCODING_RAW)
    short = encode_tensor("short", torch.ones(4), tensor_pb2.ENCODING_RAW)
    short.data = short.data[:-4]
    with pytest.raises(CodecError, match="'short'.*12 bytes, expected 4 values"):
        decode_concatenated([good, short], torch.float32)
    other = encode_tensor("other", torch.ones(2, dtype=torch.float64), tensor_pb2.ENCODING_RAW)
    with pytest.raises(CodecError, match="'other'.*float64, expected torch.float32"):
        decode_concatenated([good, other], torch.float32)


def test_decode_state_refuses_repeated_and_empty_names() -> None:
    msg = encode_tensor("w", torch.ones(2), RAW)
    with pytest.raises(CodecError, match="'w'.*more than once"):
        decode_state([msg, msg])
    with pytest.raises(CodecError, match="without a name"):
        decode_state([encode_tensor("", torch.ones(2), RAW)])


# --- content hash ----------------------------------------------------------------------------


def _state() -> dict[str, torch.Tensor]:
    generator = torch.Generator().manual_seed(4)
    return {
        "a.weight": torch.randn(4, 3, generator=generator),
        "a.bias": torch.zeros(4),
        "steps": torch.tensor(5),
        "half": torch.randn(2, generator=generator).to(torch.bfloat16),
    }


def test_state_sha256_is_deterministic() -> None:
    state = _state()
    digest = state_sha256(state)
    assert len(digest) == 64 and int(digest, 16) >= 0
    assert state_sha256(state) == digest == state_sha256(_state())
    assert state_sha256(dict(reversed(state.items()))) == digest
    strided = {**state, "a.weight": state["a.weight"].t().contiguous().t().requires_grad_()}
    assert not strided["a.weight"].is_contiguous()
    assert state_sha256(strided) == digest
    assert state_sha256(decode_state(encode_state(state, RAW))) == digest


@pytest.mark.parametrize(
    "change",
    [
        lambda s: s["a.weight"].view(-1)[7].copy_(torch.nextafter(s["a.weight"].view(-1)[7], torch.tensor(math.inf))),
        lambda s: s.__setitem__("a.bias", -s["a.bias"]),  # 0.0 -> -0.0
        lambda s: s.__setitem__("a.weight", s["a.weight"].reshape(3, 4)),
        lambda s: s.__setitem__("a.weight", s["a.weight"].reshape(1, 4, 3)),
        lambda s: s.__setitem__("a.bias", s["a.bias"].double()),
        lambda s: s.__setitem__("steps", s["steps"].int()),
        lambda s: s.__setitem__("b.bias", s.pop("a.bias")),
        lambda s: s.pop("steps"),
        lambda s: s.__setitem__("extra", torch.zeros(0)),
    ],
)
def test_state_sha256_changes_with_any_content(change: Callable[[dict[str, torch.Tensor]], object]) -> None:
    state = _state()
    before = state_sha256(state)
    change(state)
    assert state_sha256(state) != before


def test_state_sha256_frames_names_and_data() -> None:
    one = torch.tensor([1], dtype=torch.uint8)
    assert state_sha256({"ab": one, "c": one}) != state_sha256({"a": one, "bc": one})
    assert state_sha256({"x": torch.tensor([1, 2], dtype=torch.uint8)}) != state_sha256(
        {"x": torch.tensor([1], dtype=torch.uint8), "y": torch.tensor([2], dtype=torch.uint8)}
    )


# --- chunking --------------------------------------------------------------------------------


@pytest.mark.parametrize(("size", "chunk"), [(1, 1), (10, 3), (12, 4), (5, 100), (1000, 1)])
def test_split_bytes_reassembles(size: int, chunk: int) -> None:
    data = bytes(range(256)) * (size // 256) + bytes(range(size % 256))
    chunks = list(split_bytes(data, chunk))
    assert b"".join(chunks) == data
    assert len(chunks) == math.ceil(size / chunk)
    assert all(len(piece) == chunk for piece in chunks[:-1]) and 1 <= len(chunks[-1]) <= chunk


def test_split_bytes_of_nothing_is_one_empty_chunk() -> None:
    assert list(split_bytes(b"", 8)) == [b""]


@pytest.mark.parametrize("chunk", [0, -1])
def test_split_bytes_refuses_a_chunk_size_below_one_at_call_time(chunk: int) -> None:
    with pytest.raises(ValueError, match="chunk_bytes must be >= 1"):
        split_bytes(b"abc", chunk)
