"""The ground grid against the exact body-point sampler it replaces: never below it, not far above it."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from service.bench.planner import HEIGHT, WIDTH, benchmark_hazards
from service.core.camera import CameraMount, Intrinsics, extrinsics_from_mount
from service.core.dynamics import BikeParams, simulate
from service.core.errors import InputError
from service.core.fusion import fuse_risk_map
from service.core.ground_grid import Footprint, GroundGrid, heading_bins
from service.core.planner import BikeState, Planner, PlannerConfig, PlanRequest
from service.core.risk_sampling import body_footprint, body_points, grid_homography, sample_body_risk

BIKE = BikeParams()
INTRINSICS = Intrinsics.from_fov(WIDTH, HEIGHT, math.radians(70.0))
RISK = fuse_risk_map(benchmark_hazards(), HEIGHT, WIDTH).cost


def _rollouts(x: float, y: float, yaw: float, speed: float):
    request = PlanRequest(BikeState(x, y, yaw, speed, 0.0), 60.0, 0.0, INTRINSICS, _camera(x, y, yaw), RISK)
    planner = Planner()
    accel, rate = planner.candidate_controls([request])
    config = PlannerConfig()
    return simulate(BIKE, planner._start([request]), accel, rate, config.dt, config.steps, None, config.steer_pulse_s)


def _camera(x: float, y: float, yaw: float):
    return extrinsics_from_mount(CameraMount(), x, y, yaw)


def _exact(rollouts, extrinsics, points) -> torch.Tensor:
    homography = grid_homography(
        INTRINSICS.tensor(dtype=torch.float64), extrinsics.tensor(dtype=torch.float64), HEIGHT, WIDTH
    )
    return sample_body_risk(RISK[None, None], homography[None].float(), rollouts.x, rollouts.y, rollouts.yaw, points)[0]


def _grid(rollouts, extrinsics, footprint: Footprint, heading: float) -> torch.Tensor:
    x, y, yaw = rollouts.x[0], rollouts.y[0], rollouts.yaw[0]
    grid = GroundGrid.covering(RISK, INTRINSICS, extrinsics, x, y, heading, 3.5)
    return grid.inflated(footprint, *heading_bins(yaw)).sample(x, y, yaw)


@pytest.mark.parametrize(("pose", "speed"), [((0.0, 0.0, 0.0), 10.0), ((5.0, -2.0, 0.6), 4.0), ((0, 0, 3.0), 13.0)])
def test_one_read_a_waypoint_is_never_below_the_ten_body_points(pose, speed):
    rollouts, extrinsics = _rollouts(*pose, speed), _camera(*pose)
    footprint = body_footprint(BIKE.length, BIKE.rear_overhang, BIKE.width, margin=0.6)
    exact = _exact(rollouts, extrinsics, body_points(BIKE.length, BIKE.rear_overhang, BIKE.width, 2, 3, 0.6))
    grid = _grid(rollouts, extrinsics, footprint, pose[2])
    assert float(exact.max()) > 1.0  # the rollouts do cross hazards
    assert float((grid - exact).min()) >= -1e-4


def test_nor_far_above_a_dense_sampling_of_a_slightly_larger_body():
    """Above the continuous body's risk only by what a cell, the heading bin's turn and the shared across kernel
    add: a dense sampler over the body grown by 0.45 m all round bounds it (no margin bands here, whose weights
    a dense sampler does not have)."""
    pose = (0.0, 0.0, 0.0)
    rollouts, extrinsics = _rollouts(*pose, 10.0), _camera(*pose)
    footprint = body_footprint(BIKE.length, BIKE.rear_overhang, BIKE.width)
    grown = 0.45
    dense = body_points(BIKE.length + 2 * grown, BIKE.rear_overhang + grown, BIKE.width + 2 * grown, 31, 17)
    grid = _grid(rollouts, extrinsics, footprint, 0.0)
    bound = _exact(rollouts, extrinsics, dense)
    assert float((grid - bound).max()) <= 0.05
    assert float(grid.mean()) >= float(_exact(rollouts, extrinsics, body_points(2.0, 0.5, 0.8, 9, 9)).mean())


def test_a_hazard_between_the_body_points_is_under_the_body():
    """A spot mid-body, between the tail and nose rows the exact sampler reads, costs the grid's read."""
    rows, cols = 40, 60
    cost = np.zeros((rows, cols), dtype=np.float32)
    grid = GroundGrid(cost, (0.0, 0.0), 0.0, 0.1)
    cost[20, 30] = 1.0  # the point (3.0, 2.0)
    footprint = Footprint(rear=0.5, front=1.5, half_width=0.4)
    bins = heading_bins(torch.tensor([0.0]))
    inflated = grid.inflated(footprint, *bins)
    at = inflated.sample(torch.tensor([2.5, 2.5, 0.5]), torch.tensor([2.0, 2.3, 2.0]), torch.zeros(3))
    assert at[0] == pytest.approx(1.0) and at[1] == pytest.approx(1.0)  # mid-body, and 0.3 m to its side
    assert at[2] == 0.0  # 2.5 m behind: past the nose's reach


def test_bands_weigh_the_margin_and_poses_off_the_grid_read_zero():
    cost = np.zeros((40, 60), dtype=np.float32)
    cost[20, 30] = 2.0
    grid = GroundGrid(cost, (0.0, 0.0), 0.0, 0.1)
    inflated = grid.inflated(Footprint(0.5, 1.5, 0.4, ((0.3, 0.5), (0.6, 0.25))), *heading_bins(torch.zeros(1)))
    y = torch.tensor([2.5, 2.8, 3.1, 3.4])  # 0.5 m from the spot: the body (and slack); 0.8, 1.1: bands; 1.4: clear
    at = inflated.sample(torch.full((4,), 2.5), y, torch.zeros(4))
    assert at.tolist() == pytest.approx([2.0, 1.0, 0.5, 0.0])
    off = inflated.sample(torch.tensor([-50.0, 100.0]), torch.tensor([2.0, 2.0]), torch.zeros(2))
    assert off.tolist() == [0.0, 0.0]


def test_cells_behind_the_camera_hold_nothing():
    extrinsics = _camera(0.0, 0.0, 0.0)
    ones = np.ones((HEIGHT, WIDTH), dtype=np.float32)
    x, y = torch.tensor([-20.0, 30.0]), torch.tensor([-5.0, 5.0])
    grid = GroundGrid.covering(ones, INTRINSICS, extrinsics, x, y, 0.0, 0.0)
    centres = grid.cell_to_world() @ np.array([[0.0, grid.cost.shape[1] - 1.0], [grid.cost.shape[0] // 2] * 2, [1, 1]])
    assert centres[0].tolist() == pytest.approx([-20.0, 30.0])
    behind, ahead = grid.cost[grid.cost.shape[0] // 2, [0, -1]]
    assert behind == 0.0 and ahead == 1.0


def test_auto_reads_the_grid_only_where_its_build_pays():
    """441 rollouts sample their body points (cheaper than building the grid); 10,000 read the grid."""
    extrinsics = _camera(0.0, 0.0, 0.0)
    for grid, expected in (((21, 21), "exact"), ((100, 100), "grid")):
        config = PlannerConfig(accel_samples=grid[0], steer_rate_samples=grid[1])
        request = PlanRequest(
            BikeState(0.0, 0.0, 0.0, 10.0, 0.0), 60.0, 0.0, INTRINSICS, extrinsics, RISK, config=config
        )
        auto = Planner().plan(request)
        assert auto.terms == Planner(footprint=expected).plan(request).terms
    with pytest.raises(InputError):
        Planner(footprint="points")
