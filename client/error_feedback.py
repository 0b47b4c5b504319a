"""Top-k error feedback: what top-k leaves out of one delta goes into the vehicle's next one.

A top-k update drops all but the largest values of each tensor; sent alone, the dropped
progress is lost for good and training stalls at small ``topk_fraction``. With error feedback
(Stich et al., NeurIPS 2018, "Sparsified SGD with memory"; Karimireddy et al., ICML 2019,
"Error feedback fixes SignSGD") the vehicle keeps the residual e ← (Δ + e) − topk(Δ + e) and
adds it to its next delta, so the sum of what it sent plus its residual is the sum of its true
deltas: progress arrives late instead of never. The residual is the vehicle's alone: it is
never sent and lives in memory only (a restarted vehicle starts without one).

Which residual a delta carries depends on the model version it was trained from (``v``),
against the version of the vehicle's last top-k delta (``v_r``):

* ``v > v_r``: the residual left out of that delta, however many versions other vehicles
  committed meanwhile (with client sampling a vehicle skips rounds; its unsent progress stays
  its own).
* ``v == v_r``: the attempt on ``v_r`` committed nothing (every commit makes a new version), so
  that delta was never applied: the delta carries the residual that attempt started from.
* ``v < v_r``: another model history (a server started over): the residual is dropped.

An upload the server refuses is lost like any refused update; the residual it carried is kept.
A delta whose tensors differ from the residual's (another model), or a task that is not a top-k
delta with error feedback, drops the residual.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import torch

from fedvru.common.codec import decode_state, encode_state
from fedvru.proto import tensor_pb2

State = dict[str, torch.Tensor]


@dataclass(frozen=True)
class _Residual:
    base_version: int  # the model version of the delta it was left out of
    carried_in: State  # the residual that delta started from
    left_out: State  # what top-k left out of that delta plus ``carried_in``


class TopkErrorFeedback:
    """One vehicle's residual: turns its deltas into top-k messages that carry what earlier ones left out."""

    def __init__(self) -> None:
        self._last: _Residual | None = None

    def residual(self, base_version: int, delta: Mapping[str, torch.Tensor]) -> State:
        """The residual a delta trained from model ``base_version`` carries (zeros if none applies)."""
        last = self._last
        layout = {name: (t.shape, t.dtype) for name, t in delta.items() if t.is_floating_point()}
        if last is not None and base_version >= last.base_version:
            kept = last.left_out if base_version > last.base_version else last.carried_in
            if {name: (t.shape, t.dtype) for name, t in kept.items()} == layout:
                return {name: tensor.clone() for name, tensor in kept.items()}
        return {name: torch.zeros(shape, dtype=dtype) for name, (shape, dtype) in layout.items()}

    def encode(
        self, delta: Mapping[str, torch.Tensor], base_version: int, topk_fraction: float, topk_dense_max_values: int = 0
    ) -> list[tensor_pb2.Tensor]:
        """Top-k messages of ``delta`` plus its residual; what they leave out becomes the next residual.

        Tensors of at most ``topk_dense_max_values`` values go whole (``encode_state``): nothing of them is left out.
        """
        carried = self.residual(base_version, delta)
        corrected = {name: tensor + carried[name] if name in carried else tensor for name, tensor in delta.items()}
        messages = encode_state(
            corrected, tensor_pb2.ENCODING_TOPK_SPARSE, topk_fraction=topk_fraction, topk_dense_max_values=topk_dense_max_values
        )
        sent = decode_state(messages)
        left_out = {name: corrected[name] - sent[name] for name in carried}
        self._last = _Residual(base_version, carried, left_out)
        return messages

    def refused(self) -> None:
        """The server refused the last delta: nothing of it was applied, so the residual it carried stays."""
        if self._last is not None:
            self._last = _Residual(self._last.base_version, self._last.carried_in, self._last.carried_in)

    def reset(self) -> None:
        """Drop the residual (the round's update is not a top-k delta with error feedback)."""
        self._last = None
