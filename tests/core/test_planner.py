import math
from dataclasses import replace

import pytest
import torch

from service.bench.reference import reference_score
from service.core.errors import InputError
from service.core.fusion import FusionWeights, Hazard, fuse_risk_map
from service.core.planner import (
    BikeState,
    CostWeights,
    Obstacle,
    Planner,
    PlannerConfig,
    PlanRequest,
    held_speed,
    sight_limit,
)
from service.synthetic import Pothole, RoadScene, road_scene

BLOB = Pothole(x=24.0, y=0.0, semi_x=1.0, semi_y=0.7, depth=0.08)
SCENE = road_scene([BLOB])
HEIGHT, WIDTH = SCENE.depth.shape
STATE = BikeState(x=0.0, y=0.0, yaw=0.0, v=10.0, steer=0.0)
PLANNER = Planner()
EXACT = Planner(footprint="exact", corridors=False)  # the DWA alone: what the reference loop scores
"""Samples every body point in the image, as the per-rollout reference loop does."""


def _risk(weights: FusionWeights = FusionWeights(), scene: RoadScene = SCENE) -> torch.Tensor:
    hazard = Hazard("pothole", scene.masks[0], vlm_risk=0.9, confidence=0.9, depth_m=0.08)
    return fuse_risk_map([hazard], HEIGHT, WIDTH, weights).cost


def _request(risk_map=None, **kwargs) -> PlanRequest:
    fields = {
        "state": STATE,
        "goal_x": 60.0,
        "goal_y": 0.0,
        "intrinsics": SCENE.intrinsics,
        "extrinsics": SCENE.extrinsics,
        "risk_map": risk_map,
    }
    fields.update(kwargs)
    return PlanRequest(**fields)


def _touches_blob(trajectory) -> bool:
    """Whether the body (half-width from the centre line) ever overlaps the elliptic blob."""
    half = PLANNER.bike.width / 2
    return any(
        ((p.x - BLOB.x) / (BLOB.semi_x + half)) ** 2 + ((p.y - BLOB.y) / (BLOB.semi_y + half)) ** 2 <= 1.0
        for p in trajectory
    )


def test_an_empty_map_drives_straight_to_the_goal():
    result = PLANNER.plan(_request(torch.zeros(HEIGHT, WIDTH)))
    assert result.feasible and result.steer_rate == 0.0
    assert result.accel > 0  # below the desired speed, so it speeds up
    assert all(abs(p.y) < 1e-6 for p in result.trajectory)


def test_the_risk_map_steers_around_a_blob_that_plain_dwa_drives_through():
    dwa = PLANNER.plan(_request())
    assert _touches_blob(dwa.trajectory) and dwa.steer_rate == 0.0
    for weights in (FusionWeights(), FusionWeights().without_vlm()):  # the full map and the "w/o VLM" ablation
        risk_aware = PLANNER.plan(_request(_risk(weights)))
        assert risk_aware.feasible and risk_aware.steer_rate != 0.0
        assert not _touches_blob(risk_aware.trajectory)
        assert risk_aware.terms["risk"] == 0.0
        # Plain DWA's choice, scored on the same map, is the riskier one.
        on_map = reference_score(PLANNER.bike, _request(_risk(weights)), dwa.accel, dwa.steer_rate)
        assert on_map.terms["risk"] > 0.0


@pytest.mark.parametrize("steer_rate", [None, 0.05])
def test_costs_match_the_per_rollout_reference_loop(steer_rate: float | None):
    """The exact footprint sampler is the reference loop vectorized; the ground grid is held to it elsewhere."""
    obstacles = (Obstacle(30.0, 3.0, 1.0),)
    config = PlannerConfig(accel_samples=7, steer_rate_samples=9, random_samples=20, seed=3)
    state = BikeState(x=1.0, y=0.5, yaw=0.05, v=9.0, steer=0.01, lean=0.05, steer_rate=steer_rate)
    request = _request(_risk(), state=state, obstacles=obstacles, config=config)
    result = EXACT.plan(request)
    accel, steer_rate = EXACT.candidate_controls([request])
    v_max = held_speed(request, sight_limit(request, PLANNER.bike))
    scores = [
        reference_score(PLANNER.bike, request, a, r, v_max)
        for a, r in zip(accel[0, :-1].tolist(), steer_rate[0, :-1].tolist())
    ]
    assert len(scores) == result.rollouts == 7 * 9 + 20
    best = min((s for s in scores if s.feasible), key=lambda s: s.total)
    assert result.cost["total"] == pytest.approx(best.total, rel=1e-4)
    chosen = reference_score(PLANNER.bike, request, result.accel, result.steer_rate, v_max)
    for name, value in chosen.terms.items():
        assert result.terms[name] == pytest.approx(value, rel=1e-3, abs=1e-4), name
    assert result.feasible_rollouts == sum(s.feasible for s in scores)


def test_cost_breakdown_adds_up_and_the_trajectory_is_the_horizon():
    result = PLANNER.plan(_request(_risk()))
    assert sum(v for k, v in result.cost.items() if k != "total") == pytest.approx(result.cost["total"], rel=1e-5)
    assert len(result.trajectory) == PlannerConfig().steps
    assert result.rollouts == 441


def test_plain_dwa_keeps_clear_of_obstacle_circles():
    obstacle = Obstacle(BLOB.x, 0.0, 0.8)
    result = PLANNER.plan(_request(obstacles=(obstacle,)))
    clearance = min(math.hypot(p.x - obstacle.x, p.y - obstacle.y) for p in result.trajectory)
    assert result.feasible and clearance >= obstacle.radius + PLANNER.bike.width / 2
    assert result.cost["obstacle"] >= 0.0


def test_with_no_feasible_rollout_it_brakes_straight_and_says_so():
    inside_obstacle = Obstacle(0.0, 0.0, 5.0)
    state = BikeState(x=0.0, y=0.0, yaw=0.0, v=10.0, steer=0.02)
    result = PLANNER.plan(_request(state=state, obstacles=(inside_obstacle,)))
    assert not result.feasible and result.feasible_rollouts == 0
    assert "braking straight" in result.message
    horizon = PlannerConfig().horizon_s
    assert result.accel == pytest.approx(max(-PLANNER.bike.max_brake, -10.0 / horizon))
    assert result.steer_rate == pytest.approx(-0.02 / horizon)


def test_a_batch_plans_like_one_request_at_a_time():
    requests = [
        _request(_risk()),
        _request(),
        _request(_risk(), state=BikeState(x=0.0, y=0.0, yaw=0.02, v=6.0, steer=0.0), goal_y=3.0),
        _request(_risk(), config=PlannerConfig(accel_samples=5, steer_rate_samples=5)),
    ]
    batched = PLANNER.plan_batch(requests)
    for request, result in zip(requests, batched):
        alone = PLANNER.plan(request)
        assert (result.accel, result.steer_rate) == pytest.approx((alone.accel, alone.steer_rate), abs=1e-6)
        assert result.cost["total"] == pytest.approx(alone.cost["total"], rel=1e-5)


def test_random_samples_are_deterministic_for_a_seed():
    config = PlannerConfig(accel_samples=3, steer_rate_samples=3, random_samples=200, seed=7)
    first, second = (PLANNER.plan(_request(_risk(), config=config)) for _ in range(2))
    assert first == second
    assert first.rollouts == 209
    reseeded = PlannerConfig(accel_samples=3, steer_rate_samples=3, random_samples=200, seed=8)
    same = PLANNER.candidate_controls([_request(config=config)])
    other = PLANNER.candidate_controls([_request(config=reseeded)])
    assert torch.equal(same[0], PLANNER.candidate_controls([_request(config=config)])[0])
    assert not torch.equal(same[0][:, 9:-1], other[0][:, 9:-1])  # the grid is shared, the random part is not


def test_controls_stay_within_the_bikes_limits():
    for v in (0.0, 2.0, 10.0, 30.0):
        result = PLANNER.plan(_request(_risk(), state=BikeState(0.0, 0.0, 0.0, v, 0.0)))
        slack = 1e-5  # float32 on the device
        assert -PLANNER.bike.max_brake - slack <= result.accel <= PLANNER.bike.max_accel + slack
        assert abs(result.steer_rate) <= PLANNER.bike.max_steer_rate + slack
        assert all(p.v >= 0 for p in result.trajectory)


@pytest.mark.parametrize(
    ("build", "field"),
    [
        (lambda: BikeState(0.0, 0.0, 0.0, float("nan"), 0.0), "state.v"),
        (lambda: BikeState(0.0, 0.0, 0.0, -1.0, 0.0), "state.v"),
        (lambda: BikeState(0.0, float("inf"), 0.0, 1.0, 0.0), "state.y"),
        (lambda: BikeState(0.0, 0.0, 0.0, 1.0, 2.0), "state.steer"),
        (lambda: BikeState(0.0, 0.0, 0.0, 1.0, 0.0, lean=-1.6), "state.lean"),
        (lambda: _request(goal_x=float("inf")), "goal.x"),
        (lambda: PlannerConfig(accel_samples=1000), "planner.accel_samples"),
        (lambda: PlannerConfig(lateral_samples=2), "planner.lateral_samples"),
        (lambda: PlannerConfig(steer_rate_samples=2.5), "planner.steer_rate_samples"),
        (lambda: PlannerConfig(horizon_s=10.0, dt=0.02), "planner.horizon_s"),
        (lambda: CostWeights(risk=-1.0), "planner.weights.risk"),
        (lambda: PlannerConfig(random_samples=20_000, horizon_s=10.0, dt=0.05), "planner"),
        (lambda: Obstacle(1.0, 1.0, 0.0), "obstacles.radius"),
        (lambda: _request(torch.full((HEIGHT, WIDTH), float("nan"))), "riskmap"),
        (lambda: _request(torch.zeros(3)), "riskmap"),
    ],
)
def test_bad_input_names_the_field(build, field):
    with pytest.raises(InputError) as error:
        build()
    assert error.value.field == field


def _closed_road_request(**config) -> PlanRequest:
    """10 m/s toward a pothole that spans the whole road 21 m ahead: stopping takes 15 m within the window."""
    trench = Pothole(x=22.0, y=0.0, semi_x=1.0, semi_y=12.0, depth=0.08)
    scene = road_scene([trench])
    return _request(_risk(scene=scene), extrinsics=scene.extrinsics, config=PlannerConfig(**config))


@pytest.mark.parametrize("corridors", [False, True])
def test_a_closed_road_is_braked_for_and_the_answer_says_so(corridors: bool):
    result = Planner(corridors=corridors).plan(_closed_road_request())
    assert result.feasible and result.accel <= -1.0
    assert result.terms["peak_risk"] == 0.0  # it stops short, touching nothing
    assert (
        "braking to" in result.message
        and "every one that keeps its speed touches a hazard or its margin" in result.message
    )
    assert result.trajectory[-1].v == pytest.approx(max(0.0, 10.0 + 3.0 * result.accel), abs=1e-3)


def test_braking_leaves_room_to_stop_before_a_hazard_past_the_horizon():
    """A trench across the road 29 m ahead at 10 m/s: braking gently ends the 3 s just short of it, still too fast to
    stop before it. The stopping tail counts it; the reference loop counts it alike."""
    trench = Pothole(x=30.0, y=0.0, semi_x=1.0, semi_y=12.0, depth=0.08)
    scene = road_scene([trench])
    request = _request(_risk(scene=scene), extrinsics=scene.extrinsics)
    result = EXACT.plan(request)
    end, bike = result.trajectory[-1], EXACT.bike
    nose_at_stop = end.x + end.v**2 / (2 * bike.max_brake) + bike.length - bike.rear_overhang
    assert nose_at_stop < trench.x - trench.semi_x
    assert result.terms["peak_risk"] == 0.0
    # One sampled rollout, mid-window: it brakes gently and ends its 3 s short of the trench, and its tail runs in.
    gentle = replace(request, config=PlannerConfig(accel_samples=1, steer_rate_samples=1))
    planned = EXACT.plan(gentle)
    reference = reference_score(
        bike, gentle, planned.accel, planned.steer_rate, held_speed(gentle, sight_limit(gentle, bike))
    )
    assert planned.accel > -2.0 and reference.terms["peak_risk"] > 0.5
    assert planned.terms["peak_risk"] == pytest.approx(reference.terms["peak_risk"], rel=1e-3)


def test_the_papers_mean_risk_alone_rides_into_a_closed_road():
    # The trench costs a few waypoints of 30 in the mean: less than the goal distance braking loses.
    mean_only = PLANNER.plan(_closed_road_request(weights=CostWeights(peak_risk=0.0)))
    assert mean_only.terms["peak_risk"] > 1.0 and mean_only.accel > -1.0
    assert "braking" not in mean_only.message


def test_a_plan_that_steers_clear_does_not_call_it_braking():
    result = PLANNER.plan(_request(_risk()))
    assert result.terms["peak_risk"] == 0.0
    assert result.message.startswith(f"best of {result.feasible_rollouts} feasible rollouts")
    assert "braking" not in result.message
