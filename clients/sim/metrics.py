"""What a trial scored, as the paper defines it: success (no contact with any hazard), exposure distance,
clearance, goal reached and time to goal, peak lean and lateral acceleration, and the control rate achieved;
and, beyond the paper, how far the body left the asphalt (success as the paper defines it ignores the road).

Hazards are the world's (``clients.sim.world.Hazard``): an ellipse, or an irregular outline, rotated by ``yaw``
about its centre ``(x, y)``. Every kind is an obstacle, signs included: the rider must keep the whole bike off
potholes, puddles, gravel, cones and signs alike, so ``kind`` does not change the scoring.
"""

from __future__ import annotations

import math
import statistics
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from clients.sim.world import Hazard, Road
from service.core.dynamics import BikeParams

GRID_M = 0.1
"""Largest spacing of the footprint sample grid for the contact test."""
ELLIPSE_ARC_M = 0.01
"""Largest arc between samples of a hazard's boundary for clearance (≤ 5 mm overestimate at a rectangle corner)."""

Values = np.ndarray | float


@dataclass
class TrialRecord:
    """One trial's log, one entry per control step; ``lateral_accel`` is ``v² κ`` (or ``v · yaw rate``)."""

    t: Sequence[float]
    x: Sequence[float]
    y: Sequence[float]
    yaw: Sequence[float]
    v: Sequence[float]
    lean: Sequence[float]
    steer: Sequence[float]
    lateral_accel: Sequence[float]
    goal: tuple[float, float]
    hazards: Sequence[Hazard]
    wall_time_s: float
    steps: int
    goal_radius_m: float = 2.0
    road: Road | None = None
    """The road ridden, for the off-road distance; None where the world's road is not known."""


@dataclass(frozen=True)
class TrialMetrics:
    """A trial's scores; distances are ``inf`` when the world has no hazards, ``control_hz`` is NaN without a
    wall-clock time."""

    success: bool
    exposure_distance_m: float
    clearance_m: float
    goal_reached: bool
    time_to_goal_s: float | None
    max_lean_deg: float
    max_lateral_accel_mps2: float
    control_hz: float
    off_road_m: float = math.nan
    """How far the footprint's corners went past the asphalt's edges at worst, 0 if never; NaN without a road."""
    first_contact_t_s: tuple[float | None, ...] = ()
    """Per hazard: when the footprint first touched it (None: never)."""


def _into_frame(px: Values, py: Values, ox: Values, oy: Values, yaw: Values) -> tuple[np.ndarray, np.ndarray]:
    """World points expressed in the frame at ``(ox, oy)`` rotated by ``yaw`` (broadcasting)."""
    dx, dy = px - ox, py - oy
    c, s = np.cos(yaw), np.sin(yaw)
    return c * dx + s * dy, c * dy - s * dx


def _footprint_points(bike: BikeParams) -> tuple[np.ndarray, np.ndarray]:
    """Body-frame grid over the footprint rectangle, its boundary included, no coarser than ``GRID_M``."""
    along = np.linspace(-bike.rear_overhang, bike.length - bike.rear_overhang, math.ceil(bike.length / GRID_M) + 1)
    across = np.linspace(-bike.width / 2, bike.width / 2, math.ceil(bike.width / GRID_M) + 1)
    u, w = np.meshgrid(along, across)
    return u.ravel(), w.ravel()


def _box_distance(u: np.ndarray, w: np.ndarray, bike: BikeParams) -> np.ndarray:
    """Distance from body-frame points to the footprint rectangle, 0 on or in it."""
    du = np.maximum(np.abs(u - (bike.length / 2 - bike.rear_overhang)) - bike.length / 2, 0.0)
    dw = np.maximum(np.abs(w) - bike.width / 2, 0.0)
    return np.hypot(du, dw)


def _contacts(
    x: np.ndarray, y: np.ndarray, yaw: np.ndarray, hazard: Hazard, grid: tuple[np.ndarray, np.ndarray], bike: BikeParams
) -> np.ndarray:
    """Per step: does the footprint touch the hazard ellipse? A grid point inside the ellipse, or the hazard's
    centre inside the footprint (a hazard smaller than a grid cell can slip between the points)."""
    c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    px = x[:, None] + c * grid[0] - s * grid[1]
    py = y[:, None] + s * grid[0] + c * grid[1]
    inside = (hazard.radius2(px, py) <= 1.0).any(axis=1)
    cu, cw = _into_frame(hazard.x, hazard.y, x, y, yaw)
    return inside | (_box_distance(cu, cw, bike) == 0.0)


def _gap(x: np.ndarray, y: np.ndarray, yaw: np.ndarray, hazard: Hazard, bike: BikeParams) -> np.ndarray:
    """Per step: distance from the footprint rectangle to the hazard's boundary. The boundary is sampled every
    ``ELLIPSE_ARC_M`` and each sample's distance to the rectangle is exact (a box distance in the body frame);
    0 where a sample lies on or in the rectangle. Containment is not seen here: ``_contacts`` covers it."""
    samples = math.ceil(2 * math.pi * hazard.reach_m / ELLIPSE_ARC_M)
    wx, wy = hazard.boundary(max(samples, 64))
    u, w = _into_frame(wx[None, :], wy[None, :], x[:, None], y[:, None], yaw[:, None])
    return _box_distance(u, w, bike).min(axis=1)


def _off_road(x: np.ndarray, y: np.ndarray, yaw: np.ndarray, road: Road, bike: BikeParams) -> float:
    """The furthest any corner of the footprint went past either edge of the asphalt, 0 if none did."""
    along = np.array([-bike.rear_overhang, bike.length - bike.rear_overhang])
    u, w = (values.ravel() for values in np.meshgrid(along, np.array([-bike.width / 2, bike.width / 2])))
    c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    _, offset = road.to_road((x[:, None] + c * u - s * w).ravel(), (y[:, None] + s * u + c * w).ravel())
    return max(float(road.past_edge_m(offset).max(initial=0.0)), 0.0)


def trial_metrics(record: TrialRecord, bike: BikeParams) -> TrialMetrics:
    """Score one trial; the footprint is ``bike.length`` × ``bike.width`` from ``bike.rear_overhang`` behind the
    reference point, oriented by yaw."""
    x, y, yaw = (np.asarray(values, dtype=float) for values in (record.x, record.y, record.yaw))
    grid = _footprint_points(bike)
    exposure = clearance = math.inf
    success = True
    first_contact: list[float | None] = []
    for hazard in record.hazards:
        contact = _contacts(x, y, yaw, hazard, grid, bike)
        success = success and not contact.any()
        first_contact.append(float(record.t[int(np.argmax(contact))]) if contact.any() else None)
        gap = np.where(contact, 0.0, _gap(x, y, yaw, hazard, bike))
        clearance = min(clearance, float(gap.min(initial=math.inf)))
        exposure = min(exposure, float(np.hypot(x - hazard.x, y - hazard.y).min(initial=math.inf)))
    at_goal = np.flatnonzero(np.hypot(x - record.goal[0], y - record.goal[1]) <= record.goal_radius_m)
    return TrialMetrics(
        success=success,
        exposure_distance_m=exposure,
        clearance_m=clearance,
        goal_reached=at_goal.size > 0,
        time_to_goal_s=float(record.t[at_goal[0]]) if at_goal.size else None,
        max_lean_deg=math.degrees(float(np.abs(np.asarray(record.lean, dtype=float)).max(initial=0.0))),
        max_lateral_accel_mps2=float(np.abs(np.asarray(record.lateral_accel, dtype=float)).max(initial=0.0)),
        control_hz=record.steps / record.wall_time_s if record.wall_time_s > 0 else math.nan,
        off_road_m=math.nan if record.road is None else _off_road(x, y, yaw, record.road, bike),
        first_contact_t_s=tuple(first_contact),
    )


def aggregate(metrics: list[TrialMetrics]) -> dict:
    """Across trials: rates and means, the worst lean, and the median control rate (robust to a slow trial).
    ``mean_time_to_goal_s`` averages the trials that reached the goal (None if none did)."""
    if not metrics:
        raise ValueError("aggregate needs at least one trial")
    times = [m.time_to_goal_s for m in metrics if m.time_to_goal_s is not None]
    rates = [m.control_hz for m in metrics if not math.isnan(m.control_hz)]
    off_road = [m.off_road_m for m in metrics if not math.isnan(m.off_road_m)]
    return {
        "success_rate": statistics.fmean(m.success for m in metrics),
        "exposure_distance_m": statistics.fmean(m.exposure_distance_m for m in metrics),
        "clearance_m": statistics.fmean(m.clearance_m for m in metrics),
        "goal_rate": statistics.fmean(m.goal_reached for m in metrics),
        "mean_time_to_goal_s": statistics.fmean(times) if times else None,
        "max_lean_deg": max(m.max_lean_deg for m in metrics),
        "control_hz": statistics.median(rates) if rates else math.nan,
        "off_road_rate": statistics.fmean(m > 0 for m in off_road) if off_road else math.nan,
        "max_off_road_m": max(off_road) if off_road else math.nan,
        "trials": len(metrics),
    }
