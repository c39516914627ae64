"""Risk-map fusion: the paper's multi-factor hazard cost (§IV-B), pixel by pixel.

Inside hazard i's mask ``M_i``::

    C_i = α_vlm·c_vlm_i + α_area·σ(κ_a(|M_i|/(H·W) − η_a)) + α_conf·p_i + α_depth·min(1, d_i/d_ref)

clipped to ``[0, C_max]``; ``C_risk = max_i C_i``. Ours beyond the paper: the contextual term of a hazard that
depth confirms also reaches past its mask, ``α_vlm·c_vlm_i·(1 − r/r_halo)`` at ``r`` metres of road from it
(``FusionWeights.halo_m``), and a pixel known to lie off the road surface costs at least ``C_off``
(``FusionWeights.off_road``); elsewhere the cost is 0.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace

import cv2
import numpy as np
import torch

from service.core.errors import InputError, require_finite, require_finite_fields
from service.core.masks import Window, bounding_window


@dataclass(frozen=True)
class FusionWeights:
    """The coefficients of the hazard cost. The paper gives no values; these defaults are ours.

    The four factors each lie in [0, 1]. The contextual and depth factors get full weight because they carry
    what matters to a rider (what the hazard is, how deep it is); area and detector confidence get half, as
    they mostly say how sure and how big. ``C_max`` is their sum, so with the defaults nothing is clipped.
    """

    alpha_vlm: float = 1.0
    alpha_area: float = 0.5
    alpha_conf: float = 0.5
    alpha_depth: float = 1.0
    kappa_area: float = 500.0
    """Sigmoid slope. With η_a below: 0.1 % of the frame (a small pothole 15 m ahead) scores 0.12, 1 % 0.92."""
    eta_area: float = 0.005
    """Area ratio that scores 0.5: half a percent of a 640×360 frame is a ~1 m pothole about 8 m ahead."""
    depth_ref_m: float = 0.10
    """Depth that saturates the depth factor: a 10 cm hole can bend a rim or unseat a rider."""
    c_max: float = 3.0
    halo_m: float = 1.0
    """How far past a hazard's edge, on the road, its contextual term reaches, falling linearly to 0 there. What
    a reasoner judges about a hazard (broken edges, loose stones, the splash of a puddle) reaches beyond the
    outline a segmenter draws; the area, confidence and depth factors measure the outline itself, so they stay
    inside it, and the w/o-VLM ablation has no halo."""
    halo_min_depth_m: float = 0.02
    """Only a hazard that depth confirms, this far below the road plane, gets a halo. A metre of cost around an
    appearance-only finding would multiply its false alarms: gravel is falsely found at lane paint and the road's
    edge, and haloes there pushed the bike across the road in paper scenario 2."""

    off_road: float = 1.0
    """Cost of a pixel known to lie off the road surface (a shoulder, a verge): about what a small pothole scores
    close up with the defaults (paper scenario 1's: 1.0 without the contextual term, 1.6 with it, from 8 m), so
    that passing a hole on the shoulder stays possible when the road leaves no other way, but the planner keeps to
    the asphalt when it does. It is no contextual term, so the w/o-VLM ablation keeps it."""

    def __post_init__(self) -> None:
        require_finite_fields(self, "fusion")
        if self.depth_ref_m <= 0:
            raise InputError("fusion.depth_ref_m", "must be > 0")
        if self.c_max <= 0:
            raise InputError("fusion.c_max", "must be > 0")
        if self.halo_m < 0:
            raise InputError("fusion.halo_m", "must be >= 0")
        if self.off_road < 0:
            raise InputError("fusion.off_road", "must be >= 0")

    @property
    def off_road_cost(self) -> float:
        """What a pixel off the road costs at least, within ``[0, C_max]``."""
        return min(self.off_road, self.c_max)

    def without_vlm(self) -> FusionWeights:
        """The paper's "w/o VLM" ablation: the contextual term switched off."""
        return replace(self, alpha_vlm=0.0)

    def with_context(self, weight: float) -> FusionWeights:
        """The contextual term at ``weight`` in [0, 1] of its own (a reasoner's answer fading with age; 0 is the
        w/o-VLM ablation, 1 these weights)."""
        if not 0.0 <= weight <= 1.0:
            raise InputError("fusion.context_weight", "must be in [0, 1]")
        return replace(self, alpha_vlm=self.alpha_vlm * weight)


@dataclass(frozen=True)
class Hazard:
    """One segmented hazard: its mask and the per-hazard inputs of the cost."""

    label: str
    mask: torch.Tensor | np.ndarray
    """Boolean (H, W), aligned with the frame."""
    vlm_risk: float
    """Contextual risk from the reasoner, in [0, 1]."""
    confidence: float
    """Detection confidence of the segmenter, in [0, 1]."""
    depth_m: float | None = None
    """Depth below the fitted road plane in metres; None when unknown (no depth data, or the fit failed)."""
    ground_scale: tuple[float, float] | None = None
    """Pixels per metre of road at the hazard, across the view and along it; None when unknown (no metric depth),
    and then the contextual term stays inside the mask."""


@dataclass(frozen=True)
class HazardBreakdown:
    """Every factor of one hazard's cost, for people and for the API."""

    label: str
    vlm_score: float
    area_ratio: float
    area_score: float
    confidence_score: float
    depth_m: float | None
    depth_score: float
    total: float
    """``C_i`` after clipping to [0, C_max]."""
    pixels: int
    bbox: tuple[int, int, int, int] | None
    """``(u_min, v_min, u_max, v_max)`` inclusive, or None for an empty mask."""


@dataclass(frozen=True)
class RiskMap:
    cost: torch.Tensor
    """(H, W) float32 in [0, max_cost]."""
    max_cost: float
    hazards: list[HazardBreakdown]


def area_score(area_ratio: float, weights: FusionWeights) -> float:
    """The sigmoid area factor ``σ(κ_a(ratio − η_a))``, written to stay finite for any slope."""
    z = weights.kappa_area * (area_ratio - weights.eta_area)
    if z >= 0:
        return 1.0 / (1.0 + math.exp(-z))
    e = math.exp(z)
    return e / (1.0 + e)


def _unit_interval(field: str, value: float) -> float:
    number = require_finite(field, value)
    if not 0.0 <= number <= 1.0:
        raise InputError(field, f"must lie in [0, 1], got {number}")
    return number


@dataclass(frozen=True)
class _MaskStats:
    pixels: int
    window: Window | None

    @classmethod
    def of(cls, mask: torch.Tensor) -> _MaskStats:
        window = bounding_window(mask)
        return cls(0 if window is None else int(mask[window].sum()), window)

    @property
    def bbox(self) -> tuple[int, int, int, int] | None:
        """``(u_min, v_min, u_max, v_max)`` inclusive."""
        if self.window is None:
            return None
        rows, cols = self.window
        return cols.start, rows.start, cols.stop - 1, rows.stop - 1


def _score(index: int, hazard: Hazard, stats: _MaskStats, frame_pixels: int, weights: FusionWeights) -> HazardBreakdown:
    field = f"hazards[{index}]"
    vlm = _unit_interval(f"{field}.vlm_risk", hazard.vlm_risk)
    confidence = _unit_interval(f"{field}.confidence", hazard.confidence)
    depth_score = 0.0
    if hazard.depth_m is not None:
        depth = require_finite(f"{field}.depth_m", hazard.depth_m)
        if depth < 0:
            raise InputError(f"{field}.depth_m", "depth below the road plane cannot be negative")
        depth_score = min(1.0, depth / weights.depth_ref_m)
    ratio = stats.pixels / frame_pixels
    area = area_score(ratio, weights)
    raw = (
        weights.alpha_vlm * vlm
        + weights.alpha_area * area
        + weights.alpha_conf * confidence
        + weights.alpha_depth * depth_score
    )
    return HazardBreakdown(
        label=hazard.label,
        vlm_score=vlm,
        area_ratio=ratio,
        area_score=area,
        confidence_score=confidence,
        depth_m=hazard.depth_m,
        depth_score=depth_score,
        total=min(max(raw, 0.0), weights.c_max),
        pixels=stats.pixels,
        bbox=stats.bbox,
    )


def fuse_risk_map(
    hazards: Sequence[Hazard],
    height: int,
    width: int,
    weights: FusionWeights = FusionWeights(),
    device: torch.device | str = "cpu",
    off_road: torch.Tensor | np.ndarray | None = None,
) -> RiskMap:
    """Fuse hazards into the per-pixel risk map ``C_risk`` (H, W) and a per-hazard breakdown; ``off_road`` (H, W)
    marks the pixels known to lie off the road surface, None when that is not known."""
    if height <= 0 or width <= 0:
        raise InputError("image", f"image size must be positive, got {width}x{height}")
    masks = [
        _frame_mask(f"hazards[{index}].mask", hazard.mask, height, width, device)
        for index, hazard in enumerate(hazards)
    ]
    cost = torch.zeros((height, width), dtype=torch.float32, device=device)
    stats = [_MaskStats.of(mask) for mask in masks]
    breakdown = [_score(i, h, stat, height * width, weights) for i, (h, stat) in enumerate(zip(hazards, stats))]
    # Painting in ascending cost order leaves every pixel with the largest C_i of the masks covering it.
    for index in sorted(range(len(masks)), key=lambda i: breakdown[i].total):
        window = stats[index].window
        if window is not None:
            cost[window].masked_fill_(masks[index][window], breakdown[index].total)
    if off_road is not None:
        floor = weights.off_road_cost
        outside = _frame_mask("off_road", off_road, height, width, device)
        cost.masked_fill_(outside & (cost < floor), floor)
    if weights.halo_m > 0:
        for hazard, mask, scored in zip(hazards, masks, breakdown):
            contextual = min(weights.alpha_vlm * scored.vlm_score, weights.c_max)
            confirmed = hazard.depth_m is not None and hazard.depth_m >= weights.halo_min_depth_m
            if confirmed and hazard.ground_scale is not None and scored.bbox is not None and contextual > 0:
                _raise_halo(cost, mask, scored.bbox, hazard.ground_scale, weights.halo_m, contextual)
    return RiskMap(cost=cost, max_cost=weights.c_max, hazards=breakdown)


def _frame_mask(
    field: str, mask: torch.Tensor | np.ndarray, height: int, width: int, device: torch.device | str
) -> torch.Tensor:
    """``mask`` as a boolean tensor on ``device``, checked to be frame-sized."""
    tensor = torch.as_tensor(mask, device=device)
    if tuple(tensor.shape) != (height, width):
        raise InputError(field, f"shape {list(tensor.shape)} does not match the image {[height, width]}")
    return tensor if tensor.dtype == torch.bool else tensor != 0


_MAX_STRETCHED_ROWS = 4096
"""Bounds the distance transform's image for a hazard seen at a grazing angle far off."""


def _raise_halo(
    cost: torch.Tensor,
    mask: torch.Tensor,
    bbox: tuple[int, int, int, int],
    scale: tuple[float, float],
    reach_m: float,
    value: float,
) -> None:
    """Raise ``cost`` to ``value·(1 − r/reach_m)`` at ``r < reach_m`` metres of road from ``mask``.

    Distances are taken at the hazard's own scale (``(across, along)`` pixels per metre): the window is stretched
    so that a pixel spans as much road down as across, measured by a distance transform, and shrunk back (to
    within half a pixel of the frame: a far hazard's rows are tens of centimetres of road each)."""
    across, along = scale
    u0, v0, u1, v1 = bbox
    height, width = mask.shape
    pad_u, pad_v = math.ceil(reach_m * across), math.ceil(reach_m * along)
    rows = slice(max(v0 - pad_v, 0), min(v1 + pad_v + 1, height))
    cols = slice(max(u0 - pad_u, 0), min(u1 + pad_u + 1, width))
    inside = mask[rows, cols].to(torch.float32).cpu().numpy()
    size = (inside.shape[1], inside.shape[0])
    stretched_rows = min(max(1, round(inside.shape[0] * across / along)), _MAX_STRETCHED_ROWS)
    # INTER_AREA averages the rows that shrinking merges (any part of the mask stays > 0); growing, it repeats them.
    stretched = cv2.resize(inside, (size[0], stretched_rows), interpolation=cv2.INTER_AREA)
    metres = cv2.distanceTransform((stretched == 0).astype(np.uint8), cv2.DIST_L2, 3) / across
    metres = cv2.resize(metres, size, interpolation=cv2.INTER_LINEAR)
    halo = torch.from_numpy(np.clip(1.0 - metres / reach_m, 0.0, 1.0).astype(np.float32) * value).to(cost.device)
    window = cost[rows, cols]
    window.copy_(torch.maximum(window, halo))
