"""Robust aggregation rules: coordinate-wise median and trimmed mean, Krum and Multi-Krum.

A weighted mean follows a single update as far as it pulls; these rules bound what a minority of
hostile vehicles can do to the aggregate. A median or a nearest-neighbour score cannot be
streamed into running sums, so each rule keeps the round's K deltas: K × P values of
:func:`sum_dtype` (P the model's parameter count). Every update counts once, whatever its
``num_examples``: a vehicle declares its own count, up to what it registered (at most
``max_examples_per_client``), so weighting by it would let one vehicle outvote the others.
Clients are told what FedAvg tells them (μ = 0): the rules are about the server side only.
"""

from __future__ import annotations

import math
from abc import abstractmethod
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import torch

from fedvru.server.strategy import AggregationError, Aggregator, FedAvg, State, sum_dtype

COORDINATES_PER_SORT = 1 << 16
"""Coordinates of one tensor sorted at once, which bounds the transient memory of ``result()``."""


class StoredDeltas(Aggregator):
    """Keeps a copy of every delta of the round in ``sum_dtype``: K × P values."""

    def __init__(self, reference: Mapping[str, torch.Tensor]) -> None:
        super().__init__(reference)
        self._layout = {name: (tensor.shape, sum_dtype(tensor.dtype)) for name, tensor in reference.items()}
        self._deltas: list[State] = []

    def _add(self, delta: Mapping[str, torch.Tensor], num_examples: int, local_steps: int | None) -> None:
        for name, (shape, _) in self._layout.items():  # checked here, or a stray shape only fails at the close
            if delta[name].shape != shape:
                raise ValueError(f"delta tensor {name} has shape {tuple(delta[name].shape)}, the model's is {tuple(shape)}")
        self._deltas.append(
            {
                name: delta[name].to(dtype, memory_format=torch.contiguous_format, copy=True)
                for name, (_, dtype) in self._layout.items()
            }
        )


class SortedCoordinates(StoredDeltas):
    """Per coordinate, the mean of the K values once the ``trimmed(K)`` smallest and largest are dropped.

    Values are sorted a block of B = :data:`COORDINATES_PER_SORT` coordinates at a time, so
    ``result()`` adds to the K × P values kept the P of the aggregate and, transiently, 2·K·B
    values and K·B int64 indices. Equal values are interchangeable, so ties need no rule.
    """

    @abstractmethod
    def trimmed(self, count: int) -> int:
        """How many values are dropped from each end of the ``count`` values of a coordinate."""

    def _result(self) -> State:
        drop = self.trimmed(self.num_updates)
        keep = slice(drop, self.num_updates - drop)
        aggregate: State = {}
        for name, (shape, dtype) in self._layout.items():
            columns = [delta[name].view(-1) for delta in self._deltas]
            values = torch.empty(shape.numel(), dtype=dtype)
            for start in range(0, values.numel(), COORDINATES_PER_SORT):
                block = slice(start, start + COORDINATES_PER_SORT)
                ordered = torch.stack([column[block] for column in columns]).sort(dim=0).values
                values[block] = ordered[keep].mean(dim=0)
            aggregate[name] = values.view(shape)
        return aggregate


class CoordinateMedian(SortedCoordinates):
    """The median of each coordinate: the middle value for odd K, the mean of the two middle ones for even K."""

    def trimmed(self, count: int) -> int:
        return (count - 1) // 2


class CoordinateTrimmedMean(SortedCoordinates):
    """The mean of each coordinate without its ⌈β·K⌉ smallest and ⌈β·K⌉ largest values, at most down to the median.

    Rounding up trims at least one value from each end whenever β > 0 and K ≥ 3, and always at
    least the ⌊β·K⌋ hostile updates a fraction β admits; capping at ⌊(K − 1)/2⌋ (the median,
    which still trims ⌊β·K⌋ for β < ½) means no number of updates is ever refused.
    """

    def __init__(self, reference: Mapping[str, torch.Tensor], trim_fraction: float) -> None:
        super().__init__(reference)
        self._trim_fraction = trim_fraction

    def trimmed(self, count: int) -> int:
        # rounded to 9 places first, so that 0.28 × 25 = 7.000000000000001 trims 7, not 8
        return min(math.ceil(round(self._trim_fraction * count, 9)), (count - 1) // 2)


class KrumSelection(StoredDeltas):
    """The mean of the m deltas of lowest Krum score (Blanchard et al., NeurIPS 2017; m = 1 is Krum).

    An update's score is the sum of its squared L2 distances (over all tensors) to its K − f − 2
    nearest other updates; Multi-Krum, as in the paper, scores once and averages the m best,
    unweighted. Equal scores go to the earlier arrival. Each ``add`` computes the new update's
    squared distances to those already held (O(K·P) work, the largest tensor in ``sum_dtype``
    and float64 as transient), so the rule holds K × P values plus K(K − 1)/2 float64 distances,
    and ``result()`` only ranks them (a K × K matrix) and averages the m chosen.
    """

    def __init__(self, reference: Mapping[str, torch.Tensor], byzantine: int, select: int) -> None:
        super().__init__(reference)
        self._byzantine = byzantine
        self._select = select
        self._distances: list[list[float]] = []  # row i: squared distances of update i to updates 0 … i − 1

    @property
    def minimum_updates(self) -> int:
        """K ≥ 2f + 3 for Krum's guarantee, and K ≥ f + m so that m honest updates can be chosen."""
        return max(2 * self._byzantine + 3, self._byzantine + self._select)

    def _add(self, delta: Mapping[str, torch.Tensor], num_examples: int, local_steps: int | None) -> None:
        super()._add(delta, num_examples, local_steps)
        new = self._deltas[-1]
        self._distances.append([_squared_distance(new, held) for held in self._deltas[:-1]])

    def _result(self) -> State:
        count = self.num_updates
        if count < self.minimum_updates:
            raise AggregationError(
                f"Krum with f={self._byzantine} hostile and m={self._select} selected needs at least "
                f"{self.minimum_updates} updates (2f + 3 and f + m), got {count}"
            )
        distances = torch.zeros(count, count, dtype=torch.float64)
        for row, to_earlier in enumerate(self._distances):
            distances[row, :row] = torch.tensor(to_earlier, dtype=torch.float64)
        distances = distances + distances.T
        distances.fill_diagonal_(math.inf)
        scores = distances.topk(count - self._byzantine - 2, dim=1, largest=False).values.sum(dim=1)
        chosen = torch.argsort(scores, stable=True)[: self._select].tolist()
        return {name: torch.stack([self._deltas[index][name] for index in chosen]).mean(dim=0) for name in self._layout}


def _squared_distance(first: State, second: State) -> float:
    """‖first − second‖² over all tensors, each norm taken in float64 so that no bounded update overflows it."""
    return sum(float(torch.linalg.vector_norm(first[name] - second[name], dtype=torch.float64)) ** 2 for name in first)


@dataclass(frozen=True)
class RobustSettings:
    """The parameters of the robust rules; each rule reads its own (ServerConfig documents them)."""

    trim_fraction: float  # β of the trimmed mean, trimmed from each end
    krum_byzantine: int  # f, hostile updates Krum assumes a round may hold
    krum_select: int  # m, updates Multi-Krum averages; 1 is Krum

    def __post_init__(self) -> None:
        if not 0.0 <= self.trim_fraction < 0.5:
            raise ValueError(f"trim_fraction must be in [0, 0.5), got {self.trim_fraction}")
        if self.krum_byzantine < 0 or self.krum_select < 1:
            raise ValueError(f"krum_byzantine must be >= 0 and krum_select >= 1, got {self.krum_byzantine}, {self.krum_select}")


class RobustRule(FedAvg):
    """FedAvg's client settings and server step around an aggregator that is not a weighted mean.

    Every update counts once, whatever its ``num_examples``: the count is the vehicle's own claim.
    """

    def __init__(self, *args: Any, robust: RobustSettings, **kwargs: Any) -> None:
        """``Strategy``'s parameters, and the settings of the robust rules."""
        super().__init__(*args, **kwargs)
        self.robust = robust


class Median(RobustRule):
    """Coordinate-wise median (Yin et al., ICML 2018): tolerates up to ⌊(K − 1)/2⌋ hostile updates of K.

    Memory: K × P values of ``sum_dtype`` (see :class:`SortedCoordinates` for ``result()``'s transient).
    """

    name = "median"

    def aggregator(self, reference: Mapping[str, torch.Tensor]) -> Aggregator:
        return CoordinateMedian(reference)


class TrimmedMean(RobustRule):
    """Coordinate-wise trimmed mean (Yin et al., ICML 2018) with trim fraction β ∈ [0, ½) per end.

    Memory: K × P values of ``sum_dtype``; see :class:`CoordinateTrimmedMean` for how β·K is rounded.
    """

    name = "trimmed-mean"

    def aggregator(self, reference: Mapping[str, torch.Tensor]) -> Aggregator:
        return CoordinateTrimmedMean(reference, self.robust.trim_fraction)


class Krum(RobustRule):
    """Krum and Multi-Krum (Blanchard et al., NeurIPS 2017) for f assumed hostile updates, m averaged.

    Memory: K × P values of ``sum_dtype`` plus K(K − 1)/2 float64 distances, kept current per
    update. A round with fewer than max(2f + 3, f + m) updates fails (:class:`AggregationError`)
    and is retried.
    """

    name = "krum"

    def aggregator(self, reference: Mapping[str, torch.Tensor]) -> Aggregator:
        return KrumSelection(reference, self.robust.krum_byzantine, self.robust.krum_select)


ROBUST_RULES: dict[str, type[RobustRule]] = {rule.name: rule for rule in (Median, TrimmedMean, Krum)}
