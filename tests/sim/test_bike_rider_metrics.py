"""The simulator's truth bike, rider model and trial metrics, against hand-computed cases."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from clients.sim.bike import BikeState, ProcessNoise, TruthBike
from clients.sim.metrics import TrialMetrics, TrialRecord, aggregate, trial_metrics
from clients.sim.rider import Rider
from clients.sim.world import Hazard
from service.core.dynamics import GRAVITY, BikeParams

PARAMS = BikeParams()
QUIET = ProcessNoise(0.0, 0.0, 0.0)
DT = 0.05


def _drive(bike: TruthBike, state: BikeState, accel: float, steer_rate: float, steps: int) -> list[BikeState]:
    states = [state]
    for _ in range(steps):
        states.append(bike.step(states[-1], accel, steer_rate, DT))
    return states


def _quiet_bike(seed: int = 0) -> TruthBike:
    return TruthBike(PARAMS, noise=QUIET, rng=np.random.default_rng(seed))


# --- truth bike -------------------------------------------------------------------------------------------------


def test_straight_line_at_constant_speed_stays_straight():
    end = _drive(_quiet_bike(), BikeState(1.0, 2.0, 0.0, 10.0, 0.0, 0.0), 0.0, 0.0, 100)[-1]
    assert end.x == pytest.approx(1.0 + 10.0 * 100 * DT)
    assert (end.y, end.yaw, end.lean, end.v) == (2.0, 0.0, 0.0, 10.0)


def test_braking_stops_and_never_reverses():
    states = _drive(_quiet_bike(), BikeState(0.0, 0.0, 0.0, 10.0, 0.0, 0.0), -100.0, 0.0, 80)
    speeds = [s.v for s in states]
    assert min(speeds) == 0.0 and speeds[-1] == 0.0
    assert all(b.x >= a.x for a, b in itertools.pairwise(states))
    # The -100 m/s² command is clipped to the bike's 0.6 g.
    assert states[-1].x == pytest.approx(10.0**2 / (2 * PARAMS.max_brake), rel=1e-2)


def test_constant_steering_settles_on_the_steady_turn_circle_after_a_lag():
    steer, speed = 0.05, 8.0
    states = _drive(_quiet_bike(), BikeState(0.0, 0.0, 0.0, speed, steer, 0.0), 0.0, 0.0, 400)
    steady_curvature = math.tan(steer) / PARAMS.wheelbase

    def curvature(k: int) -> float:
        return (states[k + 1].yaw - states[k].yaw) / (speed * DT)

    # Turning lags the steering: one lean time constant in, the curvature is well short of the steady value.
    assert curvature(4) < 0.7 * steady_curvature
    assert curvature(300) == pytest.approx(steady_curvature, rel=1e-4)
    assert states[-1].lean == pytest.approx(math.atan(speed**2 * math.tan(steer) / (GRAVITY * PARAMS.wheelbase)))
    # The circumradius of three settled points is the steady-turn radius L / tan δ.
    a, b, c = (np.array([states[k].x, states[k].y]) for k in (200, 260, 320))
    ab, bc, ca = np.linalg.norm(a - b), np.linalg.norm(b - c), np.linalg.norm(c - a)
    (ux, uy), (wx, wy) = b - a, c - a
    area = 0.5 * abs(ux * wy - uy * wx)
    assert ab * bc * ca / (4 * area) == pytest.approx(1.0 / steady_curvature, rel=1e-3)


def test_a_bike_started_in_its_steady_turn_holds_the_circle_from_the_first_step():
    speed, radius = 10.0, 60.0
    bike = _quiet_bike()
    steer, lean = bike.steady_turn(speed, 1.0 / radius)
    assert steer == pytest.approx(math.atan(PARAMS.wheelbase / radius))
    assert lean == pytest.approx(math.atan(speed**2 / (GRAVITY * radius)))  # about 9.7°, as the lean's own law says
    states = _drive(bike, BikeState(0.0, -radius, 0.0, speed, steer, lean), 0.0, 0.0, 100)
    # Centred on the origin, every point stays on the circle (to the integrator's micrometres): no lag to roll
    # into the turn first. Started upright with the same steering, the bike runs wide first.
    assert max(abs(math.hypot(s.x, s.y) - radius) for s in states) < 1e-4
    upright = _drive(bike, BikeState(0.0, -radius, 0.0, speed, steer, 0.0), 0.0, 0.0, 100)
    assert math.hypot(upright[-1].x, upright[-1].y) - radius > 0.5
    assert bike.steady_turn(speed, 0.0) == (0.0, 0.0)
    assert bike.steady_turn(speed, -1.0 / radius) == (-steer, -lean)
    assert bike.steady_turn(speed, 1.0)[0] == PARAMS.max_steer  # a turn tighter than the lock: the lock


def test_commands_beyond_the_limits_are_clipped():
    states = _drive(_quiet_bike(), BikeState(0.0, 0.0, 0.0, 5.0, 0.0, 0.0), 100.0, 10.0, 40)
    assert states[1].v == pytest.approx(5.0 + PARAMS.max_accel * DT)
    assert states[20].steer == pytest.approx(PARAMS.max_steer_rate * 20 * DT)
    assert states[-1].steer == pytest.approx(PARAMS.max_steer)
    assert max(abs(s.lean) for s in states) <= PARAMS.max_lean


def test_same_seed_same_path_and_noise_changes_it_only_when_enabled():
    start = BikeState(0.0, 0.0, 0.0, 8.0, 0.02, 0.0)

    def path(noise: ProcessNoise, seed: int) -> list[tuple[float, ...]]:
        bike = TruthBike(PARAMS, noise=noise, rng=np.random.default_rng(seed))
        return [(s.x, s.y, s.yaw, s.v) for s in _drive(bike, start, 0.5, 0.01, 60)]

    noisy = ProcessNoise()
    assert path(noisy, 3) == path(noisy, 3)
    assert path(noisy, 3) != path(noisy, 4)
    assert path(QUIET, 3) == path(QUIET, 4)
    assert path(noisy, 3) != path(QUIET, 3)


# --- rider ------------------------------------------------------------------------------------------------------


def test_rider_applies_the_recommendation_exactly_one_reaction_delay_later():
    rider = Rider(reaction_delay_s=0.3, tracking_noise=0.0, rng=np.random.default_rng(0), initial=(0.5, -0.1))
    applied = []
    for k in range(20):
        rider.recommend(k * DT, float(k), -0.01 * k)
        applied.append(rider.apply(k * DT))
    assert applied[:6] == [(0.5, -0.1)] * 6  # held until the first recommendation is due
    assert applied[6:] == [(float(k - 6), -0.01 * (k - 6)) for k in range(6, 20)]


def test_rider_holds_zero_before_any_recommendation():
    assert Rider(tracking_noise=0.0).apply(1.0) == (0.0, 0.0)


def test_rider_tracking_noise_is_centred_on_the_command():
    rider = Rider(reaction_delay_s=0.0, tracking_noise=0.1, rng=np.random.default_rng(1))
    rider.recommend(0.0, 2.0, 0.3)
    draws = np.array([rider.apply(0.0) for _ in range(20000)])
    assert draws.mean(axis=0) == pytest.approx([2.0, 0.3], abs=0.01)
    expected_std = [math.hypot(0.1 * 2.0, 0.1 * 0.5), math.hypot(0.1 * 0.3, 0.1 * 0.05)]
    assert draws.std(axis=0) == pytest.approx(expected_std, rel=0.05)


# --- metrics ----------------------------------------------------------------------------------------------------


def hazard_at(x: float, y: float, semi_x: float, semi_y: float, yaw: float = 0.0, kind: str = "pothole") -> Hazard:
    return Hazard(kind, x, y, semi_x, semi_y, yaw)  # type: ignore[arg-type]


def _record(lateral: float, hazards: list[Hazard], goal: tuple[float, float] = (30.0, 0.0)) -> TrialRecord:
    """A straight run along x at ``y = lateral``, 10 m/s, logged every 0.05 m (t = x / 10)."""
    x = np.arange(401) * 0.05
    n = x.size
    return TrialRecord(
        t=list(x / 10.0),
        x=list(x),
        y=[lateral] * n,
        yaw=[0.0] * n,
        v=[10.0] * n,
        lean=[0.0] * n,
        steer=[0.0] * n,
        lateral_accel=[0.0] * n,
        goal=goal,
        hazards=hazards,
        wall_time_s=2.0,
        steps=100,
    )


def test_a_path_straight_through_a_hazard_fails():
    result = trial_metrics(_record(0.0, [hazard_at(10.0, 0.0, 1.0, 0.5)]), PARAMS)
    assert not result.success
    assert result.exposure_distance_m == pytest.approx(0.0, abs=1e-9)
    assert result.clearance_m == 0.0


def test_a_path_two_metres_aside_succeeds_with_hand_computed_distances():
    result = trial_metrics(_record(2.0, [hazard_at(10.0, 0.0, 1.0, 0.5, kind="sign")]), PARAMS)
    assert result.success
    assert result.exposure_distance_m == pytest.approx(2.0)
    # Footprint's near edge at y = 2 - 0.4, the ellipse's top at y = 0.5.
    assert result.clearance_m == pytest.approx(2.0 - PARAMS.width / 2 - 0.5, abs=1e-3)


def test_a_rotated_ellipse_is_tested_in_its_own_frame():
    standing = hazard_at(10.0, 0.0, 2.0, 0.3, yaw=math.pi / 2)  # long axis along world y: spans y in [-2, 2]
    clear = trial_metrics(_record(2.5, [standing]), PARAMS)
    assert clear.success
    assert clear.clearance_m == pytest.approx(2.5 - PARAMS.width / 2 - 2.0, abs=1e-3)
    assert not trial_metrics(_record(2.3, [standing]), PARAMS).success
    diagonal = hazard_at(10.0, 0.0, 2.0, 0.3, yaw=math.pi / 4)  # reaches y = 1.43; its yaw-free twin only 0.3
    assert not trial_metrics(_record(1.5, [diagonal]), PARAMS).success
    assert trial_metrics(_record(1.5, [hazard_at(10.0, 0.0, 2.0, 0.3)]), PARAMS).success


def test_the_body_footprint_catches_what_the_centre_line_misses():
    hazard = hazard_at(10.0, 0.55, 0.2, 0.2, kind="cone")  # spans y in [0.35, 0.75]; the body reaches 0.4
    result = trial_metrics(_record(0.0, [hazard]), PARAMS)
    assert not result.success
    assert result.clearance_m == 0.0
    assert result.exposure_distance_m == pytest.approx(0.55)


def test_goal_time_and_rates():
    reached = trial_metrics(_record(0.0, [], goal=(15.0, 0.0)), PARAMS)
    assert reached.goal_reached and reached.success
    assert reached.time_to_goal_s == pytest.approx(1.3, abs=0.006)  # within 2 m from x = 13 m, at 10 m/s
    assert reached.control_hz == pytest.approx(50.0)
    assert math.isinf(reached.exposure_distance_m) and math.isinf(reached.clearance_m)
    missed = trial_metrics(_record(0.0, [], goal=(15.0, 10.0)), PARAMS)
    assert not missed.goal_reached and missed.time_to_goal_s is None


def test_off_road_is_how_far_the_body_went_past_the_asphalt():
    from clients.sim.world import Road

    road = Road("straight", 100.0)  # asphalt from y = -1.75 (right edge) to 5.25 (two 3.5 m lanes)
    on_road = _record(0.0, [])
    on_road.road = road
    assert trial_metrics(on_road, PARAMS).off_road_m == 0.0
    wide = _record(-1.6, [])  # the body's right side at -2.0: 0.25 m onto the shoulder
    wide.road = road
    assert trial_metrics(wide, PARAMS).off_road_m == pytest.approx(1.6 + PARAMS.width / 2 - 1.75)
    assert math.isnan(trial_metrics(_record(-1.6, []), PARAMS).off_road_m)  # no road given


def test_peak_lean_and_lateral_acceleration():
    record = _record(0.0, [])
    record.lean = [0.0, -math.radians(30.0), math.radians(20.0)]
    record.lateral_accel = [1.0, -4.5, 2.0]
    result = trial_metrics(record, PARAMS)
    assert result.max_lean_deg == pytest.approx(30.0)
    assert result.max_lateral_accel_mps2 == 4.5


def test_aggregate_math():
    def trial(success: bool, exposure: float, time: float | None, lean: float, hz: float, off: float) -> TrialMetrics:
        return TrialMetrics(success, exposure, exposure / 2, time is not None, time, lean, 3.0, hz, off)

    summary = aggregate(
        [
            trial(True, 2.0, 4.0, 10.0, 30.0, 0.0),
            trial(False, 0.0, None, 40.0, 10.0, 0.3),
            trial(True, 1.0, 6.0, 20.0, 20.0, 0.1),
        ]
    )
    assert summary == {
        "success_rate": pytest.approx(2 / 3),
        "exposure_distance_m": pytest.approx(1.0),
        "clearance_m": pytest.approx(0.5),
        "goal_rate": pytest.approx(2 / 3),
        "mean_time_to_goal_s": pytest.approx(5.0),
        "max_lean_deg": 40.0,
        "control_hz": 20.0,
        "off_road_rate": pytest.approx(2 / 3),
        "max_off_road_m": 0.3,
        "trials": 3,
    }
    with pytest.raises(ValueError):
        aggregate([])
