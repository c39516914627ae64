"""Surface relief from a metric depth image: the places where the road dips below its own plane.

Classical geometry, not a learned model and not a VLM. A pothole is a hole: whatever it looks like (dark, wet,
in a tree's shadow or in full sun), the surface it shows lies below the road around it. So, given metric
z-depth and the camera intrinsics, the road plane is fitted by RANSAC to every ground point within range, and
the pixels that see a surface more than ``min_dip_m`` below it are grouped into regions. A shadow, a stain or a
patch of paint changes the image and not the geometry, so none of them is found here; a flat puddle is not
either (water fills a hole to the road's level), which is left to the appearance cues.

Size is judged in square metres on the road, not in pixels, so a pothole 20 m ahead, a few pixels tall, is kept
while a speck of noise next to the bike is not: a pixel at z-depth ``d`` covers ``d³ / (fx·fy·h)`` m² of a road
plane ``h`` below the camera (its solid angle ``cos³α / (fx·fy)`` times ``r² / cos θ``, with ``r = d / cos α``
and ``cos θ = h / r``).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from service.backends.base import MetricDepth
from service.core.masks import component_window, frame_components


@dataclass(frozen=True)
class ReliefParams:
    min_dip_m: float = 0.02
    """Depth below the road plane that counts as a hole; above a depth camera's noise close up, below any
    pothole that matters to a tyre."""
    rim_fraction: float = 0.25
    """A region grows from its seeds into connected pixels at least this fraction of ``min_dip_m`` deep."""
    full_dip_m: float = 0.08
    """Deepest point (below the plane) that gives a region full strength."""
    min_area_m2: float = 0.02
    """Road area a region must cover: about a 15 cm square, smaller than anything a rider must avoid."""
    min_pixels: int = 3
    noise_sigmas: float = 5.0
    """A seed must also lie this many standard deviations of the frame's own height noise below the plane."""


@dataclass(frozen=True)
class Depression:
    """One region of the frame that sees the road surface below its plane."""

    mask: np.ndarray
    """(H, W) bool."""
    max_dip_m: float
    """The deepest point below the plane (its 95th percentile, so one noisy pixel does not rule)."""
    area_m2: float
    """Road area the region covers."""
    strength: float
    """``max_dip_m / full_dip_m``, clipped to [0, 1]."""


def find_depressions(depth: MetricDepth, params: ReliefParams = ReliefParams()) -> list[Depression]:
    """Every depression in a frame's metric depth; [] when no road plane can be fitted to it."""
    geometry = depth.geometry
    if geometry is None:
        return []
    # In numpy: a CPU runs torch's comparisons of a frame, and its bool ops, several times slower.
    depth_map, valid, height = geometry.depth.numpy(), geometry.valid.numpy(), geometry.height.numpy()
    # Hysteresis: a region is seeded where it is clearly below the road and takes in the shallower pixels around
    # it that belong to the same hole, out to near its rim (a dip of d below the plane is a height of -d).
    dip = np.maximum(params.min_dip_m, params.noise_sigmas * height_noise_per_m(height, depth_map, valid) * depth_map)
    seeds = valid & (height < -dip)
    below = valid & (height < -dip * params.rim_fraction)
    k = depth.intrinsics
    area_scale = k.fx * k.fy * geometry.plane.offset
    count, labels, stats = frame_components(below)
    found = []
    for index in range(1, count):
        if stats[index, cv2.CC_STAT_AREA] < params.min_pixels:
            continue
        window = component_window(stats[index])
        inside = labels[window] == index
        if not seeds[window][inside].any():
            continue
        # The d³ / (fx·fy·h) m² of each pixel, computed over the region only.
        region_depth = depth_map[window][inside]
        area = float((region_depth * region_depth * region_depth / area_scale).sum())
        if area < params.min_area_m2:
            continue
        deepest = float(np.quantile(-height[window][inside], 0.95))
        mask = np.zeros(labels.shape, dtype=bool)
        mask[window] = inside
        found.append(Depression(mask, deepest, area, min(deepest / params.full_dip_m, 1.0)))
    return found


def height_noise_per_m(height: np.ndarray, depth: np.ndarray, valid: np.ndarray) -> float:
    """The frame's height noise per metre of depth: a robust spread (1.4826 × the median absolute value) of
    height / depth over the pixels with depth, most of which see the plane itself. A stereo pair's depth error grows
    with depth², so the height error it causes on the road (the depth error × camera height / depth) grows with
    depth; exact depth gives about 0, leaving ``min_dip_m`` to rule."""
    # Every 4th row and column: the median of a sixteenth of the pixels is as robust, and 16x cheaper.
    height, depth, valid = height[::4, ::4], depth[::4, ::4], valid[::4, ::4]
    if not valid.any():
        return 0.0
    return 1.4826 * float(np.median(np.abs(height[valid]) / depth[valid]))
