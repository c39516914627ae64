"""The simulated world: one road (straight or a constant-radius arc) and the hazards on it, in docs/DESIGN.md §3 frames.

Road coordinates: ``s`` is arc length along the reference line, the centre of lane 0 (the bike's, right-hand lane),
starting at the world origin heading +x; ``offset`` is the signed distance from that line, > 0 to the left. Lane 0
spans ``offset`` in [-w/2, w/2] and lanes are numbered leftwards, so the road spans [-w/2, (lanes - 1/2)·w].
Potholes are smooth bowls, ``depth(r) = depth_m·(1 - r²)`` with ``r`` the elliptic radius (1 on the rim).

A hazard's outline is an ellipse, or an irregular one: the ellipse's radius at each angle scaled by a sum of
harmonics ``1 + Σ a_k cos(k θ + φ_k)`` (``outline``), where ``θ`` is the angle in the frame in which the ellipse is a
unit circle. Real potholes and stains are not ellipses. Distractors are marks on the road that are no hazard
(manhole covers, patches, tar seams, oil stains, painted arrows and text, tyre marks) and hard shadows; they are
drawn, never scored as hazards.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal, get_args

import numpy as np

HazardKind = Literal["pothole", "puddle", "gravel", "cone", "sign"]
VERTICAL_KINDS = ("cone", "sign")
"""Hazards that stand up from the road; the others lie on (or in) its surface."""
DistractorKind = Literal["manhole", "patch", "tar-seam", "oil-stain", "arrow", "text", "tyre-marks", "shadow"]
DISTRACTOR_KINDS: tuple[DistractorKind, ...] = get_args(DistractorKind)
Harmonics = tuple[tuple[float, float], ...]
"""``(a_k, φ_k)`` for k = 2, 3, …: an outline's radius scale is ``1 + Σ a_k cos(k θ + φ_k)``."""


def to_local(x0: float, y0: float, yaw: float, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World points in the frame centred at ``(x0, y0)`` with its x along ``yaw``."""
    c, s = np.cos(yaw), np.sin(yaw)
    dx, dy = x - x0, y - y0
    return c * dx + s * dy, -s * dx + c * dy


def outline_scale(outline: Harmonics, theta: np.ndarray) -> np.ndarray:
    """The outline's radius scale at normalized angles ``theta`` (1 everywhere for an ellipse)."""
    scale = np.ones_like(theta)
    for k, (amplitude, phase) in enumerate(outline, start=2):
        scale += amplitude * np.cos(k * theta + phase)
    return scale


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
    outline: Harmonics = ()
    """Surface hazards: the irregular outline's harmonics (module docstring); () for an ellipse."""
    rim: float = 0.3
    """Potholes: how far the lighter broken rim reaches past the outline, in squared elliptic radius."""

    def local(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World points in the hazard's own frame (centre at the origin, x along ``yaw``)."""
        return to_local(self.x, self.y, self.yaw, x, y)

    def radius2(self, x: np.ndarray, y: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """Squared elliptic radius of world points (1 on the outline grown by ``margin`` metres; the irregular
        outline's scale is applied to the ellipse before the margin)."""
        u, v = self.local(np.asarray(x), np.asarray(y))
        if not self.outline:
            return (u / (self.semi_x + margin)) ** 2 + (v / (self.semi_y + margin)) ** 2
        scale = outline_scale(self.outline, np.arctan2(v / self.semi_y, u / self.semi_x))
        return (u / (self.semi_x * scale + margin)) ** 2 + (v / (self.semi_y * scale + margin)) ** 2

    def boundary(self, samples: int) -> tuple[np.ndarray, np.ndarray]:
        """``samples`` world points evenly spaced in angle along the outline."""
        theta = np.linspace(0.0, 2 * np.pi, samples, endpoint=False)
        scale = outline_scale(self.outline, theta)
        u, v = self.semi_x * scale * np.cos(theta), self.semi_y * scale * np.sin(theta)
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        return self.x + c * u - s * v, self.y + s * u + c * v

    @property
    def reach_m(self) -> float:
        """The furthest the outline reaches from the centre."""
        return max(self.semi_x, self.semi_y) * float(outline_scale(self.outline, np.linspace(0, 2 * np.pi, 64)).max())

    def contains(self, x: np.ndarray | float, y: np.ndarray | float, margin: float = 0.0) -> np.ndarray:
        """Whether points lie in the footprint grown by ``margin`` (its half-axes grown, a close stand-in for the
        true offset curve, exact for a circle)."""
        return self.radius2(x, y, margin) <= 1.0

    def depth_at(self, x: np.ndarray | float, y: np.ndarray | float) -> np.ndarray:
        """Metres below the road surface: the pothole bowl's profile, 0 outside it and for other kinds."""
        if self.kind != "pothole":
            return np.zeros(np.broadcast(np.asarray(x), np.asarray(y)).shape)
        return self.depth_m * np.clip(1.0 - self.radius2(x, y), 0.0, None)


def truth_label(hazard: Hazard) -> str:
    """What a hazard is called: its kind, "traffic cone" for a cone, "roadwork sign" for a sign, and
    "water-filled pothole" for a pothole under water (it looks like a puddle)."""
    if hazard.kind == "pothole" and hazard.water_filled:
        return "water-filled pothole"
    return {"cone": "traffic cone", "sign": "roadwork sign"}.get(hazard.kind, hazard.kind)


@dataclass(frozen=True)
class Distractor:
    """A mark on the road that is no hazard, or a hard shadow (``DistractorKind``): a shape of half-extents
    ``semi_x`` (along ``yaw``) and ``semi_y`` centred at ``(x, y)``, flat on the road."""

    kind: DistractorKind
    x: float
    y: float
    semi_x: float
    semi_y: float
    yaw: float = 0.0
    depth_m: float = 0.0
    """Flat: for the renderer's view windows, which hazards share."""
    height_m: float = 0.0

    def local(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return to_local(self.x, self.y, self.yaw, x, y)

    @property
    def reach_m(self) -> float:
        return math.hypot(self.semi_x, self.semi_y)


@dataclass(frozen=True)
class World:
    road: Road
    hazards: tuple[Hazard, ...] = ()
    distractors: tuple[Distractor, ...] = ()
