"""Sampling the image-space risk map along world-frame rollouts, across the bike's width.

Waypoints lie on the ground (z = 0), so projecting them is one homography per camera. Each waypoint is sampled
at ``lateral_samples`` points spread across the body, perpendicular to its heading, and keeps the largest
risk: the paper's success criterion is that the *body* never touches a hazard, not its centre line.
A waypoint whose body reaches to or behind the camera's near plane, and points outside the image, sample zero:
nothing is known there.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from service.core.camera import NEAR_PLANE_M, ground_homography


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
    body_width: float,
    lateral_samples: int,
) -> torch.Tensor:
    """Per-waypoint risk, shaped like the waypoints: the largest bilinear sample across the body.

    ``risk_maps`` is ``(B, 1, H, W)``; ``homography`` ``(B, 3, 3)`` from ``grid_homography``; waypoints
    ``(B, S, R)`` (any trailing shape works: only the batch dimension is special).
    """
    if lateral_samples % 2 == 0:
        raise ValueError("lateral_samples must be odd, so that the centre line is one of them")
    batch, points = x.shape[0], x[0].numel()
    G = homography.view(batch, 3, 3, *([1] * (x.ndim - 1)))
    # Homogeneous grid coordinates (u, v, w) of the centre line, and their change per metre along the normal.
    sin_yaw, cos_yaw = torch.sin(yaw), torch.cos(yaw)
    along_normal = [torch.mul(G[:, row, 1], cos_yaw).addcmul_(G[:, row, 0], sin_yaw, value=-1.0) for row in range(3)]
    middle = lateral_samples // 2
    offsets = [body_width * ((i - middle) / max(2 * middle, 1)) for i in range(lateral_samples)]
    homogeneous = torch.empty((3, batch, lateral_samples, *x.shape[1:]), dtype=x.dtype, device=x.device)
    center = homogeneous[:, :, middle]
    for row in range(3):
        torch.addcmul(G[:, row, 2], G[:, row, 0], x, out=center[row]).addcmul_(G[:, row, 1], y)
        for index, offset in enumerate(offsets):
            if index != middle:
                torch.add(center[row], along_normal[row], alpha=offset, out=homogeneous[row, :, index])
    u, v, w = homogeneous
    # A waypoint whose body reaches to or behind the near plane samples nothing: its nearest edge is the centre
    # line's depth less half the body's width times the depth change along the normal.
    behind = torch.add(center[2], along_normal[2].abs(), alpha=-offsets[-1]) <= NEAR_PLANE_M
    w.clamp_min_(NEAR_PLANE_M)  # keeps the division finite for the waypoints zeroed below
    u.div_(w)
    v.div_(w)
    # grid_sample reads the (x, y) pairs through strides, so a coordinate-major view needs no interleaving copy.
    grid = homogeneous[:2].movedim(0, -1)  # (B, L, S, R, 2)
    if batch == 1:  # grid_sample parallelizes over its batch only: give it one lane per lateral offset
        lanes = risk_maps.expand(lateral_samples, -1, -1, -1), grid.view(lateral_samples, 1, points, 2)
    else:
        lanes = risk_maps, grid.view(batch, lateral_samples, points, 2)
    samples = F.grid_sample(*lanes, mode="bilinear", padding_mode="zeros", align_corners=True)
    return samples.view(w.shape).amax(dim=1).masked_fill_(behind, 0.0)
