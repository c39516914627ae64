"""A stream's hazards remembered on the ground, in world coordinates, after they leave the camera's view.

The lower image edge sees the road about 2 m ahead of the bike, and the frame's sides see little beside it: a
pothole leaves the view before the front wheel reaches it, and a map of the next frame no longer shows it. The
memory keeps what the frames saw on a grid on the road plane (z = 0 of the world frame the extrinsics give, the
frame of ``/plan``), axis-aligned in that frame and centred on the camera, so it moves with the bike.

Fusion, per frame (``remember``):
- the frame's risk map is warped onto the grid (one homography: the ground is a plane), at twice the grid's
  resolution and max-pooled, so a hazard a cell wide is not lost between cell centres;
- a cell the frame sees takes the larger of what the frame shows and its old value times ``IN_VIEW_DECAY``: a
  hazard one noisy frame missed keeps most of its risk, and one that is really gone fades within a few frames;
- a cell the frame does not see (below the lower image edge, beside the frame, behind the bike) keeps its value;
- cells that fall off the grid as the bike moves on are forgotten (all of them after a jump of the grid's size).
The whole memory expires with the store's TTL after a stream's last frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from service.core.ground_grid import GroundGrid

MEMORY_RESOLUTION_M = 0.2
MEMORY_HALF_SIZE_M = 20.0
"""The grid reaches this far round the camera in x and y: 200 × 200 cells. Ahead of the bike the frame itself
sees further; the memory is for what it no longer sees: below its lower edge, beside it, behind the bike."""
IN_VIEW_DECAY = 0.6
"""What a remembered cell keeps from one frame that sees it and shows nothing there: after one such frame 60 %,
after three 22 %, after five 8 %."""


@dataclass(frozen=True)
class HazardMemory:
    grid: GroundGrid
    """Risk on a world-axis-aligned grid (heading 0): cell ``[i, j]`` is world ``origin + resolution·(j, i)``."""
    frames: int
    """How many frames have been fused into it."""


def memory_cells() -> int:
    """The grid's side in cells."""
    return round(2 * MEMORY_HALF_SIZE_M / MEMORY_RESOLUTION_M)


def remember(previous: HazardMemory | None, risk_map: np.ndarray, K: np.ndarray, T_cw: np.ndarray) -> HazardMemory:
    """``previous`` with the (H, W) image-space ``risk_map`` of the camera ``K``, ``T_cw`` fused in."""
    resolution, cells = MEMORY_RESOLUTION_M, memory_cells()
    camera = -T_cw[:3, :3].T @ T_cw[:3, 3]
    origin = tuple(math.floor((float(camera[axis]) - MEMORY_HALF_SIZE_M) / resolution) * resolution for axis in (0, 1))
    # Fine cells a quarter-cell either side of each cell's centre: pooled 2 × 2, they make that cell.
    fine = GroundGrid(
        np.zeros((2 * cells, 2 * cells), dtype=np.float32),
        (origin[0] - resolution / 4, origin[1] - resolution / 4),
        0.0,
        resolution / 2,
    )
    observed = _pooled(fine.holding(risk_map, K, T_cw).cost, np.maximum)
    seen = _pooled(fine.seen(K, T_cw, risk_map.shape[:2]), np.logical_and)
    old = _shifted(previous, origin, cells)
    kept = np.where(seen, IN_VIEW_DECAY * old, old)
    grid = GroundGrid(np.maximum(observed, kept).astype(np.float32), origin, 0.0, resolution)
    return HazardMemory(grid, 1 if previous is None else previous.frames + 1)


def _pooled(fine: np.ndarray, reduce: np.ufunc) -> np.ndarray:
    """2 × 2 blocks reduced to one cell (strided views: a reshape's reduction over the last axes is slower)."""
    return reduce(reduce(fine[0::2, 0::2], fine[1::2, 0::2]), reduce(fine[0::2, 1::2], fine[1::2, 1::2]))


def _shifted(previous: HazardMemory | None, origin: tuple[float, float], cells: int) -> np.ndarray:
    """The previous memory's cells on the grid at ``origin`` (zero where it did not reach). Origins are whole
    cells, so the move is a slice; a memory of another resolution or size counts as none."""
    moved = np.zeros((cells, cells), dtype=np.float32)
    if previous is None:
        return moved
    grid = previous.grid
    if grid.cost.shape != (cells, cells) or not math.isclose(grid.resolution, MEMORY_RESOLUTION_M):
        return moved
    shift_j = round((grid.origin[0] - origin[0]) / MEMORY_RESOLUTION_M)
    shift_i = round((grid.origin[1] - origin[1]) / MEMORY_RESOLUTION_M)
    if abs(shift_i) >= cells or abs(shift_j) >= cells:
        return moved
    source = grid.cost[max(0, -shift_i) : cells - max(0, shift_i), max(0, -shift_j) : cells - max(0, shift_j)]
    moved[max(0, shift_i) : max(0, shift_i) + source.shape[0], max(0, shift_j) : max(0, shift_j) + source.shape[1]] = (
        source
    )
    return moved
