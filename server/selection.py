"""Client sampling for partial participation: pure and reproducible from the run's seed."""

from __future__ import annotations

import math
import random
from collections.abc import Sequence
from dataclasses import dataclass


@dataclass(frozen=True)
class Selection:
    """Who is asked in a round, and how many results close it early."""

    client_ids: tuple[str, ...]
    results_wanted: int


def target_count(available: int, fraction: float, minimum: int) -> int:
    """``max(minimum, ceil(fraction × available))``, never more than is available."""
    return min(available, max(minimum, math.ceil(fraction * available)))


def sample_clients(
    available_ids: Sequence[str],
    *,
    fraction: float,
    minimum: int,
    over_selection: float,
    seed: int,
    round_number: int,
    attempt: int,
    phase: str,
) -> Selection:
    """Sample ``target × over_selection`` clients; the round keeps the first ``target`` results.

    The RNG is seeded from (seed, round, attempt, phase) and the ids are sorted first, so a restarted
    server and an in-process run draw the same clients; the process-global RNG is never used.
    """
    ordered = sorted(set(available_ids))
    wanted = target_count(len(ordered), fraction, minimum)
    asked = min(len(ordered), math.ceil(wanted * over_selection))
    rng = random.Random(f"fedvru-selection:{seed}:{round_number}:{attempt}:{phase}")
    return Selection(client_ids=tuple(sorted(rng.sample(ordered, asked))), results_wanted=wanted)



def poisson_sample(available_ids: Sequence[str], *, rate: float) -> Selection:
    """Each client independently with probability ``rate``: the Poisson sampling DP-FedAvg's accountant assumes.

    No minimum and no over-selection (either would change who is sampled with what
    probability); the round waits for every sampled client until its deadline. The draw uses
    the operating system's entropy, not the run's seed: the amplification by sampling that the
    accountant counts on holds only against whoever cannot tell who was sampled. A restarted
    server does not draw again: the open round's tasks are in the store.
    """
    rng = random.SystemRandom()
    chosen = tuple(cid for cid in sorted(set(available_ids)) if rng.random() < rate)
    return Selection(client_ids=chosen, results_wanted=len(chosen))
