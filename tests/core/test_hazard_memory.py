"""The world-frame hazard memory: a hazard seen, then missed by a noisy frame, then out of view, is still planned
around; frames that see the road clear fade it; the grid moves with the camera."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
import torch

from service.core.camera import CameraMount, Intrinsics, extrinsics_from_mount, project_points
from service.core.errors import InputError
from service.core.hazard_memory import IN_VIEW_DECAY, MEMORY_HALF_SIZE_M, HazardMemory, remember
from service.core.planner import BikeState, Planner, PlanRequest

WIDTH, HEIGHT = 640, 360
INTRINSICS = Intrinsics.from_fov(WIDTH, HEIGHT, math.radians(80.0))
K = INTRINSICS.matrix()
HAZARD = (10.0, -0.2, 0.5)
"""A pothole's world x, y and radius, in the lane the bike rides along y = 0."""
SPEED = 6.0


def _pose(x: float) -> np.ndarray:
    return np.asarray(extrinsics_from_mount(CameraMount(), x, 0.0, 0.0).matrix)


def _frame(x: float, shows_hazard: bool = True) -> np.ndarray:
    """The risk map of a frame taken at world x: the hazard's disc where it is in view, 1.0 inside."""
    cost = np.zeros((HEIGHT, WIDTH), dtype=np.float32)
    if not shows_hazard:
        return cost
    angles = np.linspace(0.0, 2 * math.pi, 48, endpoint=False)
    cx, cy, radius = HAZARD
    rim = torch.tensor(np.stack([cx + radius * np.cos(angles), cy + radius * np.sin(angles), 0 * angles], 1))
    projected = project_points(rim, INTRINSICS.tensor(dtype=torch.float64), torch.tensor(_pose(x)))
    if bool(projected.valid.all()):
        cv2.fillPoly(cost, [np.round(projected.uv.numpy()).astype(np.int32)], 1.0)
    return cost


def _remembered_at(memory: HazardMemory, x: float, y: float) -> float:
    grid = memory.grid
    j, i = round((x - grid.origin[0]) / grid.resolution), round((y - grid.origin[1]) / grid.resolution)
    return float(grid.cost[i, j])


def _three_poses() -> tuple[HazardMemory, list[HazardMemory]]:
    """Frame 1 at x = 0 sees the hazard; frame 2 at x = 3 misses it (noise); frame 3 at x = 8.7 cannot see it,
    0.8–1.8 m ahead of the bike, below the lower image edge (which sees the road from 1.9 m on)."""
    seen = remember(None, _frame(0.0), K, _pose(0.0))
    missed = remember(seen, _frame(3.0, shows_hazard=False), K, _pose(3.0))
    assert _frame(8.7).max() == 0.0  # out of view: the frame cannot show it
    gone = remember(missed, _frame(8.7), K, _pose(8.7))
    return gone, [seen, missed, gone]


def test_a_hazard_missed_by_one_frame_and_then_out_of_view_is_remembered() -> None:
    _, (seen, missed, gone) = _three_poses()
    x, y, _ = HAZARD
    assert _remembered_at(seen, x, y) == pytest.approx(1.0)
    assert _remembered_at(missed, x, y) == pytest.approx(IN_VIEW_DECAY)  # one noisy frame: faded, not erased
    assert _remembered_at(gone, x, y) == pytest.approx(IN_VIEW_DECAY)  # out of view: kept
    assert (seen.frames, missed.frames, gone.frames) == (1, 2, 3)
    assert _remembered_at(seen, x, y + 2.0) == 0.0  # the road beside it is clear


def test_frames_that_see_the_road_clear_fade_a_hazard_away() -> None:
    memory = remember(None, _frame(0.0), K, _pose(0.0))
    for _ in range(5):
        memory = remember(memory, _frame(0.0, shows_hazard=False), K, _pose(0.0))
    assert _remembered_at(memory, *HAZARD[:2]) == pytest.approx(IN_VIEW_DECAY**5)


def test_the_grid_moves_with_the_camera_and_forgets_what_falls_off_it() -> None:
    memory = remember(None, _frame(0.0), K, _pose(0.0))
    moved = remember(memory, _frame(20.0), K, _pose(20.0))
    assert moved.grid.origin[0] > memory.grid.origin[0]
    assert _remembered_at(moved, *HAZARD[:2]) == pytest.approx(1.0)  # 10 m behind: still on the grid
    far = remember(moved, _frame(10.0 + 2 * MEMORY_HALF_SIZE_M), K, _pose(10.0 + 2 * MEMORY_HALF_SIZE_M))
    assert float(far.grid.cost.max()) == 0.0


@pytest.mark.parametrize("footprint", ["exact", "grid"])
def test_the_planner_reads_a_remembered_hazard_the_frame_no_longer_shows(footprint: str) -> None:
    """Frame 3's map is empty; with the memory, the rollouts over the hazard ahead cost its risk."""
    memory, _ = _three_poses()
    x = 8.7
    state = BikeState(x, HAZARD[1], 0.0, SPEED, 0.0)

    def plan(with_memory: bool):
        camera = extrinsics_from_mount(CameraMount(), x, HAZARD[1], 0.0)
        grid = memory.grid if with_memory else None
        request = PlanRequest(state, x + 40.0, HAZARD[1], INTRINSICS, camera, _frame(x), memory=grid)
        return Planner(footprint=footprint).plan(request)  # type: ignore[arg-type]

    assert plan(False).terms["risk"] == 0.0  # the frame alone shows nothing
    assert plan(True).terms["risk"] > 0.02


def test_a_memory_needs_a_risk_map() -> None:
    state = BikeState(0.0, 0.0, 0.0, SPEED, 0.0)
    memory = remember(None, _frame(0.0), K, _pose(0.0))
    camera = extrinsics_from_mount(CameraMount(), 0.0, 0.0, 0.0)
    with pytest.raises(InputError, match="riskmap_id"):
        PlanRequest(state, 40.0, 0.0, INTRINSICS, camera, None, memory=memory.grid)
