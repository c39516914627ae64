"""The simulated world: one road (straight or a constant-radius arc) and the hazards on it, in DESIGN.md §3 frames.

Road coordinates: ``s`` is arc length along the reference line, the centre of lane 0 (the bike's, right-hand lane),
starting at the world origin heading +x; ``offset`` is the signed distance from that line, > 0 to the left. Lane 0
spans ``offset`` in [-w/2, w/2] and lanes are numbered leftwards, so the road spans [-w/2, (lanes - 1/2)·w].
Potholes are smooth bowls, ``depth(r) = depth_m·(1 - r²)`` with ``r`` the elliptic radius (1 on the rim).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

HazardKind = Literal["pothole", "puddle", "gravel", "cone", "sign"]
VERTICAL_KINDS = ("cone", "sign")
"""Hazards that stand up from the road; the others lie on (or in) its surface."""


@dataclass(frozen=True)
class Road:
    kind: Literal["straight", "arc"]
    length_m: float
    lane_width_m: float = 3.5
    lanes: int = 2
    shoulder_m: float = 1.0
    radius_m: float | None = None
    """Arc only: signed radius of the reference line, > 0 bends left, < 0 right."""

    def __post_init__(self) -> None:
        if self.length_m <= 0 or self.lane_width_m <= 0 or self.lanes < 1 or self.shoulder_m < 0:
            raise ValueError("length_m and lane_width_m must be > 0, lanes >= 1 and shoulder_m >= 0")
        if (self.kind == "arc") != (self.radius_m is not None):
            raise ValueError("radius_m is required for an arc road and not allowed for a straight one")
        reach = max(self.left_edge_m, -self.right_edge_m) + self.shoulder_m
        if self.radius_m is not None and abs(self.radius_m) <= reach:
            raise ValueError(f"|radius_m| must exceed {reach} m (the road's reach from lane 0's centre)")

    @property
    def width_m(self) -> float:
        return self.lanes * self.lane_width_m

    @property
    def right_edge_m(self) -> float:
        """Offset of the road's right edge (the edge of lane 0)."""
        return -self.lane_width_m / 2

    @property
    def left_edge_m(self) -> float:
        return self.right_edge_m + self.width_m

    def past_edge_m(self, offset: np.ndarray | float) -> np.ndarray:
        """How far road offsets lie beyond the asphalt's nearer edge (shoulder, then verge); <= 0 on the asphalt."""
        from_right = np.asarray(offset) - self.right_edge_m
        return np.maximum(-from_right, from_right - self.width_m)

    def curvature(self, offset: float) -> float:
        """Signed curvature (1/m, > 0 bending left) of the line at ``offset`` from the reference line: 0 on a
        straight road, ``1 / (R - offset)`` on an arc."""
        return 0.0 if self.radius_m is None else 1.0 / (self.radius_m - offset)

    def centerline(self, s: np.ndarray | float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """World ``(x, y, heading)`` of the reference line at arc length ``s``."""
        s = np.asarray(s, dtype=np.float64)
        if self.radius_m is None:
            return s, np.zeros_like(s), np.zeros_like(s)
        radius = self.radius_m
        heading = s / radius
        return radius * np.sin(heading), radius * (1.0 - np.cos(heading)), heading

    def to_world(self, s: np.ndarray | float, offset: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
        x, y, heading = self.centerline(s)
        offset = np.asarray(offset, dtype=np.float64)
        return x - offset * np.sin(heading), y + offset * np.cos(heading)

    def to_road(self, x: np.ndarray | float, y: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
        """Road ``(s, offset)`` of world points; exact, for points on the near side of an arc's centre."""
        return self.arc_length(x, y), self.offset(x, y)

    def arc_length(self, x: np.ndarray | float, y: np.ndarray | float) -> np.ndarray:
        """Road ``s`` of world points, as ``to_road`` gives it."""
        x, y = np.asarray(x), np.asarray(y)
        if self.radius_m is None:
            return x
        radius = self.radius_m
        sign = np.sign(radius)
        # Seen from the centre of curvature (0, R), the point lies at (R - offset)·(sin h, -cos h).
        return np.arctan2(sign * x, -sign * (y - radius)) * radius

    def offset(self, x: np.ndarray | float, y: np.ndarray | float) -> np.ndarray:
        """Road ``offset`` of world points, as ``to_road`` gives it; on an arc, far cheaper than the arc length."""
        x, y = np.asarray(x), np.asarray(y)
        if self.radius_m is None:
            return y
        radius = self.radius_m
        dy = y - radius
        return radius - np.sign(radius) * np.sqrt(x * x + dy * dy)


@dataclass(frozen=True)
class Hazard:
    kind: HazardKind
    x: float
    y: float
    semi_x: float
    """Half-axis along the hazard's own x (its ``yaw`` direction), metres; a cone's base radius."""
    semi_y: float
    yaw: float = 0.0
    depth_m: float = 0.0
    """Potholes: depth at the centre of the bowl, metres."""
    water_filled: bool = False
    """A pothole under water: it looks like a puddle, but the wheel still drops into it."""
    height_m: float = 0.0
    """Cones and signs: height above the road, metres."""

    def local(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World points in the hazard's own frame (centre at the origin, x along ``yaw``)."""
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        dx, dy = x - self.x, y - self.y
        return c * dx + s * dy, -s * dx + c * dy

    def radius2(self, x: np.ndarray, y: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """Squared elliptic radius of world points (1 on the outline grown by ``margin`` metres)."""
        u, v = self.local(np.asarray(x), np.asarray(y))
        return (u / (self.semi_x + margin)) ** 2 + (v / (self.semi_y + margin)) ** 2

    def contains(self, x: np.ndarray | float, y: np.ndarray | float, margin: float = 0.0) -> np.ndarray:
        """Whether points lie in the footprint grown by ``margin`` (its half-axes grown, a close stand-in for the
        true offset curve, exact for a circle)."""
        return self.radius2(x, y, margin) <= 1.0

    def depth_at(self, x: np.ndarray | float, y: np.ndarray | float) -> np.ndarray:
        """Metres below the road surface: the pothole bowl's profile, 0 outside it and for other kinds."""
        if self.kind != "pothole":
            return np.zeros(np.broadcast(np.asarray(x), np.asarray(y)).shape)
        return self.depth_m * np.clip(1.0 - self.radius2(x, y), 0.0, None)


@dataclass(frozen=True)
class World:
    road: Road
    hazards: tuple[Hazard, ...] = ()
