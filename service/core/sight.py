"""Riding within the range the map can see: the speed from which the bike stops inside the resolved range.

The "assured clear distance ahead" rule of road traffic law, with the camera's resolution for the clear distance.
A surface hazard far ahead is a few image rows tall: a stretch of road ``d`` metres ahead and ``L`` long spans about
``f·h·L / d²`` rows (focal length ``f`` px, camera height ``h``), so the distance at which it still spans a
segmenter's rows grows only with the square root of the resolution. Beyond the **resolved range** an empty map
means "not resolved", not "clear". The planner holds the speed to the one from which the bike stops inside that
range: ``v·REACTION_S + v² / (2·a_brake) ≤ range``, ``a_brake`` the bike's braking limit.

The range is measured straight ahead of the bike on the ground plane, through the request's own camera: the
farthest distance at which ``SMALLEST_HAZARD_M`` of road spans ``RESOLVED_ROWS`` of the perception's rows and lies
in the frame. The perception's rows per frame row (``row_scale``) come with the risk map: below 1 for a segmenter
that shrinks the frame before it looks (the learned one: 128 rows for three quarters of the frame), 1 for masks
made at the frame's resolution (the classical segmenter, a client's own masks).

Checked against what the maps showed, not tuned on scenes: on tuning seeds 9000-9039 (ideal depth), three in four
surface hazards were first mapped beyond this range, with the learned segmenter (at 1.2-2.7× it, quartiles) and
with the renderer's own masks (1.1-1.7×), so the range is about the lower quartile of where hazards are found.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from service.core.camera import Extrinsics, Intrinsics

SMALLEST_HAZARD_M = 1.0
"""The length of road along the line of sight that must be resolved: about the smallest pothole or puddle."""
RESOLVED_ROWS = 1.5
"""Rows of the perception's own input that stretch must span to be found (module docstring: the lower quartile
of the measured detection ranges)."""
REACTION_S = 0.3
"""From the frame to the bike braking: a rider acting on a recommendation (not spotting the hazard himself), and
the map's age of one control step."""
NEAREST_M, FARTHEST_M, STEP_M = 1.0, 150.0, 0.25
"""The distances straight ahead that are looked at."""
_DISTANCES = np.arange(NEAREST_M, FARTHEST_M + STEP_M, STEP_M)


@dataclass(frozen=True)
class SightLimit:
    range_m: float
    """How far ahead the map resolves a hazard (module docstring)."""
    speed: float
    """The speed from which the bike stops within ``range_m`` (m/s)."""
    limits: bool
    """Whether it is below the speed the request asked for, so that the plan holds the bike to it."""


def resolved_range_m(
    intrinsics: Intrinsics,
    extrinsics: Extrinsics,
    position: tuple[float, float, float],
    image_size: tuple[int, int],
    row_scale: float,
) -> float:
    """The farthest distance straight ahead of a bike at ``position`` (world x, y, heading) at which
    ``SMALLEST_HAZARD_M`` of ground spans ``RESOLVED_ROWS`` rows of a perception with ``row_scale`` of its rows per
    row of an image of ``image_size`` (height, width), inside the image; 0 where no distance does."""
    x, y, heading = position
    height, width = image_size
    ahead = np.stack((np.cos(heading), np.sin(heading)))
    near = _rows(intrinsics, extrinsics, x, y, ahead, _DISTANCES)
    far = _rows(intrinsics, extrinsics, x, y, ahead, _DISTANCES + SMALLEST_HAZARD_M)
    row, column, in_front = near
    resolved = (row - far[0]) * row_scale >= RESOLVED_ROWS
    inside = in_front & far[2] & (row >= 0) & (row < height) & (column >= 0) & (column < width)
    found = _DISTANCES[resolved & inside]
    return float(found.max()) if found.size else 0.0


def _rows(
    intrinsics: Intrinsics, extrinsics: Extrinsics, x: float, y: float, ahead: np.ndarray, distances: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Image row, column and whether in front of the camera, of the ground points ``distances`` ahead. The pinhole of
    ``camera.project_points`` in numpy: for these few hundred points, on every /plan, torch's per-op overhead made
    the range cost 340 µs against 56 (the same ranges on the benchmark's 50 cameras, three leans, three scales)."""
    ground = np.stack((x + distances * ahead[0], y + distances * ahead[1], np.zeros_like(distances)))
    camera = extrinsics.rotation @ ground + extrinsics.translation[:, None]
    depth = np.maximum(camera[2], 1e-6)
    row = intrinsics.fy * camera[1] / depth + intrinsics.cy
    column = intrinsics.fx * camera[0] / depth + intrinsics.cx
    return row, column, camera[2] > 1e-6


def stopping_speed(range_m: float, brake: float) -> float:
    """The highest speed from which a bike braking at ``brake`` (m/s²) after ``REACTION_S`` stops within
    ``range_m``: the root of ``v·t + v²/(2a) = range``."""
    reaction = REACTION_S * brake
    return max(0.0, -reaction + math.sqrt(reaction * reaction + 2.0 * brake * range_m))
