import math

import pytest
import torch

from service.core.camera import CameraMount, Intrinsics, extrinsics_from_mount
from service.core.dynamics import BikeParams
from service.core.errors import InputError
from service.core.planner import BikeState, Planner, PlannerConfig, PlanRequest
from service.core.sight import REACTION_S, RESOLVED_ROWS, SMALLEST_HAZARD_M, STEP_M, resolved_range_m, stopping_speed

WIDTH, HEIGHT = 640, 360
INTRINSICS = Intrinsics.from_fov(WIDTH, HEIGHT, math.radians(70.0))
MOUNT = CameraMount(height=1.2, pitch=math.radians(5.0))
EXTRINSICS = extrinsics_from_mount(MOUNT, 0.0, 0.0, 0.0)
PLANNER = Planner()


def _rows_spanned(distance: float) -> float:
    """Frame rows from the ground ``distance`` ahead to ``SMALLEST_HAZARD_M`` beyond, by the pinhole's angles."""

    def row(d: float) -> float:
        return INTRINSICS.fy * math.tan(math.atan(MOUNT.height / d) - MOUNT.pitch)  # below the pitched-down axis

    return row(distance) - row(distance + SMALLEST_HAZARD_M)


@pytest.mark.parametrize("row_scale", [1.0, 0.5, 0.25])
def test_the_range_is_where_the_smallest_hazard_still_spans_the_resolved_rows(row_scale: float):
    range_m = resolved_range_m(INTRINSICS, EXTRINSICS, (0.0, 0.0, 0.0), (HEIGHT, WIDTH), row_scale)
    assert _rows_spanned(range_m) * row_scale >= RESOLVED_ROWS
    assert _rows_spanned(range_m + STEP_M) * row_scale < RESOLVED_ROWS


def test_a_coarser_perception_resolves_less_far_and_the_range_follows_the_bike():
    fine = resolved_range_m(INTRINSICS, EXTRINSICS, (0.0, 0.0, 0.0), (HEIGHT, WIDTH), 1.0)
    coarse = resolved_range_m(INTRINSICS, EXTRINSICS, (0.0, 0.0, 0.0), (HEIGHT, WIDTH), 0.25)
    assert coarse == pytest.approx(fine / 2, rel=0.1)  # rows fall with the square of the distance
    # The same camera on a bike elsewhere, heading elsewhere, sees as far.
    moved = extrinsics_from_mount(MOUNT, 30.0, -4.0, 0.7)
    assert resolved_range_m(INTRINSICS, moved, (30.0, -4.0, 0.7), (HEIGHT, WIDTH), 1.0) == fine


def test_a_camera_that_sees_no_road_ahead_resolves_nothing():
    skyward = extrinsics_from_mount(CameraMount(height=1.2, pitch=math.radians(-40.0)), 0.0, 0.0, 0.0)
    assert resolved_range_m(INTRINSICS, skyward, (0.0, 0.0, 0.0), (HEIGHT, WIDTH), 1.0) == 0.0
    assert stopping_speed(0.0, 6.0) == 0.0


@pytest.mark.parametrize("range_m", [2.0, 15.0, 60.0])
def test_the_speed_stops_the_bike_within_the_range_after_the_reaction_time(range_m: float):
    brake = BikeParams().max_brake
    speed = stopping_speed(range_m, brake)
    assert speed * REACTION_S + speed**2 / (2 * brake) == pytest.approx(range_m)


def _request(speed: float, desired: float, row_scale: float = 1.0, risk_map: bool = True, **config) -> PlanRequest:
    return PlanRequest(
        BikeState(x=0.0, y=0.0, yaw=0.0, v=speed, steer=0.0),
        80.0,
        0.0,
        INTRINSICS,
        EXTRINSICS,
        torch.zeros(HEIGHT, WIDTH) if risk_map else None,
        config=PlannerConfig(desired_speed=desired, **config),
        row_scale=row_scale,
    )


def test_on_an_empty_map_the_plan_slows_to_the_speed_its_range_allows_and_says_so():
    fast = PLANNER.plan(_request(speed=20.0, desired=20.0, row_scale=0.25))
    assert fast.sight is not None and fast.sight.limits and fast.sight.speed < 20.0
    assert fast.accel < 0 and fast.trajectory[-1].v < 20.0
    assert f"speed held to {fast.sight.speed:.1f} m/s" in fast.message
    # Below the held speed the plan still speeds up to it, and no further.
    slow = PLANNER.plan(_request(speed=fast.sight.speed - 3.0, desired=20.0, row_scale=0.25))
    assert slow.accel > 0 and slow.trajectory[-1].v == pytest.approx(fast.sight.speed, abs=0.05)
    # A finer perception sees farther, so it holds the bike to a higher speed.
    assert PLANNER.plan(_request(speed=20.0, desired=20.0, row_scale=1.0)).sight.speed > fast.sight.speed


def test_plain_dwa_and_a_request_that_turns_it_off_keep_the_desired_speed():
    for request in (
        _request(speed=20.0, desired=20.0, risk_map=False),
        _request(speed=20.0, desired=20.0, row_scale=0.25, sight_speed=False),
    ):
        result = PLANNER.plan(request)
        assert result.sight is None and result.accel == pytest.approx(0.0, abs=1e-6)
        assert "speed held" not in result.message
    # Under the held speed, the desired one stands and nothing is said.
    unlimited = PLANNER.plan(_request(speed=5.0, desired=5.0, row_scale=1.0))
    assert unlimited.sight is not None and not unlimited.sight.limits and "speed held" not in unlimited.message


@pytest.mark.parametrize("row_scale", [0.0, 1.5, math.nan])
def test_a_row_scale_outside_its_bounds_is_refused_by_name(row_scale: float):
    with pytest.raises(InputError, match="row_scale"):
        _request(speed=10.0, desired=10.0, row_scale=row_scale)
