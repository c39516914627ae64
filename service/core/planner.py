"""The risk-aware Dynamic Window Approach planner of the paper (§IV-C), vectorized over rollouts and requests.

For each request: the window of ``(a, δ̇)`` reachable from the current state is sampled on a grid (plus
optional seeded random samples), every rollout is simulated, projected into the frame's image and scored by
the critics, and the cheapest feasible one is recommended. The paper's three set-ups are all one planner:
plain DWA (no risk map), the "w/o VLM" risk map, and the full risk map.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Literal, get_args

import numpy as np
import torch

from service.core.camera import Extrinsics, Intrinsics
from service.core.corridor import (
    STATION_M,
    Choice,
    Lattice,
    LatticeCosts,
    ReferenceLine,
    choose,
    lattice_grid,
    moves,
)
from service.core.critics import DEFAULT_CRITICS, CostWeights, Critic, RolloutBatch, Score
from service.core.dynamics import BikeParams, Poses, Rollouts, simulate
from service.core.errors import InputError, require_finite, require_finite_fields
from service.core.ground_grid import DEFAULT_RESOLUTION_M, TOUCH_RISK, GroundGrid, heading_bins
from service.core.ground_grid import Footprint as GridFootprint
from service.core.risk_sampling import (
    MARGIN_WEIGHTS,
    BodyPoint,
    body_footprint,
    body_points,
    grid_homography,
    sample_body_risk,
)
from service.core.sight import SightLimit, resolved_range_m, stopping_speed


@dataclass(frozen=True)
class Bound:
    low: float
    high: float


PLANNER_BOUNDS: dict[str, Bound] = {
    "horizon_s": Bound(0.5, 10.0),
    "dt": Bound(0.02, 0.5),
    "accel_samples": Bound(1, 101),
    "steer_rate_samples": Bound(1, 101),
    "random_samples": Bound(0, 20_000),
    "lateral_samples": Bound(1, 9),
    "longitudinal_samples": Bound(1, 9),
    "margin_m": Bound(0.0, 3.0),
    "steer_pulse_s": Bound(0.0, 10.0),
    "desired_speed": Bound(0.0, 80.0),
    "obstacle_influence_m": Bound(0.1, 50.0),
    "seed": Bound(0, 2**31 - 1),
}
"""What a request may set; the planner refuses values outside these, naming the field."""

CPU_CHUNK = 4
"""On a CPU a batch is planned a few requests at a time: one request's rollout tensors (441 × 30 floats) stay in
the core's cache, 32 requests' do not, and the batched call was slower per plan than one at a time."""
MAX_CHUNK = 1_000_000

FootprintMode = Literal["auto", "grid", "exact"]
"""``exact`` samples the image at every body point of every waypoint (the reference the tests hold the grid to);
``grid`` reads the footprint-inflated ground grid once a waypoint (``ground_grid``); ``auto`` takes whichever
costs less for the plan's rollouts: the grid's build pays for itself past about 2,000 rollouts, not at 441."""
GRID_CELL_COST = 0.35
"""What inflating one grid cell for one heading bin costs, in exact body-point samples: measured here (one
thread), a 441-rollout plan at 10 m/s samples 132 k body points in about 3 ms, and building and reading its grid,
92 k cells × 7 bins, takes about 8 ms."""

STOP_TAIL_POINTS = 8
"""Poses on each rollout's stopping tail where the risk is read (``Rollouts.with_stopping_tail``): at 14 m/s the
tail is 17 m, and 8 poses about a body length apart leave no gap between the body's sampled tail and nose."""

MAX_ROUTE_POINTS = 512
"""Most points of a request's route: 2 m apart, 1 km of road."""
CORRIDOR_SPACING = 2
"""The DWA's corridor critic reads every second station of the centreline (2 m chords of a smooth lateral
profile: centimetres off it), only as far as the rollouts reach."""

MAX_STEPS = 200
MAX_SAMPLES = 3_000_000
"""Most rollouts × steps × lateral samples per request: bounds the memory one plan can take (~100 MB)."""
_INTEGER_FIELDS = frozenset(
    {"accel_samples", "steer_rate_samples", "random_samples", "lateral_samples", "longitudinal_samples", "seed"}
)


@dataclass(frozen=True)
class PlannerConfig:
    horizon_s: float = 3.0
    dt: float = 0.1
    accel_samples: int = 21
    steer_rate_samples: int = 21
    random_samples: int = 0
    lateral_samples: int = 3
    """Points across the body sampled at each waypoint (odd): 3 = both edges and the centre line."""
    longitudinal_samples: int = 2
    """Points along the body sampled at each waypoint: 2 = its tail and nose. With waypoints 0.1 s apart the
    samples of successive waypoints interleave: at 8 m/s they fall every 0.4 m or closer along the path."""
    steer_pulse_s: float = 0.6
    """Rollouts hold the steering rate this long, then reverse it as long: a swerve that ends on a new heading
    (``dynamics.steering_time``). 0 holds it for the whole horizon, as the paper's DWA does; those rollouts
    curl up over a 3 s horizon, so a swerve looks far costlier to the goal critic than it is, and the planner
    waits until a hazard is too close to avoid."""
    margin_m: float = 0.6
    """A soft clearance band beyond the body's edges where risk still counts, less (``risk_sampling``); 0 = off."""
    desired_speed: float = 13.9
    """The paper's v_max (m/s): 50 km/h, a town road."""
    obstacle_influence_m: float = 2.0
    seed: int = 0
    sight_speed: bool = True
    """With a risk map, hold the speed to the one from which the bike stops within the range the map resolves
    (``service/core/sight.py``); plain DWA never is."""
    weights: CostWeights = field(default_factory=CostWeights)

    def __post_init__(self) -> None:
        for name, bound in PLANNER_BOUNDS.items():
            value = require_finite(f"planner.{name}", getattr(self, name))
            if not bound.low <= value <= bound.high:
                raise InputError(f"planner.{name}", f"must lie in [{bound.low:g}, {bound.high:g}], got {value:g}")
            if name in _INTEGER_FIELDS and value != int(value):
                raise InputError(f"planner.{name}", f"must be a whole number, got {value:g}")
        if self.lateral_samples % 2 == 0:
            raise InputError("planner.lateral_samples", "must be odd, so that the centre line is one of them")
        if self.steps > MAX_STEPS:
            raise InputError("planner.horizon_s", f"horizon_s / dt gives {self.steps} steps; at most {MAX_STEPS}")
        samples = self.rollouts * self.steps * self.body_samples
        if samples > MAX_SAMPLES:
            raise InputError(
                "planner",
                f"rollouts × steps × lateral_samples × longitudinal_samples = {samples:,} is more than "
                f"{MAX_SAMPLES:,}; lower one",
            )

    @property
    def steps(self) -> int:
        return max(1, round(self.horizon_s / self.dt))

    @property
    def body_samples(self) -> int:
        margin_points = 2 * len(MARGIN_WEIGHTS) if self.margin_m > 0 else 0
        return int(self.lateral_samples) * int(self.longitudinal_samples) + margin_points

    @property
    def rollouts(self) -> int:
        return int(self.accel_samples) * int(self.steer_rate_samples) + int(self.random_samples)


@dataclass(frozen=True)
class BikeState:
    x: float
    y: float
    yaw: float
    v: float
    steer: float
    lean: float | None = None
    """Measured lean (> 0 left); when given, the first step's lean rate is checked against it."""
    steer_rate: float | None = None
    """The steering rate being applied now (the last recommendation); when given, reversing it costs."""

    def __post_init__(self) -> None:
        optional = [name for name in ("lean", "steer_rate") if getattr(self, name) is not None]
        require_finite_fields(self, "state", ["x", "y", "yaw", "v", "steer", *optional])
        if self.v < 0:
            raise InputError("state.v", "speed must be >= 0 (the bike does not ride backwards)")
        if abs(self.steer) >= math.pi / 2:
            raise InputError("state.steer", "steering angle must lie strictly within ±90°")
        if self.lean is not None and abs(self.lean) >= math.pi / 2:
            raise InputError("state.lean", "lean must lie strictly within ±90° (a bike on its wheels)")


@dataclass(frozen=True)
class Obstacle:
    x: float
    y: float
    radius: float

    def __post_init__(self) -> None:
        require_finite_fields(self, "obstacles")
        if self.radius <= 0:
            raise InputError("obstacles.radius", "must be > 0")


@dataclass(frozen=True)
class PlanRequest:
    state: BikeState
    goal_x: float
    goal_y: float
    intrinsics: Intrinsics
    extrinsics: Extrinsics
    risk_map: torch.Tensor | np.ndarray | None = None
    """(H, W) cost in the image of the frame whose camera is given; None = the plain DWA baseline. A numpy array
    is checked with numpy, so building a request does no torch work on the caller's thread."""
    obstacles: Sequence[Obstacle] = ()
    config: PlannerConfig = field(default_factory=PlannerConfig)
    memory: GroundGrid | None = None
    """The stream's hazards on the ground in world coordinates (``hazard_memory``), read beside ``risk_map``:
    each waypoint costs the larger of the two, so a hazard that left the frame's view still counts."""
    route: Sequence[tuple[float, float]] | None = None
    """World x, y in order: the road's centre line or the rider's intended line ahead, the reference the corridor's
    offsets are measured from; None = the straight line from the bike to the goal (``corridor``)."""
    committed: np.ndarray | None = None
    """(P, 2) the centreline of the corridor this request's stream follows, if any: it is kept unless a clearly
    better one is found or it became infeasible (``corridor.choose``)."""
    row_scale: float = 1.0
    """Rows of the perception's own input per row of ``risk_map`` (at most 1): how finely the map was looked at,
    for the range it resolves (``service/core/sight.py``)."""

    def __post_init__(self) -> None:
        require_finite("goal.x", self.goal_x)
        require_finite("goal.y", self.goal_y)
        if self.route is not None:
            if not 2 <= len(self.route) <= MAX_ROUTE_POINTS:
                raise InputError("route", f"must have 2 to {MAX_ROUTE_POINTS} points, got {len(self.route)}")
            for index, (x, y) in enumerate(self.route):
                require_finite(f"route.{index}.x", x)
                require_finite(f"route.{index}.y", y)
        if self.committed is not None and (self.committed.ndim != 2 or self.committed.shape[1] != 2):
            raise InputError("committed", f"must be a (P, 2) centreline, got {list(self.committed.shape)}")
        if self.risk_map is not None:
            if self.risk_map.ndim != 2 or min(self.risk_map.shape) < 2:
                raise InputError("riskmap", f"must be an (H, W) map of at least 2x2, got {list(self.risk_map.shape)}")
            # One reduction instead of an elementwise check: any NaN or infinity makes the sum non-finite.
            if not math.isfinite(float(self.risk_map.sum())):
                raise InputError("riskmap", "must contain only finite costs")
        if self.memory is not None and self.risk_map is None:
            raise InputError("riskmap_id", "a hazard memory is read beside a risk map, never alone")
        if not 0.0 < require_finite("row_scale", self.row_scale) <= 1.0:
            raise InputError("row_scale", f"must lie in (0, 1], got {self.row_scale:g}")


@dataclass(frozen=True)
class TrajectoryPoint:
    x: float
    y: float
    yaw: float
    v: float
    steer: float
    lean: float


@dataclass(frozen=True)
class PlanResult:
    accel: float
    steer_rate: float
    cost: dict[str, float]
    """``total`` and each critic's weighted contribution (they add up to ``total``)."""
    terms: dict[str, float]
    """Each critic's unweighted ψ."""
    trajectory: list[TrajectoryPoint]
    feasible: bool
    feasible_rollouts: int
    rollouts: int
    message: str
    corridor: Choice | None = None
    """The corridor the plan follows, and why that one; None without a risk map (plain DWA) or where standing
    obstacles close every way (the goal's pull then steers, as without a corridor)."""
    sight: SightLimit | None = None
    """The range the map resolves and the speed it allows; None for plain DWA or with ``sight_speed`` off."""


class Planner:
    """Plans on one device; ``plan_batch`` plans many independent requests in one vectorized call."""

    def __init__(
        self,
        bike: BikeParams = BikeParams(),
        device: torch.device | str = "cpu",
        critics: Sequence[Critic] = DEFAULT_CRITICS,
        chunk: int | None = None,
        footprint: FootprintMode = "auto",
        corridors: bool = False,
    ) -> None:
        """``chunk``: most requests planned in one vectorized call (default: ``CPU_CHUNK`` on a CPU, all of them
        on a GPU). ``footprint``: how the risk under the body is read (``FootprintMode``). ``corridors``: whether
        requests with a risk map search and follow a corridor (``service/core/corridor.py``); False, the default
        (the service's ``ARAS_CORRIDOR``), is the DWA alone."""
        self.bike = bike
        self.device = torch.device(device)
        self.critics = tuple(critics)
        self.chunk = chunk or (CPU_CHUNK if self.device.type == "cpu" else MAX_CHUNK)
        if footprint not in get_args(FootprintMode):
            raise InputError("footprint", f"must be one of {get_args(FootprintMode)}, got {footprint!r}")
        self.footprint = footprint
        self.corridors = corridors

    def plan(self, request: PlanRequest) -> PlanResult:
        return self.plan_batch([request])[0]

    def plan_batch(self, requests: Sequence[PlanRequest]) -> list[PlanResult]:
        """Requests that share a rollout layout (steps, dt, sample counts, map size) run as one batch."""
        results: list[PlanResult | None] = [None] * len(requests)
        groups: dict[tuple[object, ...], list[int]] = {}
        for index, request in enumerate(requests):
            groups.setdefault(_layout(request), []).append(index)
        with torch.inference_mode():
            for indices in groups.values():
                for start in range(0, len(indices), self.chunk):
                    chunk = indices[start : start + self.chunk]
                    for index, result in zip(chunk, self._plan_group([requests[i] for i in chunk])):
                        results[index] = result
        return [result for result in results if result is not None]

    def _plan_group(self, requests: Sequence[PlanRequest]) -> list[PlanResult]:
        config = requests[0].config
        dtype, device = torch.float32, self.device
        start = self._start(requests)
        sights = [sight_limit(request, self.bike) for request in requests]
        accel, steer_rate = self.candidate_controls(requests, sights)
        rollouts = simulate(
            self.bike,
            start,
            accel,
            steer_rate,
            config.dt,
            config.steps,
            self._start_lean(requests, start),
            config.steer_pulse_s or None,
        )
        choices = [self._corridor(r) for r in requests]
        batch = self._batch(requests, start, rollouts, steer_rate, choices, sights)
        weights = [
            torch.tensor([getattr(r.config.weights, c.name) for r in requests], dtype=dtype, device=device)
            for c in self.critics
        ]
        scores = [critic.evaluate(batch) for critic in self.critics]
        total = sum(weight[:, None] * score.cost for weight, score in zip(weights, scores))
        feasible = torch.ones_like(total, dtype=torch.bool)
        for score in scores:
            if score.feasible is not None:
                feasible &= score.feasible
        sampled = feasible[:, :-1]  # the last rollout is the brake-straight fallback, not a sample
        best = torch.where(sampled, total[:, :-1], torch.full_like(total[:, :-1], float("inf"))).argmin(dim=1)
        any_feasible = sampled.any(dim=1)
        fallback = torch.full_like(best, total.shape[1] - 1)
        chosen = torch.where(any_feasible, best, fallback)
        braking = _braking_for_hazard(accel, batch.peak_risk, sampled, chosen)
        return self._results(
            requests, accel, steer_rate, rollouts, weights, scores, total, sampled, chosen, choices, braking, sights
        )

    def _corridor(self, request: PlanRequest) -> Choice | None:
        """The corridor search over the request's risk map (none without one: plain DWA stays the paper's)."""
        if request.risk_map is None or not self.corridors:
            return None
        state = request.state
        reference = ReferenceLine.of(request.route, (state.x, state.y), (request.goal_x, request.goal_y), state.yaw)
        lattice = Lattice.around(reference, state.x, state.y, state.v)
        footprint = self._footprint(request.config)
        grid = lattice_grid(
            lattice, request.risk_map, request.intrinsics, request.extrinsics, footprint, request.memory
        )
        circles = np.array([[o.x, o.y, o.radius] for o in request.obstacles], dtype=np.float64).reshape(-1, 3)
        costs = LatticeCosts(lattice, grid, circles, self.bike.width / 2, (request.goal_x, request.goal_y))
        return choose(costs, moves(lattice, self.bike), request.committed)

    def _start(self, requests: Sequence[PlanRequest]) -> torch.Tensor:
        states = [[r.state.x, r.state.y, r.state.yaw, r.state.v, r.state.steer] for r in requests]
        return torch.tensor(states, dtype=torch.float32, device=self.device)

    def candidate_controls(
        self, requests: Sequence[PlanRequest], sights: Sequence[SightLimit | None] | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The sampled ``(a, δ̇)`` of requests sharing a layout, ``(B, R + 1)`` each: the grid over the dynamic
        window, the random samples, then the brake-straight fallback.

        The window is what the bike can reach from its state: accelerations that keep the speed within
        ``[0, v_max]`` over the horizon (within the brake and throttle limits), and steering rates within the
        rider's limit and the one that keeps the lean rate in bounds at the current speed. ``v_max`` is the
        request's desired speed, or its ``sight_limit`` where that is lower (``sights``: already computed).
        """
        start = self._start(requests)
        config = requests[0].config
        dtype, device, bike = start.dtype, start.device, self.bike
        horizon = config.steps * config.dt
        speed, steer = start[:, 3], start[:, 4]
        if sights is None:
            sights = [sight_limit(request, bike) for request in requests]
        desired = torch.tensor(_desired_speeds(requests, sights), dtype=dtype, device=device)
        accel_low = torch.clamp(-speed / horizon, min=-bike.max_brake)
        accel_high = ((desired - speed) / horizon).clamp(-bike.max_brake, bike.max_accel).maximum(accel_low)
        rate_limit = bike.steer_rate_limit(speed)

        accel_grid = _unit_grid(config.accel_samples, dtype, device)
        rate_grid = _unit_grid(config.steer_rate_samples, dtype, device)
        accel_unit = accel_grid.repeat_interleave(len(rate_grid)).expand(len(requests), -1)
        rate_unit = rate_grid.repeat(len(accel_grid)).expand(len(requests), -1)
        if config.random_samples:
            random_units = [self._random_units(r.config, dtype) for r in requests]
            accel_unit = torch.cat((accel_unit, torch.stack([u[0] for u in random_units])), dim=1)
            rate_unit = torch.cat((rate_unit, torch.stack([u[1] for u in random_units])), dim=1)
        accel = accel_low[:, None] + (accel_high - accel_low)[:, None] * accel_unit
        steer_rate = rate_limit[:, None] * (2.0 * rate_unit - 1.0)
        # Fallback: brake as hard as the window allows and steer back toward straight.
        straighten = (-steer / horizon).clamp(-bike.max_steer_rate, bike.max_steer_rate)
        accel = torch.cat((accel, accel_low[:, None]), dim=1)
        steer_rate = torch.cat((steer_rate, straighten[:, None]), dim=1)
        return accel, steer_rate

    def _random_units(self, config: PlannerConfig, dtype: torch.dtype) -> tuple[torch.Tensor, torch.Tensor]:
        generator = torch.Generator().manual_seed(int(config.seed))
        units = torch.rand((2, int(config.random_samples)), generator=generator, dtype=dtype)
        return units[0].to(self.device), units[1].to(self.device)

    def _start_lean(self, requests: Sequence[PlanRequest], start: torch.Tensor) -> torch.Tensor | None:
        """The lean the first step's lean rate is measured from: the measured one where the request gives it."""
        measured = [r.state.lean for r in requests]
        if all(lean is None for lean in measured):
            return None
        model = self.bike.lean(start[:, 3], start[:, 4])
        given = torch.tensor(
            [math.nan if lean is None else lean for lean in measured], dtype=start.dtype, device=start.device
        )
        return torch.where(torch.isnan(given), model, given)

    def _batch(
        self,
        requests: Sequence[PlanRequest],
        start: torch.Tensor,
        rollouts: Rollouts,
        steer_rate: torch.Tensor,
        choices: Sequence[Choice | None],
        sights: Sequence[SightLimit | None],
    ) -> RolloutBatch:
        dtype, device = torch.float32, self.device
        waypoint_risk = tail_risk = None
        if requests[0].risk_map is not None:
            poses = rollouts.with_stopping_tail(self.bike, STOP_TAIL_POINTS)
            grid = self._grid_pays(requests[0].config, poses)
            risk = (self._grid_risk if grid else self._exact_risk)(requests, poses)
            steps = rollouts.x.shape[1]
            waypoint_risk, tail_risk = risk[:, :steps], risk[:, steps:]
        most = max((len(r.obstacles) for r in requests), default=0)
        obstacles = torch.zeros((len(requests), most, 3), dtype=dtype, device=device)
        obstacle_valid = torch.zeros((len(requests), most), dtype=torch.bool, device=device)
        for row, request in enumerate(requests):
            for column, obstacle in enumerate(request.obstacles):
                obstacles[row, column] = torch.tensor([obstacle.x, obstacle.y, obstacle.radius])
                obstacle_valid[row, column] = True
        return RolloutBatch(
            rollouts=rollouts,
            bike=self.bike,
            desired_speed=torch.tensor(_desired_speeds(requests, sights), dtype=dtype, device=device)[:, None],
            waypoint_risk=waypoint_risk,
            tail_risk=tail_risk,
            obstacles=obstacles,
            obstacle_valid=obstacle_valid,
            obstacle_influence_m=torch.tensor(
                [[r.config.obstacle_influence_m] for r in requests], dtype=dtype, device=device
            ),
            steer_rate=steer_rate,
            current_steer_rate=torch.tensor(
                [[math.nan if r.state.steer_rate is None else r.state.steer_rate] for r in requests],
                dtype=dtype,
                device=device,
            ),
            steer_rate_limit=self.bike.steer_rate_limit(start[:, 3:4]),
            **self._corridor_tensors(requests, choices, start, rollouts),
        )

    def _corridor_tensors(
        self, requests: Sequence[PlanRequest], choices: Sequence[Choice | None], start: torch.Tensor, rollouts: Rollouts
    ) -> dict[str, torch.Tensor]:
        """The goal critic's target: the request's goal, or its corridor's point as far ahead as the rollouts reach
        (``GoalCritic``); and the corridor critic's inputs: each centreline that far (``CORRIDOR_SPACING``)."""
        goals = [(r.goal_x, r.goal_y) for r in requests]
        if all(choice is None for choice in choices):
            return {"goal": torch.tensor(goals, dtype=torch.float32, device=self.device)}
        reach = torch.hypot(rollouts.x - start[:, 0, None, None], rollouts.y - start[:, 1, None, None])
        reach = reach.amax(dim=(1, 2)).tolist()
        lines = []
        for row, (choice, far) in enumerate(zip(choices, reach)):
            points = np.zeros((2, 2)) if choice is None else choice.corridor.points
            count = min(len(points), math.ceil(far / STATION_M) + 2)
            lines.append(np.concatenate((points[: count - 1 : CORRIDOR_SPACING], points[count - 1 : count])))
            if choice is not None:
                goals[row] = tuple(points[count - 1])
        longest = max(len(line) for line in lines)
        padded = [np.concatenate((line, np.repeat(line[-1:], longest - len(line), axis=0))) for line in lines]
        return {
            "goal": torch.tensor(goals, dtype=torch.float32, device=self.device),
            "corridor": torch.tensor(np.stack(padded), dtype=torch.float32, device=self.device),
            "follows_corridor": torch.tensor([[c is not None] for c in choices], device=self.device),
        }

    def _exact_risk(self, requests: Sequence[PlanRequest], poses: Poses) -> torch.Tensor:
        """The reference: every body point projected into the image and sampled, at every pose."""
        maps = torch.stack([torch.as_tensor(r.risk_map) for r in requests]).to(self.device, torch.float32)
        height, width = maps.shape[-2:]
        homography = torch.stack(
            [
                grid_homography(
                    r.intrinsics.tensor(self.device, torch.float64),
                    r.extrinsics.tensor(self.device, torch.float64),
                    height,
                    width,
                )
                for r in requests
            ]
        ).to(torch.float32)
        body = planned_body_points(self.bike, requests[0].config)
        risk = sample_body_risk(maps.unsqueeze(1), homography, poses.x, poses.y, poses.yaw, body)
        if requests[0].memory is None:  # the layout groups requests with a memory apart from those without
            return risk
        memories = [r.memory for r in requests if r.memory is not None]
        grids = torch.stack([torch.from_numpy(m.cost) for m in memories]).to(self.device, torch.float32)
        to_grid = torch.stack([_world_to_sample(m) for m in memories]).to(self.device, torch.float32)
        remembered = sample_body_risk(grids.unsqueeze(1), to_grid, poses.x, poses.y, poses.yaw, body)
        return torch.maximum(risk, remembered)

    def _grid_pays(self, config: PlannerConfig, poses: Poses) -> bool:
        """Whether the ground grid is cheaper than sampling every body point, for ``footprint="auto"``: its
        build grows with cells × heading bins, the sampling with waypoints × body points (the first request's
        poses stand for the batch's)."""
        if self.footprint != "auto":
            return self.footprint == "grid"
        x, y, margin = poses.x[0], poses.y[0], 2 * self._grid_margin(config)
        cells = (float(x.max() - x.min()) + margin) * (float(y.max() - y.min()) + margin) / DEFAULT_RESOLUTION_M**2
        _, bins, _ = heading_bins(poses.yaw[0])
        return x.numel() * config.body_samples > GRID_CELL_COST * cells * bins

    def _footprint(self, config: PlannerConfig) -> GridFootprint:
        return body_footprint(self.bike.length, self.bike.rear_overhang, self.bike.width, config.margin_m)

    def _grid_margin(self, config: PlannerConfig) -> float:
        """How far past the waypoints the grid reaches: as far as the footprint and its margin do, and more."""
        return self._footprint(config).reach + 0.5

    def _grid_risk(self, requests: Sequence[PlanRequest], poses: Poses) -> torch.Tensor:
        """One read a pose: each map warped onto the ground where its rollouts go, inflated by the body."""
        footprint, margin = self._footprint(requests[0].config), self._grid_margin(requests[0].config)
        risks = []
        for b, request in enumerate(requests):
            x, y, yaw = poses.x[b], poses.y[b], poses.yaw[b]
            grid = GroundGrid.covering(
                request.risk_map,
                request.intrinsics,
                request.extrinsics,
                x,
                y,
                request.state.yaw,
                margin,
                request.memory,
            )
            inflated = grid.inflated(footprint, *heading_bins(yaw)).to(self.device)
            risks.append(inflated.sample(x, y, yaw))
        return torch.stack(risks)

    def _results(
        self,
        requests: Sequence[PlanRequest],
        accel: torch.Tensor,
        steer_rate: torch.Tensor,
        rollouts: Rollouts,
        weights: Sequence[torch.Tensor],
        scores: Sequence[Score],
        total: torch.Tensor,
        sampled_feasible: torch.Tensor,
        chosen: torch.Tensor,
        choices: Sequence[Choice | None],
        braking: torch.Tensor,
        sights: Sequence[SightLimit | None],
    ) -> list[PlanResult]:
        rows = torch.arange(len(requests), device=chosen.device)
        # One transfer off the device for the whole batch.
        accel_c, rate_c, total_c, terms_c, weights_c, path_c, feasible_c, braking_c = (
            tensor.cpu()
            for tensor in (
                accel[rows, chosen],
                steer_rate[rows, chosen],
                total[rows, chosen],
                torch.stack([score.cost[rows, chosen] for score in scores], dim=1),
                torch.stack(list(weights), dim=1),
                rollouts.path(rows, chosen),
                sampled_feasible.sum(dim=1),
                braking,
            )
        )
        names = [critic.name for critic in self.critics]
        results = []
        for b, (request, choice, sight) in enumerate(zip(requests, choices, sights)):
            feasible_count = int(feasible_c[b])
            terms = dict(zip(names, terms_c[b].tolist()))
            cost = {"total": float(total_c[b])}
            cost.update({name: weight * terms[name] for name, weight in zip(names, weights_c[b].tolist())})
            trajectory = [TrajectoryPoint(*point) for point in path_c[b].T.tolist()]
            results.append(
                PlanResult(
                    accel=float(accel_c[b]),
                    steer_rate=float(rate_c[b]),
                    cost=cost,
                    terms=terms,
                    trajectory=trajectory,
                    feasible=feasible_count > 0,
                    feasible_rollouts=feasible_count,
                    rollouts=request.config.rollouts,
                    message=_message(feasible_count, bool(braking_c[b]), trajectory[-1].v, sight),
                    corridor=choice,
                    sight=sight,
                )
            )
        return results


BRAKING_MIN_DECEL = 0.5
"""m/s²: the least deceleration the answer calls braking (a gentler one is holding speed)."""


def _braking_for_hazard(
    accel: torch.Tensor, peak: torch.Tensor | None, sampled: torch.Tensor, chosen: torch.Tensor
) -> torch.Tensor:
    """(B,) whether the chosen rollout brakes because every feasible one that keeps its speed touches a hazard:
    a closed road, or a hazard too near to steer round. A rollout keeps its speed at the window's top acceleration
    or at 0, whichever is lower (below the desired speed the top speeds up; above it, it already slows)."""
    if peak is None:
        return torch.zeros_like(chosen, dtype=torch.bool)
    rows = torch.arange(len(chosen), device=chosen.device)
    sampled_accel = accel[:, :-1]
    holding_speed = sampled_accel >= sampled_accel.amax(dim=1, keepdim=True).clamp_max(0.0) - 1e-6
    clear_at_speed = (sampled & holding_speed & (peak[:, :-1] <= TOUCH_RISK)).any(dim=1)
    return (accel[rows, chosen] <= -BRAKING_MIN_DECEL) & ~clear_at_speed


def sight_limit(request: PlanRequest, bike: BikeParams) -> SightLimit | None:
    """The range the request's map resolves straight ahead and the speed from which the bike stops within it at its
    braking limit (``service/core/sight.py``); None for plain DWA or with ``sight_speed`` off."""
    if request.risk_map is None or not request.config.sight_speed:
        return None
    state = request.state
    height, width = request.risk_map.shape
    range_m = resolved_range_m(
        request.intrinsics, request.extrinsics, (state.x, state.y, state.yaw), (height, width), request.row_scale
    )
    speed = stopping_speed(range_m, bike.max_brake)
    return SightLimit(range_m, speed, speed < request.config.desired_speed)


def held_speed(request: PlanRequest, sight: SightLimit | None) -> float:
    """The request's v_max: its desired speed, held to its ``sight_limit`` where that is lower."""
    return request.config.desired_speed if sight is None else min(request.config.desired_speed, sight.speed)


def _desired_speeds(requests: Sequence[PlanRequest], sights: Sequence[SightLimit | None]) -> list[float]:
    return [held_speed(request, sight) for request, sight in zip(requests, sights)]


def _message(feasible_count: int, braking_for_hazard: bool, final_speed: float, sight: SightLimit | None) -> str:
    if not feasible_count:
        message = "no feasible rollout: braking straight"
    elif braking_for_hazard:
        message = (
            f"best of {feasible_count} feasible rollouts: braking to {final_speed:.1f} m/s, as every one that keeps "
            "its speed touches a hazard or its margin"
        )
    else:
        message = f"best of {feasible_count} feasible rollouts"
    if sight is not None and sight.limits:
        message += (
            f"; speed held to {sight.speed:.1f} m/s, from which the bike stops within the {sight.range_m:.0f} m "
            "the map resolves"
        )
    return message


def _unit_grid(count: int, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """``count`` evenly spaced points across [0, 1]; a single sample sits mid-window."""
    if count == 1:
        return torch.full((1,), 0.5, dtype=dtype, device=device)
    return torch.linspace(0.0, 1.0, int(count), dtype=dtype, device=device)


def planned_body_points(bike: BikeParams, config: PlannerConfig) -> list[BodyPoint]:
    """The body points a plan with ``config`` samples the risk map at."""
    return body_points(
        bike.length,
        bike.rear_overhang,
        bike.width,
        int(config.longitudinal_samples),
        int(config.lateral_samples),
        config.margin_m,
    )


def _world_to_sample(grid: GroundGrid) -> torch.Tensor:
    """World ground ``[x, y, 1]`` to a grid's grid_sample coordinates (align_corners=True), for
    ``sample_body_risk``: an affine map, so its depth is 1 everywhere and nothing is behind a camera."""
    rows, cols = grid.cost.shape
    to_sample = np.array([[2.0 / (cols - 1), 0.0, -1.0], [0.0, 2.0 / (rows - 1), -1.0], [0.0, 0.0, 1.0]])
    return torch.from_numpy(to_sample @ np.linalg.inv(grid.cell_to_world()))


def _layout(request: PlanRequest) -> tuple[object, ...]:
    """Requests with equal layouts can share tensors: same steps and dt, sample counts, map and memory size."""
    config = request.config
    map_shape = None if request.risk_map is None else tuple(request.risk_map.shape)
    memory_shape = None if request.memory is None else request.memory.cost.shape
    return (
        config.steps,
        config.dt,
        config.accel_samples,
        config.steer_rate_samples,
        config.random_samples,
        config.lateral_samples,
        config.longitudinal_samples,
        config.margin_m,
        config.steer_pulse_s,
        map_shape,
        memory_shape,
    )
