"""The image-space risk map on the ground, inflated by the bike's footprint: one read a waypoint.

Nav2's inflation layer, for a camera: the fused map is warped once onto a grid on the ground plane (z = 0, so the
warp is a homography), then dilated by the body's footprint and its soft margin, one layer per heading bin. A
waypoint then costs one bilinear read in its heading's layer, instead of a projection and a sample at every body
point (``risk_sampling``, the exact reference).

Conservative by construction: each layer's footprint holds the body's rectangle at every heading within half a
bin of the layer's, grown by one cell all round (what the grid's sampling and the read's interpolation could
lose). A read is therefore at least the largest risk under the continuous body, not only under sampled points.
Cells at or behind the camera's near plane, or outside the image, hold zero: nothing is known there.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from service.core.camera import NEAR_PLANE_M, Extrinsics, Intrinsics

DEFAULT_RESOLUTION_M = 0.1
DEFAULT_HEADING_BIN_RAD = math.radians(5.0)
MAX_HEADING_BINS = 24


TOUCH_RISK = 1e-3
"""Risk under a footprint above which it touches a hazard (or, read with its margin bands, the hazard's margin)."""


@dataclass(frozen=True)
class Footprint:
    """The body's rectangle about its reference point, and soft bands along its sides."""

    rear: float
    """Metres behind the reference point."""
    front: float
    """Metres ahead of it."""
    half_width: float
    bands: tuple[tuple[float, float], ...] = ()
    """``(reach, weight)``: risk up to ``reach`` metres beyond either side counts ``weight`` (reaches rising,
    weights falling), along the body's whole length."""

    @property
    def reach(self) -> float:
        """How far from the reference point the footprint and its bands reach, at most, at any heading."""
        return max(self.front, self.rear) + self.half_width + max((reach for reach, _ in self.bands), default=0.0)


@dataclass(frozen=True)
class GroundGrid:
    """Risk on a ground grid whose columns run along the world yaw ``heading``: cell ``[i, j]`` is the world point
    ``origin + r·(j·e + i·n)``, ``e`` the unit vector along ``heading``, ``n`` the one to its left."""

    cost: np.ndarray
    """(rows, cols) float32."""
    origin: tuple[float, float]
    heading: float
    resolution: float

    @classmethod
    def covering(
        cls,
        risk_map: torch.Tensor | np.ndarray,
        intrinsics: Intrinsics,
        extrinsics: Extrinsics,
        x: torch.Tensor,
        y: torch.Tensor,
        heading: float,
        margin: float,
        memory: GroundGrid | None = None,
        resolution: float = DEFAULT_RESOLUTION_M,
    ) -> GroundGrid:
        """The (H, W) image-space map of the camera ``intrinsics``, ``extrinsics`` on a grid along ``heading`` that
        covers the world points ``x, y`` and ``margin`` metres round them; with a stream's ``memory``
        (``hazard_memory``), the larger of the two in every cell.

        The one cost source the planner reads on the ground, before inflation: the DWA's footprint grid and the
        corridor search both start here, so the memory counts in both."""
        if isinstance(risk_map, torch.Tensor):
            risk_map = risk_map.detach().cpu().numpy()
        K, T_cw = intrinsics.matrix(), np.asarray(extrinsics.matrix)
        c, s = math.cos(heading), math.sin(heading)
        along, across = x * c + y * s, y * c - x * s
        low_a, low_c = float(along.min()) - margin, float(across.min()) - margin
        cols = max(2, math.ceil((float(along.max()) + margin - low_a) / resolution) + 1)
        rows = max(2, math.ceil((float(across.max()) + margin - low_c) / resolution) + 1)
        origin = (low_a * c - low_c * s, low_a * s + low_c * c)
        grid = cls(np.zeros((rows, cols), dtype=np.float32), origin, heading, resolution).holding(risk_map, K, T_cw)
        return grid if memory is None else grid.maximum(memory)

    def holding(self, risk_map: np.ndarray, K: np.ndarray, T_cw: np.ndarray) -> GroundGrid:
        """This grid's cells holding the (H, W) image-space map of the camera ``K``, ``T_cw``; cells the image
        does not see hold zero."""
        cell_to_pixel = self._cell_to_pixel(K, T_cw)
        warped = self._warp(np.ascontiguousarray(risk_map, dtype=np.float32), cell_to_pixel, cv2.INTER_LINEAR)
        # A cell behind the camera projects to a mirrored pixel: its depth w says so, and it holds nothing.
        warped[self._depths(cell_to_pixel) <= NEAR_PLANE_M] = 0.0
        return replace(self, cost=warped)

    def seen(self, K: np.ndarray, T_cw: np.ndarray, image_size: tuple[int, int]) -> np.ndarray:
        """Which cells the camera's (H, W) image sees: their centres project in front of it, onto the frame."""
        cell_to_pixel = self._cell_to_pixel(K, T_cw)
        onto_frame = self._warp(np.ones(image_size, dtype=np.uint8), cell_to_pixel, cv2.INTER_NEAREST)
        return (onto_frame > 0) & (self._depths(cell_to_pixel) > NEAR_PLANE_M)

    def _warp(self, image: np.ndarray, cell_to_pixel: np.ndarray, interpolation: int) -> np.ndarray:
        """``image`` read at every cell's pixel; zero off the image."""
        rows, cols = self.cost.shape
        flags = interpolation | cv2.WARP_INVERSE_MAP
        return cv2.warpPerspective(image, cell_to_pixel, (cols, rows), flags=flags, borderMode=cv2.BORDER_CONSTANT)

    def _cell_to_pixel(self, K: np.ndarray, T_cw: np.ndarray) -> np.ndarray:
        """Cell ``[j, i, 1]`` on the ground (z = 0) to homogeneous pixel ``w·[u, v, 1]``."""
        return K @ np.asarray(T_cw)[:3][:, [0, 1, 3]] @ self.cell_to_world()

    def _depths(self, cell_to_pixel: np.ndarray) -> np.ndarray:
        """Each cell's depth ``w`` in front of the camera (rows, cols)."""
        rows, cols = self.cost.shape
        return (
            cell_to_pixel[2, 0] * np.arange(cols)[None, :]
            + cell_to_pixel[2, 1] * np.arange(rows)[:, None]
            + cell_to_pixel[2, 2]
        )

    def maximum(self, other: GroundGrid) -> GroundGrid:
        """Cell by cell the larger of this grid and ``other`` read where this grid's cells lie (bilinear; zero
        off ``other``)."""
        rows, cols = self.cost.shape
        cell_to_cell = (np.linalg.inv(other.cell_to_world()) @ self.cell_to_world())[:2]
        read = cv2.warpAffine(
            np.ascontiguousarray(other.cost, dtype=np.float32),
            cell_to_cell,
            (cols, rows),
            flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=0.0,
        )
        return replace(self, cost=np.maximum(self.cost, read))

    def cell_to_world(self) -> np.ndarray:
        """The 3×3 affine map of cell ``[j, i, 1]`` (column, row) to world ``[x, y, 1]``."""
        r, c, s = self.resolution, math.cos(self.heading), math.sin(self.heading)
        return np.array([[r * c, -r * s, self.origin[0]], [r * s, r * c, self.origin[1]], [0.0, 0.0, 1.0]])

    def inflated(self, footprint: Footprint, first_bin: int, bins: int, bin_width: float) -> InflatedGrid:
        """Layers for the world headings ``(first_bin + k)·bin_width``, ``k < bins``, each covering ±half a bin.

        The rectangle at a heading is the Minkowski sum of a segment along it and one across it, so the dilation
        is two: across first, shared by every layer and widened to hold the across segment at all of them (its
        ends move along by at most half-width·sin of the largest turn from the grid's heading), then along, one
        line per layer. Dilation distributes over the bands' weighted max, so they are weighed once, before."""
        angles = [(first_bin + k) * bin_width - self.heading for k in range(bins)]
        widest_turn = max(abs(angle) for angle in angles) + bin_width / 2
        turn_in_bin = max(footprint.front, footprint.rear) * math.sin(bin_width / 2) + self.resolution
        sides = None
        for reach, weight in ((0.0, 1.0), *footprint.bands):
            half = footprint.half_width + reach
            lengthwise = half * math.sin(min(widest_turn, math.pi / 2)) + turn_in_bin
            kernel = cv2.getStructuringElement(cv2.MORPH_RECT, self._cells(lengthwise, half + turn_in_bin))
            band = cv2.dilate(self.cost, kernel)
            sides = band if sides is None else np.maximum(sides, weight * band)
        rows, cols = self.cost.shape
        layers = np.zeros((bins, rows + 2, cols + 2), dtype=np.float32)  # a ring of zeros round each layer
        for k, angle in enumerate(angles):
            along = self._segment(angle, -footprint.rear - self.resolution, footprint.front + self.resolution)
            layers[k, 1:-1, 1:-1] = cv2.dilate(sides, along)
        ring_origin = self.cell_to_world() @ np.array([-1.0, -1.0, 1.0])
        origin = (float(ring_origin[0]), float(ring_origin[1]))
        return InflatedGrid(torch.from_numpy(layers), origin, self.heading, self.resolution, first_bin, bin_width)

    def _cells(self, along: float, across: float) -> tuple[int, int]:
        """A centred rectangular kernel's size (columns, rows) holding ±``along`` by ±``across`` metres."""
        return 2 * math.ceil(along / self.resolution) + 1, 2 * math.ceil(across / self.resolution) + 1

    def _segment(self, angle: float, start: float, end: float) -> np.ndarray:
        """A dilation kernel: the cells of the segment from ``start`` to ``end`` metres along ``angle`` (from the
        grid's columns); dilate reads ``cost[i + row − centre, j + column − centre]``."""
        c, s = math.cos(angle) / self.resolution, math.sin(angle) / self.resolution
        radius = math.ceil(max(abs(start), abs(end)) / self.resolution) + 1
        kernel = np.zeros((2 * radius + 1, 2 * radius + 1), dtype=np.uint8)
        first = (round(radius + start * c), round(radius + start * s))
        last = (round(radius + end * c), round(radius + end * s))
        cv2.line(kernel, first, last, 1, thickness=1, lineType=cv2.LINE_8)
        return kernel


@dataclass(frozen=True)
class InflatedGrid:
    """Footprint-inflated layers ``(bins, rows, cols)`` for the world headings ``(first_bin + k)·bin_width``,
    each with a ring of zero cells round its edge; cell ``[k, i, j]`` lies where ``GroundGrid`` says, from
    ``origin``, ``heading`` and ``resolution``."""

    layers: torch.Tensor
    origin: tuple[float, float]
    heading: float
    resolution: float
    first_bin: int
    bin_width: float

    def to(self, device: torch.device) -> InflatedGrid:
        return replace(self, layers=self.layers.to(device))

    def sample(self, x: torch.Tensor, y: torch.Tensor, yaw: torch.Tensor) -> torch.Tensor:
        """One bilinear read per world pose, in its nearest heading bin's layer (headings past the first or last
        bin read the end one); zero off the grid. Any shape; returns the same shape."""
        bins, rows, cols = self.layers.shape
        c, s = math.cos(self.heading) / self.resolution, math.sin(self.heading) / self.resolution
        dx, dy = x - self.origin[0], y - self.origin[1]
        # Off the grid a pose is clamped onto its layer's ring of zeros, and reads zero; so a read never reaches
        # into the next layer, and the layers can be one tall image read by one grid_sample.
        grid = x.new_empty((*x.shape, 2))
        u, v = grid[..., 0], grid[..., 1]  # written in place: no stacking copy
        torch.mul(dx, c, out=u).add_(dy, alpha=s).clamp_(0.0, cols - 1.0)
        torch.mul(dy, c, out=v).sub_(dx, alpha=s).clamp_(0.0, rows - 1.0)
        layer = torch.round(yaw / self.bin_width).sub_(self.first_bin).clamp_(0, bins - 1)
        v.add_(layer, alpha=rows)
        u.mul_(2.0 / (cols - 1)).sub_(1.0)
        v.mul_(2.0 / (bins * rows - 1)).sub_(1.0)
        tall = self.layers.view(1, 1, bins * rows, cols)
        read = F.grid_sample(tall, grid.view(1, 1, -1, 2), mode="bilinear", padding_mode="zeros", align_corners=True)
        return read.view(x.shape)


def heading_bins(yaw: torch.Tensor, bin_width: float = DEFAULT_HEADING_BIN_RAD) -> tuple[int, int, float]:
    """``(first_bin, bins, bin_width)`` covering every heading in ``yaw``: bins of ``bin_width``, widened where
    more than ``MAX_HEADING_BINS`` would be needed (a slow bike's rollouts fan out widely)."""
    low, high = float(yaw.min()), float(yaw.max())
    bin_width = max(bin_width, (high - low) / (MAX_HEADING_BINS - 1))
    first = round(low / bin_width)
    return first, round(high / bin_width) - first + 1, bin_width
