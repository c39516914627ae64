"""Sampling the image-space risk map along world-frame rollouts, across the bike's width.

Waypoints lie on the ground (z = 0), so projecting them is one homography per camera. Each waypoint is sampled
at a grid of points over the body's footprint (along its length and across its width, oriented by its heading)
and keeps the largest risk: the paper's success criterion is that the *body* never touches a hazard, not its
reference point. Sampling the length too matters for small hazards: waypoints 0.1 s apart are 0.8 m apart at
30 km/h, and a pothole seen 20 m ahead covers a few pixel rows. Points at or behind the camera's near plane, and
points outside the image, sample zero: nothing is known there.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F

from service.core.camera import NEAR_PLANE_M, ground_homography
from service.core.ground_grid import Footprint


def grid_homography(K: torch.Tensor, T_cw: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """Ground plane → grid_sample coordinates (align_corners=True: −1 and 1 are the corner pixels' centres)."""
    to_grid = torch.tensor(
        [[2.0 / max(width - 1, 1), 0.0, -1.0], [0.0, 2.0 / max(height - 1, 1), -1.0], [0.0, 0.0, 1.0]],
        dtype=K.dtype,
        device=K.device,
    )
    return to_grid @ ground_homography(K, T_cw)


def sample_body_risk(
    risk_maps: torch.Tensor,
    homography: torch.Tensor,
    x: torch.Tensor,
    y: torch.Tensor,
    yaw: torch.Tensor,
    body: Sequence[BodyPoint],
) -> torch.Tensor:
    """Per-waypoint risk, shaped like the waypoints: the largest weighted bilinear sample over the body.

    ``risk_maps`` is ``(B, 1, H, W)``; ``homography`` ``(B, 3, 3)`` from ``grid_homography``; waypoints
    ``(B, S, R)`` (any trailing shape works: only the batch dimension is special); ``body`` the sample points in
    the body frame (``body_points``).
    """
    batch, points = x.shape[0], x[0].numel()
    G = homography.view(batch, 3, 3, *([1] * (x.ndim - 1)))
    # Homogeneous grid coordinates (u, v, w) of the reference point, and their change per metre along the
    # heading and along the normal to its left.
    sin_yaw, cos_yaw = torch.sin(yaw), torch.cos(yaw)
    along_heading = [torch.mul(G[:, row, 0], cos_yaw).addcmul_(G[:, row, 1], sin_yaw) for row in range(3)]
    along_normal = [torch.mul(G[:, row, 1], cos_yaw).addcmul_(G[:, row, 0], sin_yaw, value=-1.0) for row in range(3)]
    homogeneous = torch.empty((3, batch, len(body), *x.shape[1:]), dtype=x.dtype, device=x.device)
    for row in range(3):
        center = torch.addcmul(G[:, row, 2], G[:, row, 0], x).addcmul_(G[:, row, 1], y)
        for index, (along, across, _) in enumerate(body):
            out = homogeneous[row, :, index]
            torch.add(center, along_heading[row], alpha=along, out=out).add_(along_normal[row], alpha=across)
    u, v, w = homogeneous
    behind = w <= NEAR_PLANE_M  # a point at or behind the camera's near plane samples nothing
    w.clamp_min_(NEAR_PLANE_M)  # keeps the division finite for the points zeroed below
    u.div_(w)
    v.div_(w)
    # grid_sample reads the (x, y) pairs through strides, so a coordinate-major view needs no interleaving copy.
    grid = homogeneous[:2].movedim(0, -1)  # (B, P, S, R, 2)
    if batch == 1:  # grid_sample parallelizes over its batch only: give it one lane per body point
        lanes = risk_maps.expand(len(body), -1, -1, -1), grid.view(len(body), 1, points, 2)
    else:
        lanes = risk_maps, grid.view(batch, len(body), points, 2)
    samples = F.grid_sample(*lanes, mode="bilinear", padding_mode="zeros", align_corners=True).view(w.shape)
    if any(weight != 1.0 for _, _, weight in body):
        weights = torch.tensor([weight for _, _, weight in body], dtype=x.dtype, device=x.device)
        samples = samples * weights.view(1, len(body), *([1] * (x.ndim - 1)))
    return samples.masked_fill_(behind, 0.0).amax(dim=1)


BodyPoint = tuple[float, float, float]
"""``(along, across, weight)``: metres ahead of and left of the reference point, and how much its risk counts."""

MARGIN_WEIGHTS = (0.5, 0.25)
"""Risk weights at half the margin and at the full margin beyond the body's edges."""


def body_points(
    length: float, rear_overhang: float, width: float, longitudinal: int, lateral: int, margin: float = 0.0
) -> list[BodyPoint]:
    """A ``longitudinal`` × ``lateral`` grid over the body's footprint, its edges included (one sample on an
    axis: the reference point's line), weight 1. Rows of waypoints a step apart then leave no gap a hazard could
    slip through once the body's length is longer than a step.

    With a ``margin``, the middle of the body also samples beyond both edges, at half the margin and at the
    margin, with the ``MARGIN_WEIGHTS``: a soft band that makes passing a hazard closely cost something. Without
    it, every path that just misses is as good as one that misses by a metre, and a receding-horizon planner keeps
    putting the swerve off (a tiny steering rate held for 2 s clears a pothole 20 m ahead), until it is too late for the
    rider's reaction and the bike's roll-in."""
    if lateral % 2 == 0:
        raise ValueError("lateral samples must be odd, so that the centre line is one of them")
    if longitudinal > 1:
        alongs = [-rear_overhang + length * i / (longitudinal - 1) for i in range(longitudinal)]
    else:
        alongs = [0.0]
    middle = lateral // 2
    acrosses = [width * (i - middle) / max(2 * middle, 1) for i in range(lateral)]
    points = [(along, across, 1.0) for along in alongs for across in acrosses]
    if margin > 0:
        centre = length / 2 - rear_overhang
        for k, weight in enumerate(MARGIN_WEIGHTS):
            offset = width / 2 + margin * (k + 1) / len(MARGIN_WEIGHTS)
            points += [(centre, side * offset, weight) for side in (-1.0, 1.0)]
    return points


def body_footprint(length: float, rear_overhang: float, width: float, margin: float = 0.0) -> Footprint:
    """The continuous footprint that ``body_points`` samples: the body's rectangle, and the margin's weighted
    bands along its sides (``MARGIN_WEIGHTS``, at half the margin and the full margin)."""
    bands = tuple(
        (margin * (k + 1) / len(MARGIN_WEIGHTS), weight) for k, weight in enumerate(MARGIN_WEIGHTS) if margin > 0
    )
    return Footprint(rear_overhang, length - rear_overhang, width / 2, bands)
