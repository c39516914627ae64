"""Pothole depth from a metric depth image: a RANSAC road plane around each hazard, then depth below it.

The depth image holds z-depth along the optical axis in metres (as a depth camera or CARLA gives it).
Pixels that are not finite or not positive count as missing. Depth is never invented: when there is no depth,
or no trustworthy plane, the estimate says *unknown* (``depth_m is None``) and why.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property

import numpy as np
import torch
import torch.nn.functional as F

from service.core.camera import Intrinsics, backproject_depth, backproject_pixels, pixel_rays
from service.core.errors import InputError
from service.core.masks import Window, bounding_window


@dataclass(frozen=True)
class RoadPlaneParams:
    ring_px: int = 24
    """Width of the ring of road pixels around a mask that the local plane is fitted to."""
    iterations: int = 128
    inlier_threshold_m: float = 0.02
    min_ring_points: int = 60
    min_inlier_ratio: float = 0.5
    max_fit_points: int = 4000
    """Ring points beyond this are subsampled: the plane needs a few thousand, not all."""
    depth_quantile: float = 0.95
    """The robust maximum: a high quantile of depth below the plane, so that a few noisy pixels do not rule."""
    seed: int = 0


@dataclass(frozen=True)
class DepthEstimate:
    depth_m: float | None
    status: str
    """``ok``, or why the depth is unknown: ``no-depth``, ``too-few-road-points``, ``plane-fit-failed``,
    ``no-depth-in-mask``."""
    inlier_ratio: float | None = None


@dataclass(frozen=True)
class Plane:
    """``normal · p + offset = 0`` in the camera frame, the normal unit length and pointing at the camera."""

    normal: torch.Tensor
    offset: float
    inlier_ratio: float


def _fit_sample(count: int, params: RoadPlaneParams, generator: torch.Generator) -> torch.Tensor | None:
    """Indices of the ``max_fit_points`` of ``count`` points that the fit uses, or None to use all of them.

    Drawn with replacement: a permutation of every point costs more than the whole fit on a full frame."""
    if count <= params.max_fit_points:
        return None
    return torch.randint(count, (params.max_fit_points,), generator=generator)


def fit_plane_ransac(points: torch.Tensor, params: RoadPlaneParams, generator: torch.Generator) -> Plane | None:
    """RANSAC over ``points (N, 3)``, refined by least squares on the inliers of the best candidate."""
    count = points.shape[0]
    if count < 3:
        return None
    pick = _fit_sample(count, params, generator)
    if pick is not None:
        points = points[pick]
        count = points.shape[0]
    samples = points[torch.randint(count, (params.iterations, 3), generator=generator)]
    normals = torch.linalg.cross(samples[:, 1] - samples[:, 0], samples[:, 2] - samples[:, 0])
    lengths = normals.norm(dim=1, keepdim=True)
    usable = lengths.squeeze(1) > 1e-9
    if not usable.any():
        return None
    normals = normals[usable] / lengths[usable]
    offsets = -(normals * samples[usable, 0]).sum(dim=1)
    # In place and as 0/1 floats: a CPU makes and sums a bool matrix several times slower; the counts stay exact.
    inside = (points @ normals.T).add_(offsets).abs_().lt_(params.inlier_threshold_m)
    best = int(inside.sum(dim=0).argmax())
    inliers = points[inside[:, best].bool()]
    if inliers.shape[0] < 3:
        return None
    centroid = inliers.mean(dim=0)
    normal = torch.linalg.svd(inliers - centroid, full_matrices=False).Vh[-1]
    offset = -float(normal @ centroid)
    if offset < 0:  # orient the normal toward the camera, at the origin of its own frame
        normal, offset = -normal, -offset
    ratio = float(((points @ normal + offset).abs() < params.inlier_threshold_m).float().mean())
    return Plane(normal=normal, offset=offset, inlier_ratio=ratio)


def _ring(mask: torch.Tensor, radius: int) -> torch.Tensor:
    """Pixels within ``radius`` (square) of the mask but outside it; the dilation runs on the mask's bounding
    box only, as two separable max-pools."""
    rows = torch.nonzero(mask.any(dim=1)).flatten()
    cols = torch.nonzero(mask.any(dim=0)).flatten()
    top, bottom = max(int(rows[0]) - radius, 0), int(rows[-1]) + radius + 1
    left, right = max(int(cols[0]) - radius, 0), int(cols[-1]) + radius + 1
    window = mask[top:bottom, left:right].float()[None, None]
    window = F.max_pool2d(window, (1, 2 * radius + 1), stride=1, padding=(0, radius))
    window = F.max_pool2d(window, (2 * radius + 1, 1), stride=1, padding=(radius, 0))
    ring = torch.zeros_like(mask)
    ring[top:bottom, left:right] = window[0, 0] > 0
    return ring & ~mask


def estimate_hazard_depths(
    depth: torch.Tensor | np.ndarray | None,
    masks: Sequence[torch.Tensor | np.ndarray],
    intrinsics: Intrinsics,
    params: RoadPlaneParams = RoadPlaneParams(),
) -> list[DepthEstimate]:
    """Depth of each hazard below its local road plane (one estimate per mask, in order)."""
    if depth is None:
        return [DepthEstimate(None, "no-depth") for _ in masks]
    depth_map = torch.as_tensor(depth, dtype=torch.float32)
    if depth_map.ndim != 2:
        raise InputError("depth", f"must be a single-channel image, got shape {list(depth_map.shape)}")
    bool_masks = [torch.as_tensor(mask, device=depth_map.device) != 0 for mask in masks]
    for index, mask in enumerate(bool_masks):
        if mask.shape != depth_map.shape:
            raise InputError(
                "depth", f"size {list(depth_map.shape)} does not match hazard {index}'s mask {list(mask.shape)}"
            )
    valid = torch.isfinite(depth_map) & (depth_map > 0)
    points = backproject_depth(torch.where(valid, depth_map, torch.zeros_like(depth_map)), intrinsics.tensor())
    any_hazard = torch.zeros_like(valid)
    for mask in bool_masks:
        any_hazard |= mask
    road = valid & ~any_hazard
    generator = torch.Generator().manual_seed(params.seed)
    return [_estimate_one(mask, road, valid, points, params, generator) for mask in bool_masks]


def _estimate_one(
    mask: torch.Tensor,
    road: torch.Tensor,
    valid: torch.Tensor,
    points: torch.Tensor,
    params: RoadPlaneParams,
    generator: torch.Generator,
) -> DepthEstimate:
    inside = mask & valid
    if not inside.any():
        return DepthEstimate(None, "no-depth-in-mask")
    ring = _ring(mask, params.ring_px) & road
    if int(ring.sum()) < params.min_ring_points:
        return DepthEstimate(None, "too-few-road-points")
    plane = fit_plane_ransac(points[ring], params, generator)
    if plane is None or plane.inlier_ratio < params.min_inlier_ratio:
        return DepthEstimate(None, "plane-fit-failed", None if plane is None else plane.inlier_ratio)
    below = -(points[inside] @ plane.normal + plane.offset)
    depth = max(0.0, float(torch.quantile(below, params.depth_quantile)))
    return DepthEstimate(depth, "ok", plane.inlier_ratio)


@dataclass(frozen=True)
class RoadGeometry:
    """A frame's depth, the camera that took it and the road plane fitted to its points. The (H, W, 3) points are
    never made for the whole frame: the height needs only each pixel's ray, and a use that needs points asks for
    its window's."""

    depth: torch.Tensor
    """(H, W) metric z-depth."""
    valid: torch.Tensor
    """(H, W) bool: depth present and within range."""
    plane: Plane
    intrinsics: Intrinsics

    def points(self, window: Window) -> torch.Tensor:
        """(h, w, 3) camera-frame points of a window of the frame (0 where it has no depth)."""
        rows, cols = (torch.arange(size, dtype=torch.float32)[part] for size, part in zip(self.depth.shape, window))
        depth = torch.where(self.valid[window], self.depth[window], 0.0)
        return backproject_pixels(rows[:, None], cols, depth, self.intrinsics.tensor())

    @cached_property
    def height(self) -> torch.Tensor:
        """(H, W) metres above the road plane (< 0 below it); computed once, read by every use of the frame."""
        # A point is its depth times its pixel's ray, so its height is depth·(normal·ray) + offset, and normal·ray
        # is a row of column terms plus a column of row terms.
        rows, cols = (torch.arange(size, dtype=torch.float32) for size in self.depth.shape)
        x_over_z, y_over_z = pixel_rays(rows, cols, self.intrinsics.tensor())
        normal, offset = self.plane.normal, self.plane.offset
        along_ray = normal[0] * x_over_z + (normal[1] * y_over_z + normal[2])[:, None]
        # In place; a pixel without depth gets the height of depth 0, the camera's.
        return along_ray.mul_(self.depth).add_(offset).masked_fill_(~self.valid, offset)

    def with_depth(self, mask: torch.Tensor | np.ndarray) -> tuple[Window, torch.Tensor] | None:
        """The window holding a region's (H, W) ``mask`` and, within it, the region's pixels that have depth; None
        when none do. Work on a region then touches its window, not the frame."""
        window = bounding_window(mask)
        if window is None:
            return None
        inside = (torch.as_tensor(mask[window]) != 0) & self.valid[window]
        return (window, inside) if inside.any() else None

    def ground_scale(self, mask: torch.Tensor | np.ndarray, intrinsics: Intrinsics) -> tuple[float, float] | None:
        """Pixels per metre of road at a region's median depth ``z``, ``(across, along)`` the view; None when the
        region has no depth. Across, ``f_x / z``; along, a road row at depth ``z`` lies ``f_y·h/z²`` below the
        horizon for a camera ``h`` above the road, so it moves ``f_y·h/z²`` per metre."""
        region = self.with_depth(mask)
        if region is None or self.plane.offset <= 0:  # a plane through the camera gives the road no scale
            return None
        window, inside = region
        z = float(self.depth[window][inside].median())
        return intrinsics.fx / z, intrinsics.fy * self.plane.offset / (z * z)


FRAME_MAX_RANGE_M = 45.0
"""Ground beyond this is not fitted: a depth camera's useful range for centimetres of relief."""
FRAME_FIT = RoadPlaneParams(iterations=96, inlier_threshold_m=0.03, max_fit_points=3000)
FRAME_MIN_INLIER_RATIO = 0.5
"""A plane that fewer of the points within range agree with is not the road (a wall, a close vehicle)."""


def road_geometry(
    depth: np.ndarray,
    intrinsics: Intrinsics,
    max_range_m: float = FRAME_MAX_RANGE_M,
    fit: RoadPlaneParams = FRAME_FIT,
    min_inlier_ratio: float = FRAME_MIN_INLIER_RATIO,
) -> RoadGeometry | None:
    """The road plane of a whole (H, W) metric z-depth image (0, negative or non-finite = missing), by RANSAC
    over every point within ``max_range_m``; None when too few points, or too few agreeing ones (under
    ``min_inlier_ratio``), leave no trustworthy road."""
    depth_map = np.asarray(depth, dtype=np.float32)
    # In numpy: a CPU runs torch's comparisons of a frame, and its bool ops, several times slower.
    valid = np.isfinite(depth_map) & (depth_map > 0) & (depth_map <= max_range_m)
    candidates = np.flatnonzero(valid)
    if candidates.size < fit.min_ring_points:
        return None
    generator = torch.Generator().manual_seed(fit.seed)
    # Only the pixels the fit draws are back-projected (the same draw as from all valid points, without making them).
    pick = _fit_sample(candidates.size, fit, generator)
    drawn = candidates if pick is None else candidates[pick.numpy()]
    plane = fit_plane_ransac(_points_at(depth_map, drawn, intrinsics), fit, generator)
    if plane is None or plane.inlier_ratio < min_inlier_ratio:
        return None
    return RoadGeometry(torch.as_tensor(depth_map), torch.from_numpy(valid), plane, intrinsics)


def _points_at(depth: np.ndarray, pixels: np.ndarray, intrinsics: Intrinsics) -> torch.Tensor:
    """Camera-frame points (N, 3) of the pixels at flat indices ``pixels`` of an (H, W) z-depth image."""
    rows, cols = np.divmod(pixels, depth.shape[1])
    coords = (torch.from_numpy(index.astype(np.float32)) for index in (rows, cols))
    return backproject_pixels(*coords, torch.from_numpy(depth[rows, cols]), intrinsics.tensor())


def depths_below_frame_plane(
    geometry: RoadGeometry, masks: Sequence[torch.Tensor | np.ndarray], quantile: float = RoadPlaneParams.depth_quantile
) -> list[DepthEstimate]:
    """Depth of each hazard below the whole frame's road plane: one fit for every hazard, where
    ``estimate_hazard_depths`` fits one per hazard (more robust on a crowned or warped road, and slower)."""
    estimates = []
    for mask in masks:
        region = geometry.with_depth(mask)
        if region is None:
            estimates.append(DepthEstimate(None, "no-depth-in-mask"))
            continue
        window, inside = region
        depth = max(0.0, float(torch.quantile(-geometry.height[window][inside], quantile)))
        estimates.append(DepthEstimate(depth, "ok", geometry.plane.inlier_ratio))
    return estimates
