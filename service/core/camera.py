"""Pinhole camera geometry in the frames of docs/DESIGN.md §3.

World: x forward, y left, z up (metres). Camera: OpenCV (x right, y down, z forward).
``Extrinsics`` is the world→camera transform ``T_cw``; pixels are ``(u, v)`` = (column, row).
Projection works on torch tensors on any device and batches over a leading dimension.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from service.core.errors import InputError, require_finite_fields

NEAR_PLANE_M = 0.1
"""Points closer to the camera than this along its optical axis are never projected."""

RIGIDITY_TOLERANCE = 1e-3
"""How far ``R^T R`` may stray from the identity (and det R from 1): room for JSON round-off."""

_LAST_ROW = np.array([0.0, 0.0, 0.0, 1.0])
_IDENTITY = np.eye(3)


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics in pixels."""

    fx: float
    fy: float
    cx: float
    cy: float

    def __post_init__(self) -> None:
        require_finite_fields(self, "intrinsics")
        for name in ("fx", "fy"):
            if getattr(self, name) <= 0:
                raise InputError(f"intrinsics.{name}", "focal length must be > 0 (the matrix K would be singular)")

    def matrix(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def tensor(self, device: torch.device | str = "cpu", dtype: torch.dtype = torch.float32) -> torch.Tensor:
        return torch.as_tensor(self.matrix(), dtype=dtype, device=device)

    @staticmethod
    def from_fov(width: int, height: int, horizontal_fov: float) -> Intrinsics:
        """Square pixels, principal point at the image centre, horizontal field of view in radians."""
        if not 0 < horizontal_fov < math.pi:
            raise InputError("horizontal_fov", "must lie in (0, pi) radians")
        focal = (width / 2) / math.tan(horizontal_fov / 2)
        return Intrinsics(focal, focal, (width - 1) / 2, (height - 1) / 2)


@dataclass(frozen=True)
class Extrinsics:
    """The rigid world→camera transform ``T_cw`` as a 4×4 matrix, validated on construction.

    ``matrix`` may be any 4×4 array-like (row-major nested lists as in the HTTP contract).
    """

    matrix: np.ndarray | Sequence[Sequence[float]]

    def __post_init__(self) -> None:
        try:
            matrix = np.array(self.matrix, dtype=np.float64)
        except (TypeError, ValueError):
            raise InputError("extrinsics", "must be a 4x4 matrix of numbers (row-major nested lists)") from None
        if matrix.shape != (4, 4):
            raise InputError("extrinsics", f"must be a 4x4 matrix, got shape {list(matrix.shape)}")
        if not np.isfinite(matrix).all():
            raise InputError("extrinsics", "must contain only finite numbers")
        if np.abs(matrix[3] - _LAST_ROW).max() > RIGIDITY_TOLERANCE:
            raise InputError("extrinsics", "last row must be [0, 0, 0, 1]")
        rotation = matrix[:3, :3]
        if np.abs(rotation.T @ rotation - _IDENTITY).max() > RIGIDITY_TOLERANCE:
            raise InputError("extrinsics", "rotation block is not orthonormal: T_cw must be a rigid transform")
        if abs(np.linalg.det(rotation) - 1.0) > RIGIDITY_TOLERANCE:
            raise InputError("extrinsics", "rotation block has determinant -1 (a reflection), not +1")
        matrix.setflags(write=False)
        object.__setattr__(self, "matrix", matrix)

    @property
    def rotation(self) -> np.ndarray:
        return self.matrix[:3, :3]

    @property
    def translation(self) -> np.ndarray:
        return self.matrix[:3, 3]

    @property
    def camera_center(self) -> np.ndarray:
        """The camera's position in the world frame."""
        return -self.rotation.T @ self.translation

    def tensor(self, device: torch.device | str = "cpu", dtype: torch.dtype = torch.float32) -> torch.Tensor:
        return torch.tensor(self.matrix, dtype=dtype, device=device)


@dataclass(frozen=True)
class CameraMount:
    """Where the camera sits on the bike, relative to its reference point (rear-wheel contact)."""

    height: float = 1.2
    """Metres above the ground."""
    pitch: float = 0.12
    """Radians; > 0 tilts the optical axis down toward the road."""
    roll: float = 0.0
    """Radians; > 0 tilts the camera's top to the left (the sign of a left lean)."""
    yaw: float = 0.0
    """Radians; > 0 turns the optical axis to the left."""
    forward: float = 0.0
    """Metres ahead of the reference point."""


def _rot_x(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _rot_y(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _rot_z(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


# Columns: the camera's x (right), y (down) and z (forward) axes in the vehicle frame (x fwd, y left, z up).
_CAMERA_AXES_IN_VEHICLE = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def extrinsics_from_mount(mount: CameraMount, x: float, y: float, yaw: float, lean: float = 0.0) -> Extrinsics:
    """``T_cw`` for a camera on a bike at world pose ``(x, y, yaw)``, leaned by ``lean`` (> 0 left).

    The bike leans about its ground contact line, so a lean moves the camera sideways as well as rolling it.
    """
    body = _rot_z(yaw) @ _rot_x(-lean)
    mount_rotation = _rot_z(mount.yaw) @ _rot_y(mount.pitch) @ _rot_x(-mount.roll)
    camera_to_world = body @ mount_rotation @ _CAMERA_AXES_IN_VEHICLE
    center = np.array([x, y, 0.0]) + body @ np.array([mount.forward, 0.0, mount.height])
    matrix = np.eye(4)
    matrix[:3, :3] = camera_to_world.T
    matrix[:3, 3] = -camera_to_world.T @ center
    return Extrinsics(matrix)


@dataclass(frozen=True)
class Projection:
    """Pixels of projected points; ``uv`` is NaN wherever ``valid`` is False."""

    uv: torch.Tensor
    depth: torch.Tensor
    valid: torch.Tensor


def project_points(
    points_world: torch.Tensor, K: torch.Tensor, T_cw: torch.Tensor, near: float = NEAR_PLANE_M
) -> Projection:
    """Project world points ``(..., N, 3)`` through ``K (..., 3, 3)`` and ``T_cw (..., 4, 4)``.

    Points whose camera-frame depth is below ``near`` (at or behind the camera) are flagged invalid.
    """
    rotation = T_cw[..., :3, :3]
    translation = T_cw[..., :3, 3].unsqueeze(-2)
    points_camera = points_world @ rotation.transpose(-1, -2) + translation
    depth = points_camera[..., 2]
    valid = depth > near
    safe_depth = torch.where(valid, depth, torch.ones_like(depth))
    fx, fy = K[..., 0, 0].unsqueeze(-1), K[..., 1, 1].unsqueeze(-1)
    cx, cy = K[..., 0, 2].unsqueeze(-1), K[..., 1, 2].unsqueeze(-1)
    u = fx * points_camera[..., 0] / safe_depth + cx
    v = fy * points_camera[..., 1] / safe_depth + cy
    uv = torch.stack((u, v), dim=-1)
    uv = torch.where(valid.unsqueeze(-1), uv, torch.full_like(uv, float("nan")))
    return Projection(uv=uv, depth=depth, valid=valid)


def ground_homography(K: torch.Tensor, T_cw: torch.Tensor) -> torch.Tensor:
    """The 3×3 map ``[x, y, 1] → w·[u, v, 1]`` for world points on the ground plane z = 0.

    Its third output row is the camera-frame depth ``w`` of the point (K's last row is [0, 0, 1]).
    """
    columns = torch.cat((T_cw[..., :3, 0:2], T_cw[..., :3, 3:4]), dim=-1)
    return K @ columns


def pixels_to_ground(
    uv: torch.Tensor, K: torch.Tensor, T_cw: torch.Tensor, ground_z: float = 0.0
) -> tuple[torch.Tensor, torch.Tensor]:
    """Back-project pixels ``(..., N, 2)`` onto the plane z = ``ground_z``.

    Returns world points ``(..., N, 3)`` and a mask of rays that meet the plane in front of the camera
    (rays at or above the horizon do not; their points are NaN).
    """
    ones = torch.ones_like(uv[..., :1])
    rays_camera = torch.cat((uv, ones), dim=-1) @ torch.linalg.inv(K).transpose(-1, -2)
    rotation = T_cw[..., :3, :3]
    rays_world = rays_camera @ rotation  # R^T applied to row vectors
    center = -(rotation.transpose(-1, -2) @ T_cw[..., :3, 3:4]).squeeze(-1).unsqueeze(-2)
    ray_z = rays_world[..., 2]
    hits = ray_z.abs() > 1e-9
    scale = (ground_z - center[..., 2]) / torch.where(hits, ray_z, torch.ones_like(ray_z))
    valid = hits & (scale > 0)
    points = center + scale.unsqueeze(-1) * rays_world
    points = torch.where(valid.unsqueeze(-1), points, torch.full_like(points, float("nan")))
    return points, valid


def pixel_rays(rows: torch.Tensor, cols: torch.Tensor, K: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(x/z, y/z)`` of the camera-frame rays through pixel columns ``cols`` and rows ``rows``: the point at
    z-depth ``d`` on a pixel's ray is ``d·(x/z, y/z, 1)``. Each only depends on one of the two, so the rays of a
    whole image are a row of ``x/z`` and a column of ``y/z``."""
    return (cols - K[0, 2]) / K[0, 0], (rows - K[1, 2]) / K[1, 1]


def backproject_pixels(rows: torch.Tensor, cols: torch.Tensor, depth: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """Camera-frame points ``(..., 3)`` of the pixels at ``rows``, ``cols`` (float, broadcast to ``depth``'s
    shape) with metric z-depth ``depth``."""
    x_over_z, y_over_z = pixel_rays(rows, cols, K)
    points = depth.new_empty((*depth.shape, 3))
    # Written in place: on a CPU, stacking the three planes costs about three times as much.
    points[..., 0] = x_over_z * depth
    points[..., 1] = y_over_z * depth
    points[..., 2] = depth
    return points


def backproject_depth(depth: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """Camera-frame points ``(H, W, 3)`` of a metric z-depth image ``(H, W)`` (depth along the optical axis)."""
    height, width = depth.shape
    rows = torch.arange(height, device=depth.device, dtype=depth.dtype)
    cols = torch.arange(width, device=depth.device, dtype=depth.dtype)
    return backproject_pixels(rows[:, None], cols, depth, K)
