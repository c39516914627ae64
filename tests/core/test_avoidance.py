"""Avoiding a small pothole: risk under the whole body, rollouts that swerve, and a swerve kept once begun."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from service.core.dynamics import BikeParams, simulate, steering_time
from service.core.planner import BikeState, Planner, PlannerConfig, PlanRequest
from service.core.risk_sampling import MARGIN_WEIGHTS, body_points
from service.synthetic import Pothole, road_scene

BIKE = BikeParams()


def test_body_points_cover_the_footprint_and_a_weighted_margin_beyond_it():
    points = body_points(2.0, 0.5, 0.8, longitudinal=3, lateral=3, margin=0.6)
    assert sorted({a for a, _, w in points if w == 1.0}) == [-0.5, 0.5, 1.5]
    assert sorted({c for _, c, w in points if w == 1.0}) == [-0.4, 0.0, 0.4]
    beyond = sorted((a, c, w) for a, c, w in points if w != 1.0)
    expected = [(0.5, s * (0.4 + 0.3 * (k + 1)), w) for k, w in enumerate(MARGIN_WEIGHTS) for s in (-1, 1)]
    assert np.allclose(beyond, sorted(expected))
    assert len(points) == 9 + 4
    assert body_points(2.0, 0.5, 0.8, longitudinal=1, lateral=1) == [(0.0, 0.0, 1.0)]


def test_a_steering_pulse_returns_the_steering_and_keeps_the_heading_it_gained():
    times = torch.arange(0, 31, dtype=torch.float64) * 0.1
    acting = steering_time(times, 0.6)
    assert float(acting.max()) == pytest.approx(0.6) and float(acting[-1]) == 0.0
    assert torch.equal(steering_time(times, None), times)
    start = torch.tensor([[0.0, 0.0, 0.0, 8.0, 0.0]])
    rollout = simulate(BIKE, start, torch.zeros(1, 1), torch.full((1, 1), 0.1), 0.1, 30, steer_pulse_s=0.6)
    assert abs(float(rollout.steer[0, -1, 0])) < 1e-6
    heading = float(rollout.yaw[0, -1, 0])
    assert heading > 0.01 and abs(float(rollout.yaw[0, 15, 0]) - heading) < 1e-6  # straight on after the swerve


def _request(pothole: Pothole, steer_rate: float | None = None, **config: float) -> PlanRequest:
    """A plan at 8 m/s from the origin toward a goal 60 m ahead, over ``pothole``'s mask as the risk map."""
    scene = road_scene([pothole])
    return PlanRequest(
        state=BikeState(x=0.0, y=0.0, yaw=0.0, v=8.0, steer=0.0, steer_rate=steer_rate),
        goal_x=60.0,
        goal_y=0.0,
        intrinsics=scene.intrinsics,
        extrinsics=scene.extrinsics,
        risk_map=scene.masks[0].astype(np.float32) * 1.5,
        config=PlannerConfig(desired_speed=8.0, **config),
    )


def _plan_around(ahead_m: float, planner: Planner | None = None, **config: float) -> float:
    return (
        (planner or Planner())
        .plan(_request(Pothole(x=ahead_m, y=0.0, semi_x=0.6, semi_y=0.4, depth=0.06), **config))
        .steer_rate
    )


def test_swerve_rollouts_start_avoiding_a_far_pothole_with_a_real_steering_rate():
    limit = float(BIKE.steer_rate_limit(torch.tensor(8.0)))
    step = 2 * limit / (PlannerConfig().steer_rate_samples - 1)
    # Held for the whole horizon (the paper's DWA), the smallest steering rate already "clears" a pothole
    # 18 m ahead, so the planner steers by one grid step at most and puts the swerve off.
    # (With the exact body points: the ground grid's footprint is continuous and a little wider, so it steers more.)
    assert abs(_plan_around(18.0, Planner(footprint="exact"), steer_pulse_s=0.0, margin_m=0.0)) <= step * 1.01
    assert abs(_plan_around(18.0)) >= 2 * step * 0.99


def test_the_body_length_catches_a_pothole_that_falls_between_waypoints():
    small = Pothole(x=9.0, y=0.0, semi_x=0.25, semi_y=0.25, depth=0.06)
    straight = dict(accel_samples=1, steer_rate_samples=1, margin_m=0.0)
    # Waypoints every 0.8 m: at 8 m/s from x = 0 they land at 0.8 k; 9.0 is 0.2 m from 8.8 and 9.6 is past it.
    exact = Planner(footprint="exact")  # the body points' sampler; the ground grid's footprint is continuous
    point = exact.plan(_request(small, longitudinal_samples=1, **straight))
    body = exact.plan(_request(small, longitudinal_samples=2, **straight))
    assert (
        point.terms["risk"]
        == 0.0
        < body.terms["risk"]
        <= Planner(footprint="grid").plan(_request(small, **straight)).terms["risk"]
    )


def test_a_swerve_once_begun_is_kept_when_both_ways_round_cost_the_same():
    # The DWA's own continuity; with a corridor, commitment across a stream's requests keeps the side
    # (tests/core/test_corridor.py).
    pothole = Pothole(x=14.0, y=0.0, semi_x=0.6, semi_y=0.4, depth=0.06)
    plan = Planner(corridors=False).plan
    assert (
        plan(_request(pothole, steer_rate=0.1)).steer_rate > 0.0 > plan(_request(pothole, steer_rate=-0.1)).steer_rate
    )
