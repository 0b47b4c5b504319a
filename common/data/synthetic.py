"""Seeded social-force crowd simulator producing ETH/UCY-style scenes of distinct domains.

Each agent follows the social force model of Helbing & Molnár (1995), "Social force model for
pedestrian dynamics", Phys. Rev. E 51: a driving force relaxes its velocity towards the desired
one within a relaxation time, other agents repel it through an exponential potential of an
ellipse that stretches along the relative motion (the elliptical specification II of Johansson,
Helbing & Shukla 2007, so pedestrians and cyclists anticipate each other) and weakened behind the
field of view, walls and obstacles repel it exponentially, and a small fluctuation term breaks
symmetric deadlocks.

Domains differ in geometry, flows, speeds and density the way fleet vehicles in different
cities see different crowds, so shards built from them are non-IID. Agents spawn by Poisson
processes on entry edges, follow waypoint routes (optionally dwelling, or waiting for a crossing
signal) and disappear when they leave the area. Output is sampled at ``FRAME_RATE_HZ`` with frame
numbers stepping by ``FRAME_STEP`` as in ETH/UCY, after a warm-up that fills the scene.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fedvru.common.data.ethucy import write_ethucy_file
from fedvru.common.data.windows import FRAME_RATE_HZ

FRAME_STEP = 10
_SPAWN_ATTEMPTS = 5
_SPAWN_CLEARANCE_M = 0.3


@dataclass(frozen=True)
class Segment:
    """A straight line piece: a wall, or a place where waypoints are drawn uniformly."""

    start_m: tuple[float, float]
    end_m: tuple[float, float]


@dataclass(frozen=True)
class Obstacle:
    """A round obstacle (fountain, pillar, kiosk)."""

    centre_m: tuple[float, float]
    radius_m: float


@dataclass(frozen=True)
class AgentKind:
    """Body and temperament of a class of road user."""

    name: str
    speed_mean_mps: float
    speed_std_mps: float
    speed_min_mps: float
    speed_max_mps: float
    radius_m: float
    relaxation_s: float


@dataclass(frozen=True)
class Stage:
    """One waypoint of a route, drawn on one of ``choices``.

    A stage is visited with ``probability`` (optional stops), the agent dwells there for a time
    drawn from ``dwell_s``, and a ``gated`` stage is not left while the crossing signal is red.
    """

    choices: tuple[Segment, ...]
    probability: float = 1.0
    dwell_s: tuple[float, float] = (0.0, 0.0)
    gated: bool = False
    tolerance_m: float = 1.0


@dataclass(frozen=True)
class Flow:
    """A Poisson stream of agents of one kind; the first stage is the entry, the last the exit.

    Exit stages lie just outside the area, so agents walk out of it and are removed.
    """

    rate_per_s: float
    kind: AgentKind
    stages: tuple[Stage, ...]


@dataclass(frozen=True)
class Signal:
    """A pedestrian crossing light: green for ``green_s`` at the start of every cycle."""

    cycle_s: float
    green_s: float

    def is_green(self, time_s: float) -> bool:
        return time_s % self.cycle_s < self.green_s


@dataclass(frozen=True)
class ForceParams:
    """Social-force constants shared by all domains.

    Ranges, field of view (200 degrees, half weight behind), wall potential and relaxation follow
    Helbing & Molnár (1995); the agent potential is measured from body contact (sum of radii)
    rather than from the centres, so that agents keep apart at sidewalk densities.
    """

    agent_strength_mps2: float = 3.0
    agent_range_m: float = 0.3
    anticipation_s: float = 0.5
    interaction_range_m: float = 8.0
    view_cos: float = float(np.cos(np.deg2rad(100.0)))
    behind_weight: float = 0.5
    wall_strength_mps2: float = 50.0
    wall_range_m: float = 0.2
    noise_mps2: float = 0.2
    max_speed_factor: float = 1.3
    step_s: float = 0.1
    warmup_s: float = 60.0


@dataclass(frozen=True)
class CrowdSpec:
    """Geometry and demand of one domain; ``area_m`` is ``(x_min, y_min, x_max, y_max)``."""

    domain: str
    area_m: tuple[float, float, float, float]
    flows: tuple[Flow, ...]
    walls: tuple[Segment, ...] = ()
    obstacles: tuple[Obstacle, ...] = ()
    signal: Signal | None = None

    @property
    def area_size_m2(self) -> float:
        x_min, y_min, x_max, y_max = self.area_m
        return (x_max - x_min) * (y_max - y_min)


def _walker(name: str, speed_mean_mps: float) -> AgentKind:
    return AgentKind(
        name=name,
        speed_mean_mps=speed_mean_mps,
        speed_std_mps=0.2,
        speed_min_mps=0.5,
        speed_max_mps=speed_mean_mps + 0.6,
        radius_m=0.25,
        relaxation_s=0.5,
    )


_CYCLIST = AgentKind(
    name="cyclist",
    speed_mean_mps=5.0,
    speed_std_mps=0.5,
    speed_min_mps=4.0,
    speed_max_mps=6.0,
    radius_m=0.4,
    relaxation_s=1.0,
)


def _point(x_m: float, y_m: float) -> Segment:
    return Segment((x_m, y_m), (x_m, y_m))


def _corridor_flows(
    rate_per_s: float, kind: AgentKind, length_m: float, y_low_m: float, y_high_m: float
) -> tuple[Flow, Flow]:
    """Counterflowing streams of equal demand along ``0 <= x <= length_m`` between two heights."""

    def across(x_m: float) -> Stage:
        return Stage((Segment((x_m, y_low_m), (x_m, y_high_m)),))

    return (
        Flow(rate_per_s, kind, (across(0.2), across(length_m + 1.0))),
        Flow(rate_per_s, kind, (across(length_m - 0.2), across(-1.0))),
    )


def _plaza() -> CrowdSpec:
    """An open 30 m square with a central fountain; slow walkers stroll to scattered spots."""
    size_m = 30.0
    walker = _walker("stroller", 0.9)
    entries = (
        Segment((1.0, 0.2), (size_m - 1.0, 0.2)),
        Segment((size_m - 0.2, 1.0), (size_m - 0.2, size_m - 1.0)),
        Segment((1.0, size_m - 0.2), (size_m - 1.0, size_m - 0.2)),
        Segment((0.2, 1.0), (0.2, size_m - 1.0)),
    )
    exits = (
        Segment((1.0, -1.0), (size_m - 1.0, -1.0)),
        Segment((size_m + 1.0, 1.0), (size_m + 1.0, size_m - 1.0)),
        Segment((1.0, size_m + 1.0), (size_m - 1.0, size_m + 1.0)),
        Segment((-1.0, 1.0), (-1.0, size_m - 1.0)),
    )
    spots = tuple(
        _point(x_m, y_m)
        for x_m, y_m in ((6.0, 7.0), (24.0, 6.0), (7.0, 23.0), (23.0, 24.0), (15.0, 5.0), (4.0, 15.0))
    )
    flows = tuple(
        Flow(
            0.09,
            walker,
            (
                Stage((entry,)),
                Stage(spots, probability=0.5, dwell_s=(3.0, 15.0), tolerance_m=1.5),
                Stage(tuple(exit_ for side, exit_ in enumerate(exits) if side != entry_side)),
            ),
        )
        for entry_side, entry in enumerate(entries)
    )
    return CrowdSpec(
        domain="plaza",
        area_m=(0.0, 0.0, size_m, size_m),
        flows=flows,
        obstacles=(Obstacle((15.0, 15.0), 2.5),),
    )


def _crosswalk() -> CrowdSpec:
    """Two sidewalks along a street with a signalled zebra: orthogonal walking and crossing flows."""
    length_m, width_m = 40.0, 24.0
    curb_low_m, curb_high_m = 8.0, 16.0
    zebra_x_m = (18.0, 22.0)
    walker = _walker("commuter", 1.3)
    sidewalk_flows = _corridor_flows(0.08, walker, length_m, 1.0, curb_low_m - 1.0) + _corridor_flows(
        0.08, walker, length_m, curb_high_m + 1.0, width_m - 1.0
    )
    near_curb = Segment((zebra_x_m[0] + 0.5, curb_low_m - 0.6), (zebra_x_m[1] - 0.5, curb_low_m - 0.6))
    far_curb = Segment((zebra_x_m[0] + 0.5, curb_high_m + 0.6), (zebra_x_m[1] - 0.5, curb_high_m + 0.6))
    crossing_flows = (
        Flow(
            0.12,
            walker,
            (
                Stage((Segment((10.0, 0.2), (30.0, 0.2)),)),
                Stage((near_curb,), gated=True, tolerance_m=0.8),
                Stage((far_curb,)),
                Stage((Segment((10.0, width_m + 1.0), (30.0, width_m + 1.0)),)),
            ),
        ),
        Flow(
            0.12,
            walker,
            (
                Stage((Segment((10.0, width_m - 0.2), (30.0, width_m - 0.2)),)),
                Stage((far_curb,), gated=True, tolerance_m=0.8),
                Stage((near_curb,)),
                Stage((Segment((10.0, -1.0), (30.0, -1.0)),)),
            ),
        ),
    )
    curbs = tuple(
        Segment((x_from_m, y_m), (x_to_m, y_m))
        for y_m in (curb_low_m, curb_high_m)
        for x_from_m, x_to_m in ((0.0, zebra_x_m[0]), (zebra_x_m[1], length_m))
    )
    return CrowdSpec(
        domain="crosswalk",
        area_m=(0.0, 0.0, length_m, width_m),
        flows=sidewalk_flows + crossing_flows,
        walls=curbs,
        signal=Signal(cycle_s=40.0, green_s=15.0),
    )


def _walled_path(
    domain: str, length_m: float, width_m: float, streams: tuple[tuple[float, AgentKind], ...]
) -> CrowdSpec:
    """A straight path between two walls used both ways by each ``(rate, kind)`` stream."""
    flows = tuple(
        flow
        for rate_per_s, kind in streams
        for flow in _corridor_flows(rate_per_s, kind, length_m, 0.5, width_m - 0.5)
    )
    walls = (Segment((0.0, 0.0), (length_m, 0.0)), Segment((0.0, width_m), (length_m, width_m)))
    return CrowdSpec(domain=domain, area_m=(0.0, 0.0, length_m, width_m), flows=flows, walls=walls)


_SPECS: dict[str, CrowdSpec] = {
    spec.domain: spec
    for spec in (
        _plaza(),
        _crosswalk(),
        _walled_path("sidewalk", 40.0, 4.0, ((0.35, _walker("pedestrian", 1.25)),)),
        _walled_path("campus", 60.0, 6.0, ((0.15, _walker("student", 1.35)), (0.12, _CYCLIST))),
    )
}
DOMAINS: tuple[str, ...] = tuple(_SPECS)


def crowd_spec(domain: str) -> CrowdSpec:
    """The specification of a known domain."""
    if domain not in _SPECS:
        raise ValueError(f"unknown crowd domain {domain!r}; known domains: {', '.join(DOMAINS)}")
    return _SPECS[domain]


def _draw_on(segments: tuple[Segment, ...], rng: np.random.Generator) -> np.ndarray:
    segment = segments[rng.integers(len(segments))]
    start, end = np.asarray(segment.start_m), np.asarray(segment.end_m)
    return start + rng.random() * (end - start)


@dataclass(frozen=True)
class _Waypoint:
    position_m: np.ndarray
    dwell_s: float = 0.0
    gated: bool = False
    tolerance_m: float = 1.0


_DETOUR_CLEARANCE_M = 1.5


def _detours(start_m: np.ndarray, end_m: np.ndarray, obstacles: tuple[Obstacle, ...]) -> list[_Waypoint]:
    """Waypoints beside every obstacle that the straight leg crosses, in walking order.

    Social forces alone let an agent whose goal lies straight behind an obstacle stall against it;
    real pedestrians plan to pass it on the side they are already on.
    """
    leg_m = end_m - start_m
    leg_sq_m2 = max(float(leg_m @ leg_m), 1e-9)
    passes: list[tuple[float, _Waypoint]] = []
    for obstacle in obstacles:
        centre_m = np.asarray(obstacle.centre_m)
        fraction = float((centre_m - start_m) @ leg_m) / leg_sq_m2
        offset_m = start_m + np.clip(fraction, 0.0, 1.0) * leg_m - centre_m
        offset_norm_m = float(np.linalg.norm(offset_m))
        if not 0.0 < fraction < 1.0 or offset_norm_m >= obstacle.radius_m + _DETOUR_CLEARANCE_M:
            continue
        side = (
            offset_m / offset_norm_m
            if offset_norm_m > 1e-6
            else np.array([-leg_m[1], leg_m[0]]) / np.sqrt(leg_sq_m2)
        )
        detour_m = centre_m + (obstacle.radius_m + _DETOUR_CLEARANCE_M) * side
        passes.append((fraction, _Waypoint(detour_m, tolerance_m=_DETOUR_CLEARANCE_M)))
    return [waypoint for _, waypoint in sorted(passes, key=lambda item: item[0])]


def _plan_route(
    stages: list[Stage], entry_m: np.ndarray, obstacles: tuple[Obstacle, ...], rng: np.random.Generator
) -> list[_Waypoint]:
    """Draw a waypoint for each stage, with detours around obstacles between them."""
    route = [_Waypoint(entry_m)]
    for stage in stages[1:]:
        waypoint = _Waypoint(
            _draw_on(stage.choices, rng), float(rng.uniform(*stage.dwell_s)), stage.gated, stage.tolerance_m
        )
        route += [*_detours(route[-1].position_m, waypoint.position_m, obstacles), waypoint]
    return route


class _Crowd:
    """Structure-of-arrays state of the agents currently in the scene, in spawn order."""

    def __init__(self, spec: CrowdSpec) -> None:
        max_stages = max(len(flow.stages) for flow in spec.flows)
        max_waypoints = max_stages + (max_stages - 1) * len(spec.obstacles)
        self.obstacles = spec.obstacles
        self.ids = np.zeros(0, dtype=np.int64)
        self.position_m = np.zeros((0, 2))
        self.velocity_mps = np.zeros((0, 2))
        self.desired_speed_mps = np.zeros(0)
        self.radius_m = np.zeros(0)
        self.relaxation_s = np.zeros(0)
        self.waypoints_m = np.zeros((0, max_waypoints, 2))
        self.dwell_left_s = np.zeros((0, max_waypoints))
        self.gated = np.zeros((0, max_waypoints), dtype=bool)
        self.tolerance_m = np.ones((0, max_waypoints))
        self.last_stage = np.zeros(0, dtype=np.int64)
        self.stage = np.zeros(0, dtype=np.int64)
        self.next_id = 1

    def __len__(self) -> int:
        return int(self.ids.shape[0])

    def is_free(self, point_m: np.ndarray, radius_m: float) -> bool:
        clearance_m = self.radius_m + radius_m + _SPAWN_CLEARANCE_M
        return bool(np.all(np.linalg.norm(self.position_m - point_m, axis=1) > clearance_m))

    def spawn(self, flow: Flow, rng: np.random.Generator) -> None:
        """Add one agent of ``flow`` at a free entry point, or nobody if the entry is congested."""
        kind = flow.kind
        entry_m = next(
            (
                point
                for point in (_draw_on(flow.stages[0].choices, rng) for _ in range(_SPAWN_ATTEMPTS))
                if self.is_free(point, kind.radius_m)
            ),
            None,
        )
        if entry_m is None:
            return
        stages = [flow.stages[0]] + [stage for stage in flow.stages[1:] if rng.random() < stage.probability]
        route = _plan_route(stages, entry_m, self.obstacles, rng)
        padding = self.waypoints_m.shape[1] - len(route)
        speed_mps = float(
            np.clip(
                rng.normal(kind.speed_mean_mps, kind.speed_std_mps), kind.speed_min_mps, kind.speed_max_mps
            )
        )
        _, heading = _unit(route[1].position_m - entry_m)
        self.ids = np.append(self.ids, self.next_id)
        self.next_id += 1
        self.position_m = np.vstack((self.position_m, entry_m))
        self.velocity_mps = np.vstack((self.velocity_mps, speed_mps * heading))
        self.desired_speed_mps = np.append(self.desired_speed_mps, speed_mps)
        self.radius_m = np.append(self.radius_m, kind.radius_m)
        self.relaxation_s = np.append(self.relaxation_s, kind.relaxation_s)
        self.waypoints_m = np.concatenate(
            (
                self.waypoints_m,
                np.pad([waypoint.position_m for waypoint in route], ((0, padding), (0, 0)))[None],
            )
        )
        self.dwell_left_s = np.vstack(
            (self.dwell_left_s, np.pad([waypoint.dwell_s for waypoint in route], (0, padding)))
        )
        self.gated = np.vstack((self.gated, np.pad([waypoint.gated for waypoint in route], (0, padding))))
        self.tolerance_m = np.vstack(
            (
                self.tolerance_m,
                np.pad([waypoint.tolerance_m for waypoint in route], (0, padding), constant_values=1.0),
            )
        )
        self.last_stage = np.append(self.last_stage, len(route) - 1)
        self.stage = np.append(self.stage, 1)

    def keep(self, mask: np.ndarray) -> None:
        """Drop the agents where ``mask`` is false."""
        if mask.all():
            return
        for name in (
            "ids",
            "position_m",
            "velocity_mps",
            "desired_speed_mps",
            "radius_m",
            "relaxation_s",
            "waypoints_m",
            "dwell_left_s",
            "gated",
            "tolerance_m",
            "last_stage",
            "stage",
        ):
            setattr(self, name, getattr(self, name)[mask])


def _unit(vectors: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Norms along the last axis and the unit vectors (zero vectors stay zero)."""
    norms = np.sqrt(np.einsum("...k,...k->...", vectors, vectors))
    return norms, vectors / np.maximum(norms, 1e-9)[..., None]


def _agent_forces(crowd: _Crowd, heading: np.ndarray, params: ForceParams) -> np.ndarray:
    """Repulsion between all pairs through the velocity-stretched elliptical potential.

    Works on separate x/y component matrices: cheaper than (N, N, 2) arrays for small crowds.
    """
    x_m, y_m = crowd.position_m.T
    vx_mps, vy_mps = crowd.velocity_mps.T
    dx_m = x_m[:, None] - x_m[None, :]  # offset from agent j (column) to agent i (row)
    dy_m = y_m[:, None] - y_m[None, :]
    step_x_m = (vx_mps[None, :] - vx_mps[:, None]) * params.anticipation_s
    step_y_m = (vy_mps[None, :] - vy_mps[:, None]) * params.anticipation_s
    ahead_x_m, ahead_y_m = dx_m - step_x_m, dy_m - step_y_m
    distance_m = np.hypot(dx_m, dy_m)
    ahead_distance_m = np.hypot(ahead_x_m, ahead_y_m)
    foci_sum_m = distance_m + ahead_distance_m
    semi_minor_m = np.maximum(0.5 * np.sqrt(np.maximum(foci_sum_m**2 - step_x_m**2 - step_y_m**2, 0.0)), 0.05)
    contact_m = crowd.radius_m[:, None] + crowd.radius_m[None, :]
    magnitude = (
        params.agent_strength_mps2
        * np.exp((contact_m - semi_minor_m) / params.agent_range_m)
        * foci_sum_m
        / (4.0 * semi_minor_m)
    )
    in_view = -(heading[:, :1] * dx_m + heading[:, 1:] * dy_m) >= params.view_cos * distance_m
    magnitude *= np.where(in_view, 1.0, params.behind_weight)
    magnitude[distance_m > params.interaction_range_m] = 0.0
    np.fill_diagonal(magnitude, 0.0)
    along_distance = magnitude / np.maximum(distance_m, 1e-9)
    along_ahead = magnitude / np.maximum(ahead_distance_m, 1e-9)
    return np.column_stack(
        (
            (along_distance * dx_m + along_ahead * ahead_x_m).sum(axis=1),
            (along_distance * dy_m + along_ahead * ahead_y_m).sum(axis=1),
        )
    )


@dataclass(frozen=True)
class _Boundaries:
    """Walls and obstacles of a domain as arrays, for vectorised distances."""

    wall_starts_m: np.ndarray  # (W, 2)
    wall_ends_m: np.ndarray  # (W, 2)
    obstacle_centres_m: np.ndarray  # (O, 2)
    obstacle_radii_m: np.ndarray  # (O,)

    @classmethod
    def of(cls, spec: CrowdSpec) -> _Boundaries:
        return cls(
            np.array([wall.start_m for wall in spec.walls]).reshape(-1, 2),
            np.array([wall.end_m for wall in spec.walls]).reshape(-1, 2),
            np.array([obstacle.centre_m for obstacle in spec.obstacles]).reshape(-1, 2),
            np.array([obstacle.radius_m for obstacle in spec.obstacles]),
        )

    def forces(self, position_m: np.ndarray, radius_m: np.ndarray, params: ForceParams) -> np.ndarray:
        """Exponential repulsion from the nearest point of every wall segment and obstacle."""
        along_m = self.wall_ends_m - self.wall_starts_m
        from_start_m = position_m[:, None, :] - self.wall_starts_m[None, :, :]
        fraction = np.clip(
            np.einsum("iwk,wk->iw", from_start_m, along_m)
            / np.maximum(np.einsum("wk,wk->w", along_m, along_m), 1e-9),
            0.0,
            1.0,
        )
        wall_distance_m, wall_normal = _unit(from_start_m - fraction[..., None] * along_m)
        centre_distance_m, obstacle_normal = _unit(position_m[:, None, :] - self.obstacle_centres_m[None])
        distance_m = np.concatenate((wall_distance_m, centre_distance_m - self.obstacle_radii_m), axis=1)
        normal = np.concatenate((wall_normal, obstacle_normal), axis=1)
        magnitude = params.wall_strength_mps2 * np.exp((radius_m[:, None] - distance_m) / params.wall_range_m)
        return np.einsum("ib,ibk->ik", magnitude, normal)


def simulate_crowd(
    domain: str, duration_s: float, seed: int, params: ForceParams = ForceParams()
) -> np.ndarray:
    """Simulate ``duration_s`` of a domain after warm-up; rows ``frame ped_id x y`` (ETH/UCY).

    Rows are sorted by frame then id; ids number the recorded agents 1.. in order of arrival.
    """
    spec = crowd_spec(domain)
    rng = np.random.default_rng(seed)
    substeps = round(1.0 / (FRAME_RATE_HZ * params.step_s))
    step_s = 1.0 / (FRAME_RATE_HZ * substeps)
    num_frames = round(duration_s * FRAME_RATE_HZ)
    warmup_steps = round(params.warmup_s / step_s)
    x_min, y_min, x_max, y_max = spec.area_m
    boundaries = _Boundaries.of(spec)
    crowd = _Crowd(spec)
    recorded: list[np.ndarray] = []
    for step in range(warmup_steps + num_frames * substeps):
        time_s = step * step_s
        for flow in spec.flows:
            for _ in range(rng.poisson(flow.rate_per_s * step_s)):
                crowd.spawn(flow, rng)
        if len(crowd) == 0:
            continue
        agents = np.arange(len(crowd))
        target_distance_m, heading = _unit(crowd.waypoints_m[agents, crowd.stage] - crowd.position_m)
        arrived = target_distance_m < crowd.tolerance_m[agents, crowd.stage]
        dwelling = arrived & (crowd.dwell_left_s[agents, crowd.stage] > 0.0)
        red = spec.signal is not None and not spec.signal.is_green(time_s)
        waiting = dwelling | (arrived & crowd.gated[agents, crowd.stage] & red)
        crowd.dwell_left_s[agents[dwelling], crowd.stage[dwelling]] -= step_s
        desired_mps = np.where(waiting[:, None], 0.0, crowd.desired_speed_mps[:, None] * heading)
        acceleration_mps2 = (
            (desired_mps - crowd.velocity_mps) / crowd.relaxation_s[:, None]
            + _agent_forces(crowd, heading, params)
            + boundaries.forces(crowd.position_m, crowd.radius_m, params)
            + rng.normal(0.0, params.noise_mps2, size=crowd.position_m.shape)
        )
        crowd.stage += arrived & ~waiting & (crowd.stage < crowd.last_stage)
        velocity_mps = crowd.velocity_mps + acceleration_mps2 * step_s
        speed_mps, _ = _unit(velocity_mps)
        max_speed_mps = params.max_speed_factor * crowd.desired_speed_mps
        crowd.velocity_mps = (
            velocity_mps * np.minimum(1.0, max_speed_mps / np.maximum(speed_mps, 1e-9))[:, None]
        )
        crowd.position_m = crowd.position_m + crowd.velocity_mps * step_s
        x_m, y_m = crowd.position_m[:, 0], crowd.position_m[:, 1]
        crowd.keep((x_m >= x_min) & (x_m <= x_max) & (y_m >= y_min) & (y_m <= y_max))
        recorded_step = step + 1 - warmup_steps
        if recorded_step > 0 and recorded_step % substeps == 0:
            frame = FRAME_STEP * (recorded_step // substeps - 1)
            recorded.append(
                np.column_stack((np.full(len(crowd), frame), crowd.ids, crowd.position_m)).astype(np.float64)
            )
    rows_out = np.concatenate(recorded) if recorded else np.zeros((0, 4))
    _, arrival_rank = np.unique(rows_out[:, 1], return_inverse=True)
    rows_out[:, 1] = arrival_rank + 1
    return rows_out


def write_synthetic_scenes(
    out_dir: str | Path, domains: Iterable[str], duration_s: float, seed: int
) -> list[Path]:
    """Simulate each domain and write it as ``<out_dir>/<domain>.txt`` in the ETH/UCY format."""
    folder = Path(out_dir)
    paths: list[Path] = []
    for domain in domains:
        path = folder / f"{domain}.txt"
        write_ethucy_file(path, simulate_crowd(domain, duration_s, seed))
        paths.append(path)
    return paths
