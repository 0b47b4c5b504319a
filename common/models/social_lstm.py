"""Social-LSTM and its seed-comparison baselines (Alahi et al., "Social LSTM", CVPR 2016).

One LSTM per agent with shared weights reads the agent's track step by step and outputs a
bivariate Gaussian over its next step, trained by negative log-likelihood. The three variants
of the paper differ only in what each agent learns about its neighbours (the agents of the same
window) at every step, so they share :class:`GaussianLstm` and differ in the pooling:

* ``slstm`` (:class:`SocialLstm`): the social tensor, neighbours' previous hidden states summed
  into a G×G grid around the agent;
* ``olstm`` (:class:`OccupancyLstm`): the occupancy grid, the number of neighbours per cell;
* ``vlstm`` (:class:`VanillaLstm`): nothing.

``cv`` (:class:`ConstantVelocity`) is the parameter-free baseline that outperforms them on
ETH/UCY (Schöller et al., "What the Constant Velocity Model Can Teach Us About Pedestrian Motion
Prediction", RA-L 2020). ``slstm-residual-cv`` (:class:`ResidualSocialLstm`) is the Social-LSTM
built to improve on it: the same cell and social tensor, predicting the correction to constant
velocity in each agent's heading frame and trained on the displacement error of its mean rollout.

Pooling is vectorised over every agent of a batch: the neighbour pairs are listed once per batch,
and each step assigns all pairs to cells and scatter-adds them in one ``index_add``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from fedvru.common.training.metrics import displacement_errors
from fedvru.common.models.registry import TrajectoryBatch, TrajectoryModel, collate_windows, register_model
from fedvru.common.data.windows import OBS_LEN, PRED_LEN, SEQ_LEN, SceneWindow

# Clamps of the Gaussian head keep the NLL and its gradient finite whatever the weights do:
# sigma in [0.9 mm, 150 m], |rho| <= tanh(5) = 0.99991.
LOG_SIGMA_MIN = -7.0
LOG_SIGMA_MAX = 5.0
CORRELATION_LOGIT_MAX = 5.0
GAUSSIAN_PARAMS = 5  # mu_x, mu_y, log sigma_x, log sigma_y, atanh rho
_LOG_2PI = math.log(2 * math.pi)
_LOG_2 = math.log(2.0)


@dataclass(frozen=True)
class BivariateGaussian:
    """Bivariate normals with the correlation given by its logit ``r`` (``rho = tanh r``).

    Keeping ``r`` rather than ``rho`` lets ``log(1 - rho^2) = -2 log cosh r`` and
    ``1 / sqrt(1 - rho^2) = cosh r`` be computed exactly, even where ``rho`` rounds to ±1.
    """

    mean: Tensor  # (..., 2)
    log_sigma: Tensor  # (..., 2)
    correlation_logit: Tensor  # (...)

    @classmethod
    def from_raw(cls, raw: Tensor) -> BivariateGaussian:
        """Parse a head output ``(..., 5)``, clamping scales and correlation into their safe ranges."""
        return cls(
            mean=raw[..., :2],
            log_sigma=raw[..., 2:4].clamp(LOG_SIGMA_MIN, LOG_SIGMA_MAX),
            correlation_logit=raw[..., 4].clamp(-CORRELATION_LOGIT_MAX, CORRELATION_LOGIT_MAX),
        )

    @property
    def correlation(self) -> Tensor:
        return torch.tanh(self.correlation_logit)

    def _log_cosh_correlation_logit(self) -> Tensor:
        logit = self.correlation_logit
        return torch.logaddexp(logit, -logit) - _LOG_2

    def log_prob(self, value: Tensor) -> Tensor:
        """Closed-form log-density of ``value`` (..., 2) after whitening.

        With ``u = dx/sx`` and ``v = (dy/sy - rho u) cosh r``:
        ``log p = -log 2pi - log sx - log sy + log cosh r - (u^2 + v^2) / 2``.
        """
        standardized = (value - self.mean) * torch.exp(-self.log_sigma)
        u, w = standardized.unbind(-1)
        v = (w - self.correlation * u) * torch.cosh(self.correlation_logit)
        return (
            -_LOG_2PI
            - self.log_sigma.sum(-1)
            + self._log_cosh_correlation_logit()
            - 0.5 * (u.square() + v.square())
        )

    def sample(self, generator: torch.Generator | None) -> Tensor:
        """One draw per distribution: ``x = mu + sigma * (e1, rho e1 + sqrt(1 - rho^2) e2)``."""
        noise = torch.randn(self.mean.shape, generator=generator, dtype=self.mean.dtype)
        e1, e2 = noise.unbind(-1)
        correlated = torch.stack([e1, self.correlation * e1 + e2 / torch.cosh(self.correlation_logit)], -1)
        return self.mean + torch.exp(self.log_sigma) * correlated


def neighbour_pairs(window_index: Tensor) -> Tensor:
    """``(2, P)`` (agent, neighbour) index pairs of all distinct agents sharing a window."""
    same_window = window_index[:, None] == window_index[None, :]
    same_window.fill_diagonal_(False)
    return torch.stack(torch.nonzero(same_window, as_tuple=True))


# Below one centimetre per step (2.5 cm/s) a last step is noise, not a heading: such agents keep the world axes.
HEADING_MIN_STEP_M = 0.01


def heading_rotations(observed_m: Tensor) -> Tensor:
    """``(A, 2, 2)`` rotations ``R`` taking each agent's heading frame to the world: ``R e_x`` is along its last step.

    The heading frame makes a forecaster invariant to the direction of travel, so it learns one
    "walking forwards" instead of every compass direction (as e.g. Trajectron++ and SR-LSTM
    preprocess). Agents whose last step is shorter than :data:`HEADING_MIN_STEP_M` get the identity.
    """
    step_m = (observed_m[:, -1] - observed_m[:, -2]).detach()
    length_m = step_m.norm(dim=-1, keepdim=True)
    direction = torch.where(
        length_m > HEADING_MIN_STEP_M, step_m / length_m.clamp_min(HEADING_MIN_STEP_M), step_m.new_tensor([1.0, 0.0])
    )
    cos, sin = direction.unbind(-1)
    return torch.stack([torch.stack([cos, -sin], -1), torch.stack([sin, cos], -1)], -2)


def to_heading_frame(vectors_m: Tensor, rotation: Tensor) -> Tensor:
    """World vectors ``(A, ..., 2)`` in each agent's heading frame: ``R^T v`` with ``rotation`` (A, 2, 2)."""
    return torch.einsum("aji,a...j->a...i", rotation, vectors_m)


def from_heading_frame(vectors_m: Tensor, rotation: Tensor) -> Tensor:
    """Heading-frame vectors ``(A, ..., 2)`` back in the world: ``R v``."""
    return torch.einsum("aij,a...j->a...i", rotation, vectors_m)


class GridPooling(nn.Module):
    """What an agent sees of its neighbours: a ``grid_size``² grid, side ``neighborhood_m``, centred on it.

    A neighbour at offset ``(dx, dy)`` falls in cell ``(floor((dx + N/2) / c), floor((dy + N/2) / c))``
    with ``c = N / G``: cells are half-open, so a neighbour on the grid's lower/left border is
    inside and one on its upper/right border is outside. Subclasses say what a cell holds; the
    pooled tensor is embedded by ``ReLU(W_a P)`` (Alahi et al., eq. 3).
    """

    def __init__(self, *, grid_size: int, neighborhood_m: float, hidden_dim: int, embedding_dim: int) -> None:
        super().__init__()
        if grid_size < 1 or neighborhood_m <= 0:
            raise ValueError(f"need grid_size >= 1 and neighborhood_m > 0, got {grid_size} and {neighborhood_m}")
        self.grid_size = grid_size
        self.neighborhood_m = neighborhood_m
        self.embedding = nn.Sequential(nn.Linear(self.pooled_dim(hidden_dim), embedding_dim), nn.ReLU())

    @property
    def num_cells(self) -> int:
        return self.grid_size**2

    def pooled_dim(self, hidden_dim: int) -> int:  # pragma: no cover - abstract
        raise NotImplementedError

    def pool(
        self, hidden: Tensor, pairs: Tensor, positions_m: Tensor, rotation: Tensor | None = None
    ) -> Tensor:  # pragma: no cover - abstract
        """``(A, pooled_dim)`` grid of every agent at ``positions_m`` (A, 2), from neighbours' ``hidden`` (A, H).

        ``rotation`` (A, 2, 2), if given, turns each agent's grid with its heading frame (see
        :func:`heading_rotations`); without it grids are aligned with the world axes.
        """
        raise NotImplementedError

    def forward(self, hidden: Tensor, pairs: Tensor, positions_m: Tensor, rotation: Tensor | None = None) -> Tensor:
        return self.embedding(self.pool(hidden, pairs, positions_m, rotation))

    def assign(self, pairs: Tensor, positions_m: Tensor, rotation: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """For the pairs whose neighbour lies in the agent's grid: flat ``agent * G² + cell`` and the neighbour."""
        agent, neighbour = pairs
        offset_m = positions_m[neighbour] - positions_m[agent]
        if rotation is not None:
            offset_m = to_heading_frame(offset_m, rotation[agent])
        cell_m = self.neighborhood_m / self.grid_size
        cell_xy = torch.floor((offset_m + self.neighborhood_m / 2) / cell_m)
        inside = ((cell_xy >= 0) & (cell_xy < self.grid_size)).all(-1)
        cell_xy = cell_xy[inside].long()
        target = agent[inside] * self.num_cells + cell_xy[:, 0] * self.grid_size + cell_xy[:, 1]
        return target, neighbour[inside]


class SocialPooling(GridPooling):
    """The social tensor of Social-LSTM: each cell sums the neighbours' hidden states, ``(A, G² * H)``."""

    def pooled_dim(self, hidden_dim: int) -> int:
        return self.num_cells * hidden_dim

    def pool(self, hidden: Tensor, pairs: Tensor, positions_m: Tensor, rotation: Tensor | None = None) -> Tensor:
        target, neighbour = self.assign(pairs, positions_m, rotation)
        num_agents, hidden_dim = hidden.shape
        pooled = hidden.new_zeros(num_agents * self.num_cells, hidden_dim).index_add_(0, target, hidden[neighbour])
        return pooled.reshape(num_agents, self.num_cells * hidden_dim)


class OccupancyPooling(GridPooling):
    """The occupancy grid of O-LSTM: each cell counts the neighbours in it, ``(A, G²)``."""

    def pooled_dim(self, hidden_dim: int) -> int:
        return self.num_cells

    def pool(self, hidden: Tensor, pairs: Tensor, positions_m: Tensor, rotation: Tensor | None = None) -> Tensor:
        target, _ = self.assign(pairs, positions_m, rotation)
        num_agents = hidden.shape[0]
        counts = torch.bincount(target, minlength=num_agents * self.num_cells)
        return counts.to(hidden.dtype).reshape(num_agents, self.num_cells)


def rotate_and_mirror(positions_m: Tensor, window_index: Tensor, generator: torch.Generator) -> Tensor:
    """Rotate each window's positions ``(A, T, 2)`` by a uniform random angle and mirror half of them.

    One transform per window keeps the agents' relative layout, which the pooling reads, rigid.
    """
    num_windows = int(window_index.max()) + 1
    angle_rad = torch.rand(num_windows, generator=generator) * (2 * math.pi)
    mirror = torch.where(torch.rand(num_windows, generator=generator) < 0.5, -1.0, 1.0)
    cos, sin = torch.cos(angle_rad), torch.sin(angle_rad)
    # Mirror y first (diag(1, m)), then rotate: [[cos, -m sin], [sin, m cos]].
    transform = torch.stack([torch.stack([cos, -mirror * sin], -1), torch.stack([sin, mirror * cos], -1)], -2)
    return torch.einsum("aij,atj->ati", transform.to(positions_m.dtype)[window_index], positions_m)


def scale_and_reverse(
    positions_m: Tensor, window_index: Tensor, generator: torch.Generator, *, scale_jitter: float, time_reversal: bool
) -> Tensor:
    """Scale each window's positions ``(A, T, 2)`` by a factor uniform in ``[1 - scale_jitter, 1 + scale_jitter]``
    and, with ``time_reversal``, play half of the windows backwards.

    What the heading frame of :class:`ResidualSocialLstm` leaves for augmentation to add: a rotation
    and (nearly) a mirror change nothing in that frame, a scale changes every speed and spacing of a
    window alike (walkers faster or slower than the training scenes'), and a window played backwards
    is another plausible crowd (the observed steps become the reversed future). One draw per window
    keeps its agents' layout consistent, as the pooling reads it. Nothing is drawn for a disabled
    part, so enabling one leaves the other's draws as they were.
    """
    num_windows = int(window_index.max()) + 1
    if scale_jitter > 0:
        scale = 1.0 + scale_jitter * (2.0 * torch.rand(num_windows, generator=generator) - 1.0)
        positions_m = positions_m * scale.to(positions_m.dtype)[window_index, None, None]
    if time_reversal:
        backwards = (torch.rand(num_windows, generator=generator) < 0.5)[window_index]
        positions_m = torch.where(backwards[:, None, None], positions_m.flip(1), positions_m)
    return positions_m


def add_observation_noise(
    observed_m: Tensor, window_index: Tensor, generator: torch.Generator, *, max_std_m: float
) -> Tensor:
    """Observed positions ``(A, OBS_LEN, 2)`` plus Gaussian noise whose std is drawn per window, uniform in
    ``[0, max_std_m]``; the future stays clean, so the model learns to forecast the true path from jittery tracks.

    Why: annotation (and tracking) noise differs by scene — ETH and HOTEL's tracks are jittier than
    UNIV's and ZARA's — so a model trained mostly on smooth scenes takes a jittery last step at face
    value. One std per window, from clean to ``max_std_m``, lets the model read the noise level off the
    window itself.
    """
    num_windows = int(window_index.max()) + 1
    std_m = max_std_m * torch.rand(num_windows, generator=generator)
    noise_m = torch.randn(observed_m.shape, generator=generator) * std_m[window_index, None, None]
    return observed_m + noise_m.to(observed_m.dtype)


Draw = Callable[[BivariateGaussian], Tensor]


class GaussianLstm(TrajectoryModel):
    """The Social-LSTM family: a shared LSTMCell, a Gaussian head and an optional neighbourhood pooling.

    At step ``t`` the cell reads ``[ReLU(W_e x_t), ReLU(W_a P_t)]``, where ``x_t`` is the step
    (``relative``) or the offset from the last observed position, and ``P_t`` pools the neighbours
    at their positions at ``t`` with the hidden states of ``t - 1`` (Alahi et al., eq. 1-3). The
    NLL is taken over the ``PRED_LEN`` predicted steps under teacher forcing, as in the original
    training; forecasts feed the mean (``forward``) or a sample (``sample``) back as the next input.
    ``augment`` rotates and mirrors training windows with a generator owned by the model and seeded
    by ``seed``, so training never touches the process-global RNG and a rebuilt model repeats it.
    """

    def __init__(
        self,
        *,
        pooling: GridPooling | None,
        embedding_dim: int,
        hidden_dim: int,
        relative: bool,
        augment: bool,
        seed: int,
    ) -> None:
        super().__init__()
        self.pooling = pooling
        self.relative = relative
        self.augment = augment
        self.hidden_dim = hidden_dim
        self.input_embedding = nn.Sequential(nn.Linear(2, embedding_dim), nn.ReLU())
        self.cell = nn.LSTMCell(embedding_dim * (1 if pooling is None else 2), hidden_dim)
        self.head = nn.Linear(hidden_dim, GAUSSIAN_PARAMS)
        self.augment_generator = torch.Generator().manual_seed(seed)

    def forward(self, batch: TrajectoryBatch) -> Tensor:
        """Deterministic forecast: the mean of each step's Gaussian is fed back."""
        _, positions_m = self._unroll(batch.observed_m, neighbour_pairs(batch.window_index), lambda g: g.mean)
        return positions_m[:, OBS_LEN:]

    def loss(self, batch: TrajectoryBatch) -> Tensor:
        """Mean bivariate-Gaussian NLL (nats per agent-step) of the future under teacher forcing."""
        positions_m = torch.cat([batch.observed_m, batch.future_m], dim=1)
        if self.training and self.augment:
            positions_m = rotate_and_mirror(positions_m, batch.window_index, self.augment_generator)
        gaussians, _ = self._unroll(positions_m, neighbour_pairs(batch.window_index), None)
        return -gaussians.log_prob(self._targets(positions_m)).mean()

    def sample(self, batch: TrajectoryBatch, num_samples: int, generator: torch.Generator | None = None) -> Tensor:
        """``(num_samples, A, PRED_LEN, 2)`` joint scene rollouts drawing every step from its Gaussian.

        The samples run as one batch of ``num_samples`` copies of the scene, so that each copy's
        agents pool over their own sampled neighbours.
        """
        num_agents = batch.num_agents
        pairs = neighbour_pairs(batch.window_index)
        copy_offsets = torch.arange(num_samples)[:, None, None] * num_agents
        tiled_pairs = (pairs[None] + copy_offsets).transpose(0, 1).reshape(2, -1)
        with torch.no_grad():
            _, positions_m = self._unroll(
                batch.observed_m.repeat(num_samples, 1, 1), tiled_pairs, lambda g: g.sample(generator)
            )
        return positions_m[:, OBS_LEN:].reshape(num_samples, num_agents, PRED_LEN, 2)

    def _targets(self, positions_m: Tensor) -> Tensor:
        """What the Gaussians of the predicted steps model: next steps, or offsets from the last observation."""
        future_m = positions_m[:, OBS_LEN:]
        return future_m - (positions_m[:, OBS_LEN - 1 : -1] if self.relative else positions_m[:, OBS_LEN - 1 : OBS_LEN])

    def _unroll(self, positions_m: Tensor, pairs: Tensor, draw: Draw | None) -> tuple[BivariateGaussian, Tensor]:
        """Run the cell over ``SEQ_LEN - 1`` steps; return the predicted steps' Gaussians and the full tracks.

        ``positions_m`` (A, L, 2) are the known positions: with ``L = SEQ_LEN`` every input is known
        (teacher forcing), with ``L = OBS_LEN`` the positions after the observation come from
        ``draw`` applied to each step's Gaussian.
        """
        num_agents = positions_m.shape[0]
        track_m = list(positions_m.unbind(1))
        origin_m = track_m[OBS_LEN - 1]
        hidden = cell = positions_m.new_zeros(num_agents, self.hidden_dim)
        raw_steps: list[Tensor] = []
        for step in range(SEQ_LEN - 1):
            position_m = track_m[step]
            if self.relative:
                features_m = position_m - track_m[step - 1] if step else torch.zeros_like(position_m)
            else:
                features_m = position_m - origin_m
            inputs = self.input_embedding(features_m)
            if self.pooling is not None:
                inputs = torch.cat([inputs, self.pooling(hidden, pairs, position_m)], dim=-1)
            hidden, cell = self.cell(inputs, (hidden, cell))
            if step < OBS_LEN - 1:
                continue
            raw = self.head(hidden)
            raw_steps.append(raw)
            if len(track_m) == step + 1:
                if draw is None:
                    raise ValueError(f"{len(track_m)} known positions need a draw to continue the tracks")
                base_m = position_m if self.relative else origin_m
                track_m.append(base_m + draw(BivariateGaussian.from_raw(raw)))
        return BivariateGaussian.from_raw(torch.stack(raw_steps, dim=1)), torch.stack(track_m, dim=1)


class _GridLstm(GaussianLstm):
    """A Gaussian LSTM whose pooling is a ``grid_size``² grid over ``neighborhood_m``."""

    pooling_class: type[GridPooling]

    def __init__(
        self,
        *,
        embedding_dim: int = 64,
        hidden_dim: int = 128,
        grid_size: int = 4,
        neighborhood_m: float = 2.0,
        relative: bool = True,
        augment: bool = True,
        seed: int = 0,
    ) -> None:
        super().__init__(
            pooling=self.pooling_class(
                grid_size=grid_size, neighborhood_m=neighborhood_m, hidden_dim=hidden_dim, embedding_dim=embedding_dim
            ),
            embedding_dim=embedding_dim,
            hidden_dim=hidden_dim,
            relative=relative,
            augment=augment,
            seed=seed,
        )


@register_model("slstm")
class SocialLstm(_GridLstm):
    """Social-LSTM: pools neighbours' hidden states in a ``grid_size``² grid over ``neighborhood_m``."""

    pooling_class = SocialPooling


@register_model("olstm")
class OccupancyLstm(_GridLstm):
    """O-LSTM: pools neighbour counts in a ``grid_size``² grid over ``neighborhood_m``."""

    pooling_class = OccupancyPooling


@register_model("vlstm")
class VanillaLstm(GaussianLstm):
    """Vanilla LSTM: the same Gaussian LSTM without any pooling."""

    def __init__(
        self,
        *,
        embedding_dim: int = 64,
        hidden_dim: int = 128,
        relative: bool = True,
        augment: bool = True,
        seed: int = 0,
    ) -> None:
        super().__init__(
            pooling=None,
            embedding_dim=embedding_dim,
            hidden_dim=hidden_dim,
            relative=relative,
            augment=augment,
            seed=seed,
        )


@register_model("cv")
class ConstantVelocity(TrajectoryModel):
    """Constant velocity from the last observed step: ``p_7 + k (p_7 - p_6)``, ``k = 1..PRED_LEN``.

    It has no parameters, so ``train_local`` rejects it (Adam refuses an empty parameter list);
    its ``loss`` stays the base MSE so that ``evaluate`` reports it like any model.
    """

    def __init__(self) -> None:
        super().__init__()

    def forward(self, batch: TrajectoryBatch) -> Tensor:
        last_m = batch.observed_m[:, -1:]
        velocity_m = last_m - batch.observed_m[:, -2:-1]
        steps = torch.arange(1, PRED_LEN + 1, dtype=last_m.dtype)[None, :, None]
        return last_m + steps * velocity_m


# Initial spread of the residual head's Gaussian over a step (log metres): a few centimetres per 0.4 s.
INITIAL_LOG_SIGMA_M = math.log(0.05)


@register_model("slstm-residual-cv")
class ResidualSocialLstm(TrajectoryModel):
    """Social-LSTM predicting the correction to constant velocity, in each agent's heading frame.

    The LSTM and social pooling are those of Alahi et al. (CVPR 2016): a shared LSTMCell reads each
    agent's embedded step and the embedded social tensor of its neighbours' hidden states, and a
    Gaussian head gives the next step. Three changes start it from constant velocity, which the
    plain model does not reach on ETH/UCY (Schöller et al., RA-L 2020), and aim it at the metric:

    * the head's mean is a residual added to the last observed step, and the head starts at zero,
      so an untrained model *is* constant velocity and training only learns departures from it;
    * steps and the pooling grid are in the agent's heading frame (:func:`heading_rotations`);
    * the mean rollout (each mean fed back, as at test time) is trained on its average Euclidean
      displacement error, the deterministic ADE itself, instead of the teacher-forced NLL; the
      Gaussian's scale and correlation are fitted by ``nll_weight`` times the NLL of the true steps
      with the mean held fixed, so that :meth:`sample` (best-of-K) draws around the trained mean.

    ``augment`` mirrors and rotates training windows (:func:`rotate_and_mirror`, seeded by ``seed``);
    in the heading frame only the mirroring changes what the model sees. ``scale_jitter`` and
    ``time_reversal`` add what that frame does not give (:func:`scale_and_reverse`, the same
    generator, after the rotation); both are off by default. ``observation_noise_m`` jitters the
    observed steps only (:func:`add_observation_noise`), last; off by default.
    """

    def __init__(
        self,
        *,
        embedding_dim: int = 64,
        hidden_dim: int = 128,
        grid_size: int = 4,
        neighborhood_m: float = 2.0,
        nll_weight: float = 0.01,
        augment: bool = True,
        scale_jitter: float = 0.0,
        time_reversal: bool = False,
        observation_noise_m: float = 0.0,
        seed: int = 0,
    ) -> None:
        super().__init__()
        if nll_weight < 0:
            raise ValueError(f"nll_weight must be >= 0, got {nll_weight}")
        if not 0 <= scale_jitter < 1:
            raise ValueError(f"scale_jitter must be in [0, 1), got {scale_jitter}")
        if not 0 <= observation_noise_m < 1:
            raise ValueError(f"observation_noise_m must be in [0, 1) m, got {observation_noise_m}")
        self.hidden_dim = hidden_dim
        self.nll_weight = nll_weight
        self.augment = augment
        self.scale_jitter = scale_jitter
        self.time_reversal = time_reversal
        self.observation_noise_m = observation_noise_m
        self.pooling = SocialPooling(
            grid_size=grid_size, neighborhood_m=neighborhood_m, hidden_dim=hidden_dim, embedding_dim=embedding_dim
        )
        self.input_embedding = nn.Sequential(nn.Linear(2, embedding_dim), nn.ReLU())
        self.cell = nn.LSTMCell(2 * embedding_dim, hidden_dim)
        self.head = nn.Linear(hidden_dim, GAUSSIAN_PARAMS)
        with torch.no_grad():
            self.head.weight.zero_()
            self.head.bias.copy_(torch.tensor([0.0, 0.0, INITIAL_LOG_SIGMA_M, INITIAL_LOG_SIGMA_M, 0.0]))
        self.augment_generator = torch.Generator().manual_seed(seed)

    def forward(self, batch: TrajectoryBatch) -> Tensor:
        """Deterministic forecast: the mean of each step's Gaussian is fed back."""
        rotation = heading_rotations(batch.observed_m)
        _, steps_m = self._unroll(batch.observed_m, neighbour_pairs(batch.window_index), rotation, lambda g: g.mean)
        return _track_from_steps(batch.observed_m[:, -1], steps_m, rotation)

    def loss(self, batch: TrajectoryBatch) -> Tensor:
        """ADE (m) of the mean rollout plus ``nll_weight`` times the NLL (nats per step) of the true steps.

        The NLL sees the mean detached: it fits the spread only, the displacement term the mean.
        """
        observed_m, future_m = batch.observed_m, batch.future_m
        rescales = self.scale_jitter > 0 or self.time_reversal
        if self.training and (self.augment or rescales):
            positions_m = torch.cat([observed_m, future_m], 1)
            if self.augment:
                positions_m = rotate_and_mirror(positions_m, batch.window_index, self.augment_generator)
            if rescales:
                positions_m = scale_and_reverse(positions_m, batch.window_index, self.augment_generator,
                                                scale_jitter=self.scale_jitter, time_reversal=self.time_reversal)
            observed_m, future_m = positions_m[:, :OBS_LEN], positions_m[:, OBS_LEN:]
        if self.training and self.observation_noise_m > 0:
            observed_m = add_observation_noise(observed_m, batch.window_index, self.augment_generator,
                                               max_std_m=self.observation_noise_m)
        rotation = heading_rotations(observed_m)
        gaussians, steps_m = self._unroll(observed_m, neighbour_pairs(batch.window_index), rotation, lambda g: g.mean)
        true_steps_m = to_heading_frame(torch.cat([observed_m[:, -1:], future_m], 1).diff(dim=1), rotation)
        displacement_m = (steps_m.cumsum(1) - true_steps_m.cumsum(1)).norm(dim=-1).mean()
        if self.nll_weight == 0:
            return displacement_m
        spread = BivariateGaussian(gaussians.mean.detach(), gaussians.log_sigma, gaussians.correlation_logit)
        return displacement_m - self.nll_weight * spread.log_prob(true_steps_m).mean()

    def sample(self, batch: TrajectoryBatch, num_samples: int, generator: torch.Generator | None = None) -> Tensor:
        """``(num_samples, A, PRED_LEN, 2)`` joint scene rollouts drawing every step from its Gaussian."""
        num_agents = batch.num_agents
        pairs = neighbour_pairs(batch.window_index)
        copy_offsets = torch.arange(num_samples)[:, None, None] * num_agents
        tiled_pairs = (pairs[None] + copy_offsets).transpose(0, 1).reshape(2, -1)
        observed_m = batch.observed_m.repeat(num_samples, 1, 1)
        rotation = heading_rotations(observed_m)
        with torch.no_grad():
            _, steps_m = self._unroll(observed_m, tiled_pairs, rotation, lambda g: g.sample(generator))
        return _track_from_steps(observed_m[:, -1], steps_m, rotation).reshape(num_samples, num_agents, PRED_LEN, 2)

    def _unroll(
        self, observed_m: Tensor, pairs: Tensor, rotation: Tensor, draw: Draw
    ) -> tuple[BivariateGaussian, Tensor]:
        """Read the ``OBS_LEN - 1`` observed steps, then roll out ``PRED_LEN`` steps chosen by ``draw``.

        Returns each predicted step's Gaussian and the drawn steps ``(A, PRED_LEN, 2)``, both in the
        heading frame; the pooling reads every agent at its (observed or drawn) position.
        """
        observed_steps_m = to_heading_frame(observed_m.diff(dim=1), rotation)
        constant_step_m = observed_steps_m[:, -1]
        hidden = cell = observed_m.new_zeros(observed_m.shape[0], self.hidden_dim)
        raw_steps: list[Tensor] = []
        drawn_steps_m: list[Tensor] = []
        for index in range(OBS_LEN + PRED_LEN - 2):
            if index < OBS_LEN - 1:
                step_m, position_m = observed_steps_m[:, index], observed_m[:, index + 1]
            else:
                step_m = drawn_steps_m[-1]
                position_m = position_m + from_heading_frame(step_m, rotation)
            inputs = torch.cat([self.input_embedding(step_m), self.pooling(hidden, pairs, position_m, rotation)], -1)
            hidden, cell = self.cell(inputs, (hidden, cell))
            if index >= OBS_LEN - 2:
                raw = self.head(hidden)
                raw = torch.cat([constant_step_m + raw[:, :2], raw[:, 2:]], -1)
                raw_steps.append(raw)
                drawn_steps_m.append(draw(BivariateGaussian.from_raw(raw)))
        return BivariateGaussian.from_raw(torch.stack(raw_steps, 1)), torch.stack(drawn_steps_m, 1)


def _track_from_steps(last_m: Tensor, steps_m: Tensor, rotation: Tensor) -> Tensor:
    """Absolute ``(A, PRED_LEN, 2)`` positions from the last observed ones and heading-frame steps."""
    return last_m[:, None] + from_heading_frame(steps_m, rotation).cumsum(1)


@dataclass(frozen=True)
class BestOfKResult:
    """Best-of-K errors with the minimum taken per pedestrian (ADE and FDE each on its own).

    More lenient than Social GAN's per-sequence minimum, and never comparable with deterministic
    errors.
    """

    num_examples: int
    num_samples: int
    per_pedestrian_min_ade_m: float
    per_pedestrian_min_fde_m: float


def best_of_k_errors(
    model: TrajectoryModel,
    windows: Sequence[SceneWindow],
    k: int = 20,
    *,
    batch_size: int = 8,
    seed: int = 0,
) -> BestOfKResult:
    """Agent-weighted per-pedestrian minimum ADE and FDE over ``k`` samples of ``model.sample``.

    Samples come from a generator seeded by ``seed``, so the figure is reproducible. Batches are
    small because a sampling batch holds ``k`` copies of every agent.
    """
    if not windows or k < 1:
        raise ValueError(f"best_of_k_errors needs windows and k >= 1, got {len(windows)} windows and k={k}")
    generator = torch.Generator().manual_seed(seed)
    ade_sum_m = fde_sum_m = 0.0
    num_agents = 0
    was_training = model.training
    model.eval()
    with torch.no_grad():
        for start in range(0, len(windows), batch_size):
            batch = collate_windows(windows[start : start + batch_size])
            samples_m = model.sample(batch, k, generator)
            ade_m, fde_m = displacement_errors(samples_m.flatten(0, 1), batch.future_m.repeat(k, 1, 1))
            ade_sum_m += float(ade_m.reshape(k, -1).amin(0).sum())
            fde_sum_m += float(fde_m.reshape(k, -1).amin(0).sum())
            num_agents += batch.num_agents
    model.train(was_training)
    return BestOfKResult(
        num_examples=num_agents,
        num_samples=k,
        per_pedestrian_min_ade_m=ade_sum_m / num_agents,
        per_pedestrian_min_fde_m=fde_sum_m / num_agents,
    )
