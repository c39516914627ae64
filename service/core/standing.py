"""Hazards that stand up from the road (cones, signs, barriers), placed on the ground from depth, so that the
planner goes round them as obstacles instead of pricing them as marks on the road.

The risk map is sampled through the ground homography, which reads every pixel as ground: a cone's upper half
lands metres behind the cone, and only the few rows at its base are where the cone is. A few rows are easy to
miss and cost no more than a stain. With metric depth each of a segment's pixels is a 3-D point; a segment
whose points rise more than ``STANDING_HEIGHT_M`` above the road plane stands, and its footprint is the circle
around those points dropped onto the plane. Touching it is then infeasible for the planner, as for any obstacle.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from service.core.camera import Extrinsics
from service.core.road_plane import RoadGeometry

STANDING_HEIGHT_M = 0.15
"""A segment whose 90th-percentile height above the road exceeds this stands (a cone is 0.3 to 1 m tall)."""
MIN_RADIUS_M = 0.1
"""Footprints are at least this wide: a camera sees a post's or cone's front, not its full girth."""
_ABOVE_ROAD_M = 0.03
"""Points lower than this are the road around the base, not the object."""


@dataclass(frozen=True)
class StandingObstacle:
    """A footprint on the road plane, in the camera frame of the frame it was seen in (metres)."""

    label: str
    x: float
    y: float
    z: float
    radius: float

    def in_world(self, extrinsics: Extrinsics) -> tuple[float, float, float]:
        """``(x, y, radius)`` on the world's ground, through the camera's ``T_cw``."""
        world = extrinsics.rotation.T @ (np.array([self.x, self.y, self.z]) - extrinsics.translation)
        return float(world[0]), float(world[1]), self.radius


def standing_obstacles(geometry: RoadGeometry, segments: Sequence[tuple[str, np.ndarray]]) -> list[StandingObstacle]:
    """The footprint of every ``(label, mask)`` segment that stands above the road plane."""
    height = geometry.height
    normal = geometry.plane.normal
    found = []
    for label, mask in segments:
        inside = torch.as_tensor(mask) & geometry.valid
        if not inside.any():
            continue
        heights = height[inside]
        if float(torch.quantile(heights, 0.9)) < STANDING_HEIGHT_M:
            continue
        above = heights > _ABOVE_ROAD_M
        base = geometry.points[inside][above] - heights[above, None] * normal  # dropped onto the plane
        centre = base.mean(dim=0)
        radius = max(float((base - centre).norm(dim=1).max()), MIN_RADIUS_M)
        found.append(StandingObstacle(label, *(float(value) for value in centre), radius=radius))
    return found
