"""The corridor search before the DWA: the way through over a longer horizon, kept across a stream's requests."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from service.core.corridor import (
    _QUINTIC_PEAK_CHANGE,
    _QUINTIC_PEAK_CURVATURE,
    OFFSET_STEP_M,
    STATION_M,
    Lattice,
    ReferenceLine,
    moves,
)
from service.core.critics import DEFAULT_CRITICS, CorridorCritic, RolloutBatch
from service.core.dynamics import GRAVITY, BikeParams, simulate
from service.core.errors import InputError
from service.core.planner import BikeState, Obstacle, Planner, PlannerConfig, PlanRequest, PlanResult
from service.synthetic import Pothole, road_scene

BIKE = BikeParams()
PLANNER = Planner(corridors=True)


def _wall(x: float, gaps: tuple[float, ...], width: float = 5.6) -> list[Pothole]:
    """Potholes across the road at ``x``, from -width to +width, but for a clear gap of 2.3 m at each of ``gaps``."""
    return [
        Pothole(x=x, y=float(y), semi_x=0.5, semi_y=0.45, depth=0.06)
        for y in np.arange(-width, width + 1e-6, 0.8)
        if all(abs(y - gap) > 1.5 for gap in gaps)
    ]


def _plan(
    potholes: list[Pothole],
    speed: float = 8.0,
    goal: tuple[float, float] = (60.0, 0.0),
    hazard_risk: float = 1.5,
    **request: object,
) -> PlanResult:
    scene = road_scene(potholes)
    risk = np.zeros(scene.depth.shape, dtype=np.float32)
    for mask in scene.masks:
        risk[mask] = hazard_risk
    return PLANNER.plan(
        PlanRequest(
            state=BikeState(x=0.0, y=0.0, yaw=0.0, v=speed, steer=0.0),
            goal_x=goal[0],
            goal_y=goal[1],
            intrinsics=scene.intrinsics,
            extrinsics=scene.extrinsics,
            risk_map=risk,
            config=PlannerConfig(desired_speed=speed),
            **request,
        )
    )


IN_GAP_M = 2.3 / 2 - BIKE.width / 2
"""How far from a gap's middle the body's centre line may pass and keep the body inside it."""


def _offset_at(result: PlanResult, x: float) -> float:
    """The corridor's lateral position (world y) where it passes ``x``."""
    assert result.corridor is not None
    points = result.corridor.corridor.points
    return float(np.interp(x, points[:, 0], points[:, 1]))


@pytest.mark.parametrize("gap", [2.0, -2.0])
def test_the_one_gap_aside_and_ahead_is_found_and_the_dwa_steers_for_it(gap: float):
    result = _plan(_wall(22.0, (gap,)))
    assert result.corridor is not None and result.corridor.reason == "none"
    assert _offset_at(result, 22.0) == pytest.approx(gap, abs=IN_GAP_M)
    assert math.copysign(1.0, result.steer_rate) == math.copysign(1.0, gap)
    assert result.terms["corridor"] < 0.5
    # The goal's pull is to the corridor's point as far ahead as the rollouts reach: short of the goal 60 m on.
    end, points = result.trajectory[-1], result.corridor.corridor.points
    distances = np.hypot(points[:, 0] - end.x, points[:, 1] - end.y)
    assert result.terms["goal"] == pytest.approx(float(distances[np.flatnonzero(points[:, 0] > end.x)[0]]), abs=1.5)
    assert result.terms["goal"] < 5.0


def test_a_gap_the_body_fits_through_is_ridden_at_speed_not_braked_short_of():
    # 1.5 m between two potholes: the body (0.8 m) fits, its margin touches a little. Stopping short touches
    # nothing, so only the pull to the corridor's end makes riding on through it worth more.
    result = _plan([Pothole(x=20.0, y=side * 2.25, semi_x=0.6, semi_y=1.5, depth=0.06) for side in (-1, 1)])
    assert result.corridor is not None and abs(_offset_at(result, 20.0)) < 0.2
    assert result.accel >= 0.0 and result.trajectory[-1].v == pytest.approx(8.0, abs=0.1)


def test_staggered_potholes_are_threaded_without_touching_any():
    potholes = _wall(18.0, (2.0,)) + _wall(38.0, (-1.5,))
    result = _plan(potholes, speed=6.0)
    assert _offset_at(result, 18.0) == pytest.approx(2.0, abs=IN_GAP_M)
    assert _offset_at(result, 38.0) == pytest.approx(-1.5, abs=IN_GAP_M)
    # Straight through would cross both walls (1.5 over 3 m each); the corridor pays only for leaving the line.
    assert result.corridor is not None and result.corridor.corridor.cost < 3.0


def test_a_corridor_never_runs_through_a_standing_obstacle():
    gaps = (-2.0, 2.0)
    free = _plan(_wall(22.0, gaps))
    taken = _offset_at(free, 22.0)
    blocked = _plan(_wall(22.0, gaps), obstacles=(Obstacle(22.0, taken, 0.3),))
    assert _offset_at(blocked, 22.0) == pytest.approx(-taken, abs=IN_GAP_M)
    points = blocked.corridor.corridor.points
    assert np.hypot(points[:, 0] - 22.0, points[:, 1] - taken).min() > 0.3 + BIKE.width / 2


def test_a_gap_too_close_aside_for_the_lean_rate_at_speed_is_not_taken():
    # At 13 m/s a 2 m move takes about 30 m of road (lean rate 40°/s): a gap 12 m ahead is out of reach.
    result = _plan(_wall(12.0, (2.0,)), speed=13.0)
    assert abs(_offset_at(result, 12.0)) < 1.0
    assert _offset_at(_plan(_wall(12.0, (2.0,)), speed=3.0), 12.0) == pytest.approx(2.0, abs=IN_GAP_M)


@pytest.mark.parametrize("speed", [1.0, 2.0, 4.0, 8.0, 13.0])
def test_every_move_keeps_within_the_lean_steering_and_their_rate_limits(speed: float):
    lattice = Lattice.around(ReferenceLine.of(None, (0.0, 0.0), (90.0, 0.0), 0.0), 0.0, 0.0, speed)
    # Curvature: the lean's, or the steering lock's at a crawl; its change along the way: the lean rate's, or the
    # rider's steering rate (δ̇ / (L·v) near upright) at a crawl.
    max_curvature = min(GRAVITY * math.tan(BIKE.max_lean) / speed**2, math.tan(BIKE.max_steer) / BIKE.wheelbase)
    max_change = min(GRAVITY * BIKE.max_lean_rate / speed**3, BIKE.max_steer_rate / (BIKE.wheelbase * speed))
    for move in moves(lattice, BIKE):
        if move.cells == 0:
            continue
        shift, length = abs(move.cells) * OFFSET_STEP_M, len(move.path) * STATION_M
        assert _QUINTIC_PEAK_CURVATURE * shift / length**2 <= max_curvature + 1e-9
        assert _QUINTIC_PEAK_CHANGE * shift / length**3 <= max_change + 1e-9
        assert move.path[-1] == move.cells


def test_on_a_bend_the_corridor_follows_the_route():
    radius = 60.0  # a left bend from the bike's position: the route is its centre line
    angles = np.linspace(0.0, 1.2, 40)
    route = [(radius * math.sin(a), radius * (1.0 - math.cos(a))) for a in angles]
    result = _plan([], route=route, goal=route[30])
    points = result.corridor.corridor.points
    from_centre = np.hypot(points[:, 0], points[:, 1] - radius)
    assert np.abs(from_centre - radius).max() < 0.3
    assert points[-1, 1] > 10.0  # well round the bend, not straight on


def test_the_horizon_ends_where_the_route_or_without_one_the_goal_does():
    # A wall but for a gap 2 m left, 30 m ahead: within the horizon at 8 m/s (48 m), beyond a route that ends at 20 m
    # or, without a route, a goal 18 m ahead. Past either the corridor prices nothing, and keeps to its line.
    wall = _wall(30.0, (2.0,))
    short_route = [(x, 0.0) for x in np.arange(-2.0, 20.1, 2.0)]
    long_route = [(x, 0.0) for x in np.arange(-2.0, 80.1, 2.0)]
    for route, goal, end in ((short_route, (40.0, 0.0), 20.0), (None, (18.0, 0.0), 18.0)):
        points = _plan(wall, route=route, goal=goal).corridor.corridor.points
        assert points[-1, 0] == pytest.approx(end, abs=STATION_M)
        assert np.abs(points[:, 1]).max() < 0.1
    # A goal nearer than a route's end is only what the DWA steers for (a carrot round a bend): the route goes on.
    for route, goal in ((long_route, (18.0, 0.0)), (None, (70.0, 0.0))):
        beyond = _plan(wall, route=route, goal=goal)
        assert beyond.corridor.corridor.points[-1, 0] > 40.0
        assert _offset_at(beyond, 30.0) == pytest.approx(2.0, abs=IN_GAP_M)


def _committed(result: PlanResult) -> np.ndarray:
    assert result.corridor is not None
    return result.corridor.corridor.points


def test_of_two_equal_gaps_the_committed_one_is_kept_and_a_blocked_one_is_left():
    gaps = (-2.0, 2.0)
    first = _plan(_wall(22.0, gaps))
    side = _offset_at(first, 22.0)
    other = _committed(first) * np.array([1.0, -1.0])  # the mirror image: the other gap, as good
    kept = _plan(_wall(22.0, gaps), committed=other)
    assert kept.corridor.reason == "kept" and _offset_at(kept, 22.0) == pytest.approx(-side, abs=IN_GAP_M)
    blocked = _plan(_wall(22.0, gaps), committed=other, obstacles=(Obstacle(22.0, -side, 0.3),))
    assert blocked.corridor.reason == "old infeasible"
    assert _offset_at(blocked, 22.0) == pytest.approx(side, abs=IN_GAP_M)


def test_the_corridor_leads_to_a_goal_within_its_horizon():
    result = _plan([], goal=(30.0, 1.5))
    assert _offset_at(result, 30.0) == pytest.approx(1.5, abs=0.15)


def test_a_committed_corridor_into_a_wall_gives_way_to_a_clearly_cheaper_one():
    straight = np.stack((np.arange(0.0, 60.0), np.zeros(60)), axis=1)
    result = _plan(_wall(22.0, (2.0,)), committed=straight)
    assert result.corridor.reason == "new" and _offset_at(result, 22.0) == pytest.approx(2.0, abs=IN_GAP_M)


def test_a_committed_corridor_that_touches_a_hazard_gives_way_to_a_clear_one_however_little_cheaper():
    """A way committed before the hazard was mapped, straight through a low-risk pothole 4 m across: the way round
    costs less, but not clearly (SWITCH_RATIO, SWITCH_MARGIN); commitment does not keep a way that touches."""
    straight = np.stack((np.arange(0.0, 60.0), np.zeros(60)), axis=1)
    wide = [Pothole(x=22.0, y=0.0, semi_x=0.5, semi_y=2.0, depth=0.06)]
    result = _plan(wide, hazard_risk=0.5, committed=straight)
    assert result.corridor.reason == "old infeasible"
    assert abs(_offset_at(result, 22.0)) > 2.0 + BIKE.width / 2
    kept = _plan(wide, hazard_risk=0.5, committed=straight + np.array([0.0, 2.6]))  # a clear way round is kept
    assert kept.corridor.reason == "kept"


def test_plain_dwa_answers_are_those_of_the_planner_without_the_corridor_critic():
    request = PlanRequest(
        state=BikeState(x=0.0, y=0.2, yaw=0.05, v=9.0, steer=0.01, steer_rate=0.02),
        goal_x=50.0,
        goal_y=3.0,
        intrinsics=road_scene([]).intrinsics,
        extrinsics=road_scene([]).extrinsics,
        obstacles=(Obstacle(20.0, 1.0, 0.5),),
    )
    before = Planner(critics=[c for c in DEFAULT_CRITICS if c.name != "corridor"]).plan(request)
    after = PLANNER.plan(request)
    assert after.corridor is None and after.terms["corridor"] == 0.0
    assert (after.accel, after.steer_rate, after.trajectory) == (before.accel, before.steer_rate, before.trajectory)
    assert {k: v for k, v in after.cost.items() if k != "corridor"} == before.cost


def _batch(y_offset: float, follows: bool) -> RolloutBatch:
    start = torch.tensor([[0.0, y_offset, 0.0, 8.0, 0.0]])
    rollouts = simulate(BIKE, start, torch.zeros(1, 1), torch.zeros(1, 1), 0.1, 30)
    line = torch.stack((torch.arange(0.0, 40.0, 2.0), torch.zeros(20)), dim=1)[None]
    return RolloutBatch(
        rollouts=rollouts,
        bike=BIKE,
        goal=torch.tensor([[40.0, 0.0]]),
        desired_speed=torch.tensor([[8.0]]),
        waypoint_risk=None,
        obstacles=torch.zeros(1, 0, 3),
        obstacle_valid=torch.zeros(1, 0, dtype=torch.bool),
        obstacle_influence_m=torch.tensor([[2.0]]),
        steer_rate=torch.zeros(1, 1),
        current_steer_rate=torch.full((1, 1), math.nan),
        steer_rate_limit=torch.tensor([[0.1]]),
        corridor=line,
        follows_corridor=torch.tensor([[follows]]),
    )


def test_the_corridor_critic_is_the_mean_distance_to_the_centreline():
    assert float(CorridorCritic().evaluate(_batch(0.0, True)).cost) == pytest.approx(0.0, abs=1e-5)
    assert float(CorridorCritic().evaluate(_batch(1.5, True)).cost) == pytest.approx(1.5, abs=1e-4)
    assert float(CorridorCritic().evaluate(_batch(1.5, False)).cost) == 0.0


@pytest.mark.parametrize(
    ("route", "field"),
    [([(0.0, 0.0)], "route"), ([(0.0, 0.0)] * 513, "route"), ([(0.0, 0.0), (math.nan, 1.0)], "route.1.x")],
)
def test_a_bad_route_names_its_field(route, field):
    with pytest.raises(InputError) as raised:
        _plan([], route=route)
    assert raised.value.field == field
