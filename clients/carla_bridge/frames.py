"""Conversions between CARLA's frames and encodings and ours (docs/DESIGN.md §3): the one module that knows both.

CARLA (Unreal Engine 4) is left-handed: x forward, y right, z up, metres; a rotation is UE4's (pitch, yaw, roll) in
degrees, composed as CARLA's ``Transform.get_matrix``. Ours is right-handed: x forward, y left, z up. A scenario's
world is placed in the CARLA map by an *anchor*, the CARLA pose of our origin: our x runs along the anchor's
forward vector and our y along its left (CARLA's −right), so a point maps as ``p_carla = A · F · p_ours`` with
``A`` the anchor's matrix and ``F = diag(1, −1, 1)`` (the handedness flip). A CARLA camera looks along its local +x
with y right and z up; OpenCV's axes (ours) are ``x_cv = y_ue, y_cv = −z_ue, z_cv = x_ue``.

Poses of bodies on our ground are built from ``service.core.camera.extrinsics_from_mount`` (a camera whose optical
axis is the body's forward axis has the body's UE4 frame), so the lean and mount conventions stay in one place.
This module imports no ``carla``: it reads a ``carla.Transform`` by attribute and works on numbers.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from service.core.camera import CameraMount, Extrinsics, Intrinsics, extrinsics_from_mount

DEPTH_FAR_M = 1000.0
"""CARLA's depth camera encodes [0, 1000] m; a pixel at the far plane saw nothing (the sky)."""
_DEPTH_SCALE = DEPTH_FAR_M / (256**3 - 1)

_FLIP = np.diag([1.0, -1.0, 1.0, 1.0])
"""Our right-handed coordinates ↔ the anchor's left-handed local coordinates (its own inverse)."""
_UE_TO_CV = np.array([[0.0, 1.0, 0.0, 0.0], [0.0, 0.0, -1.0, 0.0], [1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]])
"""A UE4 camera's local coordinates (x forward, y right, z up) → OpenCV's (x right, y down, z forward)."""


@dataclass(frozen=True)
class UePose:
    """A CARLA transform as plain numbers: location in metres (CARLA's world), rotation in UE4 degrees."""

    x: float = 0.0
    y: float = 0.0
    z: float = 0.0
    pitch: float = 0.0
    """Degrees, > 0 nose up."""
    yaw: float = 0.0
    """Degrees, > 0 turning right (towards CARLA's +y) seen from above."""
    roll: float = 0.0

    @staticmethod
    def of(transform: Any) -> UePose:
        """The pose of a ``carla.Transform`` (or anything with its ``location`` and ``rotation`` attributes)."""
        location, rotation = transform.location, transform.rotation
        return UePose(location.x, location.y, location.z, rotation.pitch, rotation.yaw, rotation.roll)

    def matrix(self) -> np.ndarray:
        """The 4×4 local → world matrix, as CARLA's ``Transform.get_matrix`` builds it."""
        cp, sp = math.cos(math.radians(self.pitch)), math.sin(math.radians(self.pitch))
        cy, sy = math.cos(math.radians(self.yaw)), math.sin(math.radians(self.yaw))
        cr, sr = math.cos(math.radians(self.roll)), math.sin(math.radians(self.roll))
        return np.array(
            [
                [cp * cy, cy * sp * sr - sy * cr, -cy * sp * cr - sy * sr, self.x],
                [cp * sy, sy * sp * sr + cy * cr, -sy * sp * cr + cy * sr, self.y],
                [sp, -cp * sr, cp * cr, self.z],
                [0.0, 0.0, 0.0, 1.0],
            ]
        )

    @staticmethod
    def from_matrix(matrix: np.ndarray) -> UePose:
        """The inverse of ``matrix`` for a rigid, proper (det +1) 4×4 transform; pitch in [−90°, 90°]."""
        m = np.asarray(matrix, dtype=np.float64)
        pitch = math.degrees(math.asin(max(-1.0, min(1.0, m[2, 0]))))
        yaw = math.degrees(math.atan2(m[1, 0], m[0, 0]))
        roll = math.degrees(math.atan2(-m[2, 1], m[2, 2]))
        return UePose(float(m[0, 3]), float(m[1, 3]), float(m[2, 3]), pitch, yaw, roll)


def points_to_ours(points_carla: np.ndarray, anchor: UePose) -> np.ndarray:
    """CARLA world points ``(N, 3)`` in our world frame."""
    points = np.asarray(points_carla, dtype=np.float64)
    to_ours = _FLIP @ np.linalg.inv(anchor.matrix())
    return points @ to_ours[:3, :3].T + to_ours[:3, 3]


def camera_extrinsics(camera: UePose, anchor: UePose) -> Extrinsics:
    """``T_cw`` (our world → OpenCV camera) of a CARLA camera at ``camera``: ``UE→CV · M⁻¹ · A · F``."""
    return Extrinsics(_UE_TO_CV @ np.linalg.inv(camera.matrix()) @ anchor.matrix() @ _FLIP)


def camera_pose(extrinsics: Extrinsics, anchor: UePose) -> UePose:
    """The CARLA pose of a camera whose ``T_cw`` in our world is ``extrinsics`` (the inverse of
    ``camera_extrinsics``)."""
    return UePose.from_matrix(anchor.matrix() @ _FLIP @ np.linalg.inv(extrinsics.matrix) @ _UE_TO_CV)


def ground_pose(anchor: UePose, x: float, y: float, yaw: float, lean: float = 0.0, ahead: float = 0.0) -> UePose:
    """The CARLA pose of a body standing on our ground at ``(x, y)`` heading ``yaw`` (rad), leaned by ``lean`` (rad,
    > 0 left) about its contact line as the simulator's bike leans, its origin ``ahead`` metres in front of
    ``(x, y)``."""
    body = extrinsics_from_mount(CameraMount(height=0.0, pitch=0.0, forward=ahead), x, y, yaw, lean)
    return camera_pose(body, anchor)


def mount_pose(mount: CameraMount, ahead: float) -> UePose:
    """A camera's transform relative to a body whose origin is ``ahead`` metres in front of the bike's reference
    point (``ground_pose``), for the simulator's ``mount``: what CARLA's ``attach_to`` takes."""
    origin = UePose()
    body = ground_pose(origin, 0.0, 0.0, 0.0, ahead=ahead).matrix()
    camera = camera_pose(extrinsics_from_mount(mount, 0.0, 0.0, 0.0), origin).matrix()
    return UePose.from_matrix(np.linalg.inv(body) @ camera)


def intrinsics(width: int, height: int, fov_deg: float) -> Intrinsics:
    """The pinhole of a CARLA camera from its blueprint attributes (``image_size_x``, ``image_size_y``, ``fov``,
    horizontal degrees): ``f = w / (2 tan(fov/2))``. The principal point is ``((w − 1)/2, (h − 1)/2)`` because our
    pixel ``(u, v)`` is a pixel's centre; CARLA's documented ``K`` puts it at ``(w/2, h/2)``, measuring from the
    image's corner, so its coordinates are ours + 0.5 and both name the same pixel."""
    return Intrinsics.from_fov(width, height, math.radians(fov_deg))


def _bgra(raw: bytes | np.ndarray, width: int, height: int) -> np.ndarray:
    return np.frombuffer(raw, dtype=np.uint8).reshape(height, width, 4)


def bgr_image(raw: bytes | np.ndarray, width: int, height: int) -> np.ndarray:
    """A CARLA camera's raw BGRA bytes as an ``(H, W, 3)`` uint8 BGR image (a copy: the buffer is CARLA's)."""
    return np.ascontiguousarray(_bgra(raw, width, height)[:, :, :3])


def decode_depth(raw: bytes | np.ndarray, width: int, height: int) -> np.ndarray:
    """A CARLA depth camera's raw BGRA bytes as ``(H, W)`` float32 z-depth in metres:
    ``1000 · (R + 256 G + 256² B) / (256³ − 1)``. Far-plane pixels (nothing hit) become 0, as in the simulator's
    frames, so they are sent as missing depth rather than as a wall 65.5 m away."""
    bgra = _bgra(raw, width, height).astype(np.float64)
    code = bgra[:, :, 2] + bgra[:, :, 1] * 256.0 + bgra[:, :, 0] * 65536.0
    metres = code * _DEPTH_SCALE
    metres[code >= 256**3 - 1] = 0.0
    return metres.astype(np.float32)
