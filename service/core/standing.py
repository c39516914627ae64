"""Hazards that stand up from the road (cones, signs, barriers), placed on the ground from depth, so that the
planner goes round them as obstacles instead of pricing them as marks on the road.

The risk map is sampled through the ground homography, which reads every pixel as ground: a cone's upper half
lands metres behind the cone, and only the few rows at its base are where the cone is. A few rows are easy to
miss and cost no more than a stain. With metric depth each of a segment's pixels is a 3-D point; a segment
whose points rise more than ``STANDING_HEIGHT_M`` above the road plane stands, and its footprint is the circle
around those points dropped onto the plane; so does any other compact group of raised points, segmented or not.
Touching one is then infeasible for the planner, as for any obstacle.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
import torch

from service.core.camera import Extrinsics
from service.core.masks import Window, component_window, frame_components
from service.core.road_plane import RoadGeometry

STANDING_HEIGHT_M = 0.15
"""A segment whose 90th-percentile height above the road exceeds this stands (a cone is 0.3 to 1 m tall)."""
MIN_RADIUS_M = 0.1
"""Footprints are at least this wide: a camera sees a post's or cone's front, not its full girth."""
_ABOVE_ROAD_M = 0.03
"""Points lower than this are the road around the base, not the object."""
OBSTACLE_LABEL = "obstacle"
"""What a standing group of points that no segment names is called."""
MIN_UNLABELLED_PIXELS = 6
"""Smaller groups of raised points are depth noise (a 0.5 m cone 30 m ahead is about 16 pixels)."""
MAX_UNLABELLED_GROUPS = 32
"""Only the largest groups are looked at, so noisy depth (hundreds of specks) cannot make a risk map slow."""
MAX_UNLABELLED_RADIUS_M = 1.5
"""Wider unnamed groups are taken for ground rising away from the frame's plane (a slope ahead), not an object."""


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
    """The footprint of every ``(label, mask)`` segment that stands above the road plane, then of every other
    compact group of points that does (labelled ``obstacle``): depth finds a cone whatever its colour, from
    further off than its colour can (JPEG washes a small cone's orange out)."""
    found, claimed = [], torch.zeros_like(geometry.valid)
    for label, mask in segments:
        region = geometry.with_depth(mask)
        footprint = None if region is None else _footprint(geometry, label, *region)
        if region is not None and footprint is not None:
            found.append(footprint)
            window, inside = region
            claimed[window] |= inside
    # In numpy: a CPU runs torch's comparisons of a frame, and its bool ops, several times slower.
    raised = (geometry.height.numpy() > _ABOVE_ROAD_M) & geometry.valid.numpy()
    _, components, stats = frame_components(raised)
    areas = stats[1:, cv2.CC_STAT_AREA]
    largest = [int(i) + 1 for i in np.argsort(-areas)[:MAX_UNLABELLED_GROUPS] if areas[i] >= MIN_UNLABELLED_PIXELS]
    for index in largest:
        window = component_window(stats[index])
        group = torch.from_numpy(components[window] == index)
        if (group & claimed[window]).any():  # the rest of a segment's object (its mask rarely covers all of it)
            continue
        footprint = _footprint(geometry, OBSTACLE_LABEL, window, group)
        if footprint is not None and footprint.radius <= MAX_UNLABELLED_RADIUS_M:
            found.append(footprint)
    return found


def _footprint(geometry: RoadGeometry, label: str, window: Window, inside: torch.Tensor) -> StandingObstacle | None:
    """The footprint of the points ``inside`` the ``window`` (a non-empty mask of valid pixels), None if they do
    not stand."""
    heights = geometry.height[window][inside]
    if float(torch.quantile(heights, 0.9)) < STANDING_HEIGHT_M:
        return None
    above = heights > _ABOVE_ROAD_M
    base = geometry.points(window)[inside][above] - heights[above, None] * geometry.plane.normal  # onto the plane
    centre = base.mean(dim=0)
    radius = max(float((base - centre).norm(dim=1).max()), MIN_RADIUS_M)
    return StandingObstacle(label, *(float(value) for value in centre), radius=radius)
