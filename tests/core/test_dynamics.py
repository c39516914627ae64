import math

import pytest
import torch

from service.core.dynamics import GRAVITY, BikeParams, simulate
from service.core.errors import InputError

BIKE = BikeParams()


def _run(state, accel, steer_rate, dt=0.05, steps=100, start_lean=None):
    return simulate(
        BIKE,
        torch.tensor([state], dtype=torch.float64),
        torch.tensor([accel], dtype=torch.float64),
        torch.tensor([steer_rate], dtype=torch.float64),
        dt,
        steps,
        start_lean,
    )


def test_constant_steering_drives_a_circle_of_radius_l_over_tan_delta():
    steer, yaw0 = 0.1, 0.3
    rollouts = _run([2.0, -1.0, yaw0, 5.0, steer], [0.0], [0.0])
    radius = BIKE.wheelbase / math.tan(steer)
    center_x, center_y = 2.0 - radius * math.sin(yaw0), -1.0 + radius * math.cos(yaw0)
    distance = torch.hypot(rollouts.x[0, :, 0] - center_x, rollouts.y[0, :, 0] - center_y)
    assert distance.sub(radius).abs().max().item() < 1e-3 * radius
    # The heading advances at v tan(δ) / L.
    assert rollouts.yaw[0, -1, 0].item() == pytest.approx(yaw0 + 5.0 * math.tan(steer) / BIKE.wheelbase * 5.0)


def test_straight_line_and_braking_to_a_stop():
    rollouts = _run([0.0, 0.0, 0.0, 10.0, 0.0], [0.0, -BIKE.max_brake], [0.0, 0.0])
    assert rollouts.x[0, -1, 0].item() == pytest.approx(10.0 * 5.0, rel=1e-9)
    assert rollouts.y.abs().max().item() == 0.0
    assert rollouts.speed[0, :, 1].min().item() == 0.0  # stopped, never reversing
    stopping = 10.0**2 / (2 * BIKE.max_brake)
    assert rollouts.x[0, -1, 1].item() == pytest.approx(stopping, rel=0.05)


def test_lean_follows_the_steady_turn_formula():
    rollouts = _run([0.0, 0.0, 0.0, 8.0, 0.05], [0.0], [0.0], steps=10)
    expected = math.atan(8.0**2 * math.tan(0.05) / (GRAVITY * BIKE.wheelbase))
    assert rollouts.lean[0, :, 0].tolist() == pytest.approx([expected] * 10)
    assert bool(rollouts.feasible.all())


def test_steering_saturates_at_the_lean_limit_of_the_speed():
    rollouts = _run([0.0, 0.0, 0.0, 15.0, 0.0], [0.0], [0.02], steps=200)
    limit = math.atan(BIKE.wheelbase * GRAVITY * math.tan(BIKE.max_lean) / 15.0**2)
    assert rollouts.steer.max().item() == pytest.approx(limit)
    assert rollouts.lean.max().item() == pytest.approx(BIKE.max_lean)
    assert bool(rollouts.feasible.all())
    # At walking pace the mechanical lock binds, however long the rider keeps turning the bars.
    slow = _run([0.0, 0.0, 0.0, 2.0, 0.0], [0.0, 0.0], [BIKE.max_steer_rate, -BIKE.max_steer_rate], dt=0.1)
    assert slow.steer[0, -1].tolist() == pytest.approx([BIKE.max_steer, -BIKE.max_steer])


def test_lean_rate_and_lean_limits_reject_what_they_should():
    # At 15 m/s, full steering rate rolls the bike far faster than a rider can; a gentle rate is fine.
    rollouts = _run([0.0, 0.0, 0.0, 15.0, 0.0], [0.0, 0.0], [BIKE.max_steer_rate, 0.002])
    assert rollouts.feasible[0].tolist() == [False, True]
    # Steering that already asks 60 degrees of lean cannot be ridden: the lean must drop faster than allowed.
    steer = math.atan(math.tan(math.radians(60)) * GRAVITY * BIKE.wheelbase / 15.0**2)
    beyond = _run([0.0, 0.0, 0.0, 15.0, steer], [0.0], [0.0])
    assert beyond.feasible.tolist() == [[False]]
    # A measured lean far from the model's is also a lean rate the rider cannot manage in one step.
    measured = _run([0.0, 0.0, 0.0, 15.0, 0.0], [0.0], [0.0], start_lean=torch.tensor([0.7], dtype=torch.float64))
    assert measured.feasible.tolist() == [[False]]


def test_speed_shrinks_the_steering_window():
    slow, fast = BIKE.steer_limit(torch.tensor([3.0, 20.0]))
    assert slow.item() == pytest.approx(BIKE.max_steer)  # the mechanical lock binds at walking pace
    assert fast.item() == pytest.approx(math.atan(BIKE.wheelbase * GRAVITY / 400.0))  # tan 45° = 1


def test_bike_params_are_validated():
    with pytest.raises(InputError, match=r"bike\.wheelbase"):
        BikeParams(wheelbase=0.0)
    with pytest.raises(InputError, match=r"bike\.max_lean"):
        BikeParams(max_lean=2.0)


@pytest.mark.parametrize("speed, steer, start_lean", [(4.0, 0.05, None), (12.0, 0.05, 0.47), (18.0, -0.01, -0.2)])
def test_feasibility_from_lean_tangents_matches_the_lean_angles_rate(
    speed: float, steer: float, start_lean: float | None
):
    """The lean-rate check works on the leans' tangents; here it is held to the angles' own differences."""
    generator = torch.Generator().manual_seed(7)
    accel = torch.rand((1, 2000), generator=generator, dtype=torch.float64) * 6.0 - 4.0
    steer_rate = torch.rand((1, 2000), generator=generator, dtype=torch.float64) * 1.6 - 0.8
    first = None if start_lean is None else torch.tensor([start_lean], dtype=torch.float64)
    dt = 0.1
    rollouts = _run([0.0, 0.0, 0.0, speed, steer], accel[0].tolist(), steer_rate[0].tolist(), dt, 30, first)
    start = BIKE.lean(torch.tensor(speed), torch.tensor(steer)) if start_lean is None else torch.tensor(start_lean)
    leans = torch.cat((start.reshape(1, 1, 1).expand(1, 1, 2000).double(), rollouts.lean), dim=1)
    rate = torch.diff(leans, dim=1).abs().amax(dim=1) / dt
    expected = (rollouts.lean.abs().amax(dim=1) <= BIKE.max_lean + 1e-5) & (rate <= BIKE.max_lean_rate + 1e-5)
    assert torch.equal(rollouts.feasible, expected)
    assert 0 < int(expected.sum()) < 2000  # both kinds are there
