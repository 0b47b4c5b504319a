"""Client-level differential privacy: DP-FedAvg's aggregator, adaptive clipping and the accountant.

DP-FedAvg (McMahan et al., "Learning Differentially Private Recurrent Language Models", ICLR
2018): each round's vehicles are a Poisson sample of rate q of the fleet, each update is clipped
to L2 norm C, the clipped updates are summed, Gaussian noise N(0, (zC)²) is added once to the
sum, and the sum is divided by the *expected* count q·N, not the realised one, so that neither
the noise nor the scale reveals who took part. Weights are uniform (one vote per vehicle): an
example-weighted mean would let a vehicle with many examples move the model by more than C, so
FedAvg and FedProx run as the unweighted mean of clipped deltas; FedProx keeps its proximal term
on the vehicles. The accountant is Google's ``dp-accounting`` (RDP): the event of a round is
``PoissonSampledDpEvent(q, GaussianDpEvent(z))``, composed over the committed rounds.

Trust modes. *central*: the server is trusted with individual updates; vehicles clip (C travels
in the round config), the server clips again whatever they did and adds the noise. *distributed*:
the server is honest but curious, vehicles are honest; each sampled vehicle clips and adds
N(0, (zC)²/Q) per coordinate itself, Q = ``min_fit_results``, so any sum of at least Q updates - the
only sums the server commits - carries noise of standard deviation at least zC. The server cannot
clip noised updates again; it trusts the vehicles' clipping.

Nothing here knows the transport; the round driver calls it.
"""

from __future__ import annotations

import base64
import functools
import json
import logging
import math
import secrets
from collections import Counter
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, replace

import torch

from fedvru.common.training.privacy import clip_update, l2_norm, noise_like
from fedvru.server.config import DpAccountantName, DpMode, ServerConfig
from fedvru.server.strategy import Aggregator, ClientFitSettings, State, sum_dtype

# A vehicle that clipped sends a norm of C up to float rounding; one whose update was smaller
# sends less. Andrew et al.'s bit "norm <= C" is read as "norm below C by more than rounding".
CLIPPED_RELATIVE_TOLERANCE = 1e-4
# Andrew et al. (2021, section 3) take the noise of the clipped count as 1/20 of the expected count.
COUNT_NOISE_FRACTION = 1.0 / 20.0

# Round stats the driver persists with every fit phase under DP (their names in history.json).
STAT_SAMPLING_RATE = "dp_sampling_rate"
STAT_NOISE_MULTIPLIER = "dp_noise_multiplier"
STAT_CLIP_NORM = "dp_clip_norm"
STAT_EXPECTED_COUNT = "dp_expected_count"
STAT_EPSILON = "epsilon"
STAT_WITHIN_CLIP = "dp_within_clip_fraction"


@dataclass(frozen=True)
class PrivacySettings:
    """The federation's DP parameters (``ServerConfig.dp_*``)."""

    noise_multiplier: float  # z
    clip_norm: float  # C of round 1 (all rounds without adaptive clipping)
    delta: float
    target_epsilon: float | None
    mode: DpMode
    sampling_rate: float  # q, the probability that a connected vehicle is sampled in a round
    quorum: int  # min_fit_results: the fewest updates a committed sum holds
    adaptive_clipping: bool = False
    target_quantile: float = 0.5  # γ
    clip_learning_rate: float = 0.2  # η_C
    accountant: DpAccountantName = "rdp"

    def __post_init__(self) -> None:
        if not (math.isfinite(self.noise_multiplier) and self.noise_multiplier > 0):
            raise ValueError(f"noise_multiplier must be finite and > 0, got {self.noise_multiplier}")
        if not (math.isfinite(self.clip_norm) and self.clip_norm > 0):
            raise ValueError(f"clip_norm must be finite and > 0, got {self.clip_norm}")
        if not 0 < self.delta < 1:
            raise ValueError(f"delta must be in (0, 1), got {self.delta}")
        if not 0 < self.sampling_rate <= 1:
            raise ValueError(f"sampling_rate must be in (0, 1], got {self.sampling_rate}")
        if self.adaptive_clipping and self.mode != "central":
            raise ValueError("adaptive clipping needs the central mode: the server must see whether each update was clipped")


@dataclass(frozen=True)
class RoundPrivacy:
    """One committed round as the accountant sees it: Poisson rate q, noise multiplier z."""

    sampling_rate: float
    noise_multiplier: float


def epsilon_spent(rounds: Sequence[RoundPrivacy], delta: float, accountant: DpAccountantName = "rdp") -> float:
    """ε(δ) of the composition of ``rounds`` by ``dp-accounting``'s RDP or PLD accountant; 0 for none."""
    counts = Counter(rounds)
    return _epsilon(tuple(sorted((r.sampling_rate, r.noise_multiplier, n) for r, n in counts.items())), delta, accountant)


class _NonConvergedOrderFilter(logging.Filter):
    """Drops dp-accounting's warning for an RDP order whose series did not converge (small orders at large q).

    The accountant leaves such an order out of the minimum over orders, so the bound stays valid;
    logged once per order per call, the warnings would bury the round log.
    """

    def filter(self, record: logging.LogRecord) -> bool:
        return "failed to converge" not in record.getMessage()


logging.getLogger("absl").addFilter(_NonConvergedOrderFilter())


@functools.lru_cache(maxsize=256)
def _epsilon(groups: tuple[tuple[float, float, int], ...], delta: float, accountant_name: DpAccountantName) -> float:
    if not groups:
        return 0.0
    # Imported here: dp-accounting pulls in SciPy's signal and stats packages (over a second of a server's
    # start-up), and a federation without DP never needs them.
    import dp_accounting
    from dp_accounting import pld, rdp

    event = dp_accounting.ComposedDpEvent(
        [
            dp_accounting.SelfComposedDpEvent(dp_accounting.PoissonSampledDpEvent(q, dp_accounting.GaussianDpEvent(z)), n)
            for q, z, n in groups
        ]
    )
    accountant = rdp.RdpAccountant() if accountant_name == "rdp" else pld.PLDAccountant()
    accountant.compose(event)
    return float(accountant.get_epsilon(delta))


class DpAggregator(Aggregator):
    """Σ clip(Δᵢ) + N(0, σ²) over the fixed expected count, from a running sum: one model's worth of memory.

    ``server_clips`` (central mode) clips every update to ``clip_norm`` whatever the vehicle
    did; ``noise_stddev`` is σ of the noise added once to the sum (0 in distributed mode, where
    the vehicles added it). ``within_clip`` counts updates whose norm was below ``clip_norm``
    (adaptive clipping's b). Weights are uniform: ``num_examples`` only counts examples.
    """

    def __init__(
        self,
        reference: Mapping[str, torch.Tensor],
        *,
        clip_norm: float,
        expected_count: float,
        noise_stddev: float,
        server_clips: bool,
        generator: torch.Generator,
    ) -> None:
        super().__init__(reference)
        if expected_count <= 0:
            raise ValueError(f"expected_count must be > 0, got {expected_count}")
        self.clip_norm = clip_norm
        self.expected_count = expected_count
        self.noise_stddev = noise_stddev
        self._server_clips = server_clips
        self._generator = generator
        self._sum: State = {name: torch.zeros_like(t, dtype=sum_dtype(t.dtype)) for name, t in reference.items()}
        self._noised: State | None = None
        self.within_clip = 0

    def _add(self, delta: Mapping[str, torch.Tensor], num_examples: int, local_steps: int | None) -> None:
        if self._server_clips:
            delta, norm = clip_update(delta, self.clip_norm)
        else:
            norm = l2_norm(delta)
        if norm < self.clip_norm * (1.0 - CLIPPED_RELATIVE_TOLERANCE):
            self.within_clip += 1
        for name, total in self._sum.items():
            total.add_(delta[name])

    def _result(self) -> State:
        if self._noised is None:  # the noise is drawn once, however often the result is read
            self._noised = {
                name: (total + noise_like(total, self.noise_stddev, self._generator)) / self.expected_count
                if self.noise_stddev > 0
                else total / self.expected_count
                for name, total in self._sum.items()
            }
        return {name: t.clone() for name, t in self._noised.items()}


@dataclass(frozen=True)
class RoundPlan:
    """What a round under DP will be, fixed when it opens and persisted in its stats."""

    sampling_rate: float
    noise_multiplier: float
    clip_norm: float
    expected_count: float
    epsilon_if_committed: float

    def stats(self) -> dict[str, float]:
        return {
            STAT_SAMPLING_RATE: self.sampling_rate,
            STAT_NOISE_MULTIPLIER: self.noise_multiplier,
            STAT_CLIP_NORM: self.clip_norm,
            STAT_EXPECTED_COUNT: self.expected_count,
        }


class PrivacyMechanism:
    """The federation's DP state: the spent rounds, the (adaptive) clip norm and the noise generator.

    Built from the store (the stats of committed rounds and the state committed with the last
    model), so a restarted server neither forgets spent budget nor draws the committed rounds'
    noise again. The generator is seeded from the operating system's entropy when the federation
    starts: noise anyone could predict would protect nothing.
    """

    def __init__(self, settings: PrivacySettings, committed_stats: Iterable[Mapping[str, object]], state_json: str | None) -> None:
        self.settings = settings
        self._ledger = [
            RoundPrivacy(float(s[STAT_SAMPLING_RATE]), float(s[STAT_NOISE_MULTIPLIER]))  # type: ignore[arg-type]
            for s in committed_stats
            if STAT_NOISE_MULTIPLIER in s
        ]
        self._generator = torch.Generator()
        if state_json is None:
            self._generator.manual_seed(secrets.randbits(63))
            self.clip_norm = settings.clip_norm
        else:
            state = json.loads(state_json)
            self._generator.set_state(torch.frombuffer(bytearray(base64.b64decode(state["noise_generator"])), dtype=torch.uint8))
            # the adapted C carries on; a fixed C is the configured one
            self.clip_norm = float(state["clip_norm"]) if settings.adaptive_clipping else settings.clip_norm
        self.epsilon = epsilon_spent(self._ledger, settings.delta, settings.accountant)

    @property
    def rounds_spent(self) -> int:
        return len(self._ledger)

    def state_json(self) -> str:
        """What a commit persists next to the model: the generator's state and the next round's clip norm."""
        generator_state = base64.b64encode(self._generator.get_state().numpy().tobytes()).decode("ascii")
        return json.dumps({"noise_generator": generator_state, "clip_norm": self.clip_norm})

    def _count_noise_stddev(self, expected_count: float) -> float:
        return COUNT_NOISE_FRACTION * expected_count

    def _sum_noise_multiplier(self, expected_count: float) -> float:
        """z for the sum; with adaptive clipping z_Δ = (z⁻² − (2σ_b)⁻²)^(-1/2), so sum and count together cost z (Andrew et al., Thm. 1)."""
        z = self.settings.noise_multiplier
        if not self.settings.adaptive_clipping:
            return z
        return (z**-2 - (2 * self._count_noise_stddev(expected_count)) ** -2) ** -0.5

    def plan(self, fleet_size: int) -> RoundPlan | str:
        """The next round's plan for ``fleet_size`` connected vehicles, or why no round may open."""
        s = self.settings
        expected_count = s.sampling_rate * fleet_size
        if s.adaptive_clipping and 2 * self._count_noise_stddev(expected_count) <= s.noise_multiplier:
            return (
                f"adaptive clipping with noise multiplier {s.noise_multiplier} needs more than "
                f"{s.noise_multiplier / (2 * COUNT_NOISE_FRACTION):.0f} expected vehicles per round, "
                f"the fleet of {fleet_size} gives {expected_count:.1f}"
            )
        epsilon = epsilon_spent([*self._ledger, RoundPrivacy(s.sampling_rate, s.noise_multiplier)], s.delta, s.accountant)
        if s.target_epsilon is not None and epsilon > s.target_epsilon:
            return (
                f"the privacy budget is spent: another round would raise epsilon from {self.epsilon:.3f} to {epsilon:.3f} "
                f"(delta {s.delta:g}) over dp_target_epsilon {s.target_epsilon:g} after {self.rounds_spent} round(s)"
            )
        return RoundPlan(s.sampling_rate, s.noise_multiplier, self.clip_norm, expected_count, epsilon)

    def fit_settings(self, settings: ClientFitSettings, stats: Mapping[str, object]) -> ClientFitSettings:
        """The vehicles' settings of a round: clip to its C, and in distributed mode add N(0, (zC)²/Q)."""
        clip_norm = float(stats[STAT_CLIP_NORM])  # type: ignore[arg-type]
        noise_stddev = (
            self.settings.noise_multiplier * clip_norm / math.sqrt(self.settings.quorum) if self.settings.mode == "distributed" else 0.0
        )
        return replace(settings, dp_clip_norm=clip_norm, dp_noise_stddev=noise_stddev)

    def aggregator(self, reference: Mapping[str, torch.Tensor], stats: Mapping[str, object]) -> DpAggregator:
        """A round's aggregator from the plan its stats hold (also after a restart)."""
        clip_norm = float(stats[STAT_CLIP_NORM])  # type: ignore[arg-type]
        expected_count = float(stats[STAT_EXPECTED_COUNT])  # type: ignore[arg-type]
        central = self.settings.mode == "central"
        return DpAggregator(
            reference,
            clip_norm=clip_norm,
            expected_count=expected_count,
            noise_stddev=self._sum_noise_multiplier(expected_count) * clip_norm if central else 0.0,
            server_clips=central,
            generator=self._generator,
        )

    def spend(self, aggregator: DpAggregator) -> dict[str, float]:
        """Account a round whose noised aggregate is about to be committed; returns its stats.

        With adaptive clipping, C ← C·exp(−η_C(b̄ − γ)) with b̄ the noised fraction of the
        expected vehicles whose update was within C (Andrew et al., "Differentially Private
        Learning with Adaptive Clipping", NeurIPS 2021).
        """
        s = self.settings
        self._ledger.append(RoundPrivacy(s.sampling_rate, s.noise_multiplier))
        self.epsilon = epsilon_spent(self._ledger, s.delta, s.accountant)
        stats = {STAT_EPSILON: self.epsilon}
        if s.adaptive_clipping:
            noise = float(torch.randn((), generator=self._generator, dtype=torch.float64))
            within = (aggregator.within_clip + noise * self._count_noise_stddev(aggregator.expected_count)) / aggregator.expected_count
            self.clip_norm = aggregator.clip_norm * math.exp(-s.clip_learning_rate * (within - s.target_quantile))
            stats[STAT_WITHIN_CLIP] = within
        return stats


# ‖N(0, σ²I_d)‖ ≤ σ(√d + t) except with probability exp(−t²/2) (Gaussian concentration of a
# 1-Lipschitz function): t = 6.5 leaves one honest update in 10^9 above the bound.
_NOISE_NORM_TAIL = 6.5


def distributed_update_norm_bound(settings: PrivacySettings, parameter_count: int) -> float:
    """The L2 norm a vehicle's clipped and noised update (distributed mode) stays under: C + zC/√Q·(√d + 6.5).

    The server's ``max_update_l2_norm`` check sees the noised update; below this bound it would
    refuse honest vehicles.
    """
    noise_stddev = settings.noise_multiplier * settings.clip_norm / math.sqrt(settings.quorum)
    return settings.clip_norm + noise_stddev * (math.sqrt(parameter_count) + _NOISE_NORM_TAIL)


def privacy_settings(config: ServerConfig) -> PrivacySettings | None:
    """The run's DP settings; None when ``dp_noise_multiplier`` is 0 (DP off: nothing of this module runs)."""
    if config.dp_noise_multiplier == 0:
        return None
    return PrivacySettings(
        noise_multiplier=config.dp_noise_multiplier,
        clip_norm=config.dp_clip_norm,
        delta=config.dp_delta,
        target_epsilon=config.dp_target_epsilon,
        mode=config.dp_mode,
        sampling_rate=config.fraction_fit,
        quorum=config.min_fit_results,
        adaptive_clipping=config.dp_adaptive_clipping,
        target_quantile=config.dp_clip_target_quantile,
        clip_learning_rate=config.dp_clip_learning_rate,
        accountant=config.dp_accountant,
    )
