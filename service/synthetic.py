"""Synthetic road scenes with exactly known geometry: a flat road with elliptic, flat-bottomed potholes.

The camera's depth image and hazard masks are ray-cast, so the depth estimator, the demo and the benchmarks
have ground truth to compare against. (The closed-loop simulator renders full frames; this is only geometry.)
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from service.core.camera import CameraMount, Extrinsics, Intrinsics, extrinsics_from_mount


@dataclass(frozen=True)
class Pothole:
    x: float
    y: float
    semi_x: float
    """Half-length along the world x axis, metres."""
    semi_y: float
    depth: float
    """Depth of the flat bottom below the road, metres."""


@dataclass(frozen=True)
class RoadScene:
    intrinsics: Intrinsics
    extrinsics: Extrinsics
    depth: np.ndarray
    """(H, W) float32 z-depth in metres; 0 where the ray never meets the road (sky)."""
    masks: list[np.ndarray]
    """One (H, W) bool mask per pothole: the pixels that see into it."""


def road_scene(
    potholes: Sequence[Pothole],
    width: int = 640,
    height: int = 360,
    horizontal_fov: float = math.radians(70.0),
    mount: CameraMount = CameraMount(),
    noise_m: float = 0.0,
    seed: int = 0,
) -> RoadScene:
    """Ray-cast the road seen from a bike at the origin heading along +x, with Gaussian depth noise."""
    intrinsics = Intrinsics.from_fov(width, height, horizontal_fov)
    extrinsics = extrinsics_from_mount(mount, 0.0, 0.0, 0.0)
    rotation, center = extrinsics.rotation, extrinsics.camera_center
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    rays_camera = np.stack(
        ((u - intrinsics.cx) / intrinsics.fx, (v - intrinsics.cy) / intrinsics.fy, np.ones_like(u)), axis=-1
    )
    rays = rays_camera @ rotation  # world directions (R^T applied to row vectors)
    down = rays[..., 2] < -1e-9
    with np.errstate(divide="ignore", invalid="ignore"):
        scale = np.where(down, -center[2] / rays[..., 2], np.inf)
        masks = []
        for pothole in potholes:
            entry = center + scale[..., None] * rays
            inside = down & (_ellipse(pothole, entry[..., 0], entry[..., 1]) <= 1.0)
            bottom_scale = (-pothole.depth - center[2]) / rays[..., 2]
            bottom = center + bottom_scale[..., None] * rays
            sees_bottom = _ellipse(pothole, bottom[..., 0], bottom[..., 1]) <= 1.0
            wall_scale = _exit_scale(pothole, center, rays)
            hit = np.where(sees_bottom, bottom_scale, np.minimum(wall_scale, bottom_scale))
            scale = np.where(inside, hit, scale)
            masks.append(inside)
        # z-depth is the ray parameter times the ray's camera-frame z, which is 1 by construction.
        depth = np.where(np.isfinite(scale), scale, 0.0)
    if noise_m > 0:
        noise = np.random.default_rng(seed).normal(0.0, noise_m, depth.shape)
        depth = np.where(depth > 0, depth + noise, 0.0)
    return RoadScene(intrinsics, extrinsics, depth.astype(np.float32), masks)


def _ellipse(pothole: Pothole, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    return ((x - pothole.x) / pothole.semi_x) ** 2 + ((y - pothole.y) / pothole.semi_y) ** 2


def _exit_scale(pothole: Pothole, center: np.ndarray, rays: np.ndarray) -> np.ndarray:
    """Ray parameter where the ray leaves the pothole's elliptic cylinder (its far wall)."""
    ox, oy = (center[0] - pothole.x) / pothole.semi_x, (center[1] - pothole.y) / pothole.semi_y
    dx, dy = rays[..., 0] / pothole.semi_x, rays[..., 1] / pothole.semi_y
    a = dx * dx + dy * dy
    b = 2 * (ox * dx + oy * dy)
    c = ox * ox + oy * oy - 1.0
    root = np.sqrt(np.maximum(b * b - 4 * a * c, 0.0))
    return (-b + root) / (2 * a)


def road_frame(scene: RoadScene, seed: int = 0) -> np.ndarray:
    """A plain BGR picture of a ray-cast scene: sky where no ray meets the road, noisy mid-grey asphalt, and
    dark potholes (the look the classical-CV defaults expect; the simulator renders real-looking frames)."""
    height, width = scene.depth.shape
    rng = np.random.default_rng(seed)
    rows = np.linspace(0.0, 1.0, height)[:, None, None]
    sky = (np.array([235.0, 200.0, 150.0]) - 40.0 * rows) * np.ones((1, width, 1))
    asphalt = np.array([118.0, 120.0, 122.0]) + rng.normal(0.0, 6.0, (height, width, 1))
    frame = np.where((scene.depth > 0)[..., None], asphalt, sky)
    for mask in scene.masks:
        frame[mask] = (45.0, 45.0, 48.0)
    return np.clip(frame, 0, 255).astype(np.uint8)
