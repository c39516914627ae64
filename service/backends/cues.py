"""Classical computer-vision hazard cues, the one detector behind the heuristic reasoner and classical segmenter.

This is not a learned model and not a VLM: fixed rules on brightness, colour and texture. The camera is assumed
roughly level, so the road is taken to be the frame below ``ROAD_TOP`` (45 % of the height, just above a level
camera's horizon at mid-height); surface hazards are looked for only there, traffic cones anywhere.

The rules, on a Gaussian-blurred frame in Lab (lightness L and chroma, 0..255 scales) and HSV:

* road level: the median of L along each row of the road band, which hazards narrower than half the frame do
  not move;
* pothole: grey (chroma < 25) and at least 25 L levels darker than the road level;
* puddle: at least 25 levels brighter than the road level, grey or sky-blue (a reflection), and smooth (few
  texture pixels); bright smooth regions that are elongated and steeper than 30° are taken for lane paint;
* gravel: grey, near the road level, and dense texture: over 35 % of the pixels around have a Laplacian far
  above the road's own noise, not counting strong edges (a pothole's rim, the horizon) nor thin lines (lane paint
  far off, a crack), which have one too; a line's gradients share one direction, loose stones' do not;
* traffic cone: saturated orange or red (HSV hue ≤ 22 or ≥ 170 on OpenCV's 0..179 scale, S ≥ 130, V ≥ 110).

The brightness and colour rules run on the frame at ``_SURFACE_WIDTH`` (320 px) wide, a quarter of the pixels,
where they find what they found at 640 px (``aras perception``: the same IoU for potholes and gravel, a little
more for puddles; ``find_cues`` takes 4.3 ms a frame here against 6.75). Fine texture and cones need more pixels,
so they are analysed at ``_DETAIL_WIDTH`` (640 px), the scale the thresholds were set at: the texture measured
there is averaged down to the surface scale, and cones are found on the blurred surface frame brought back up
(smooth, so that costs them little: 0.35 IoU against 0.38 at full resolution, where at 320 px they fall to 0.32).
Frames are never enlarged, and the masks come back at the frame's size.

Candidate pixels are cleaned by a morphological opening and closing and split into connected regions; regions
under 0.05 % of the frame are noise. Surface regions touching the top of the road band continue above the
assumed horizon (sky, buildings, vehicles), so they are dropped. Known blind spots: shadows and dark vehicles
look like potholes, white paint across the lane and blue cars like puddles, red cars like cones.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import cv2
import numpy as np

from service.core.errors import InputError

ROAD_TOP = 0.45
"""Fraction of the frame height where the road region starts."""
KINDS = ("pothole", "puddle", "gravel", "traffic cone")

_CONTRAST = 25.0
"""L levels a pothole must lie below, and a puddle above, the road level."""
_FULL_CONTRAST = 80.0
"""Contrast that gives a pothole or puddle full strength."""
_MAX_GREY_CHROMA = 25.0
"""Lab chroma of grey road materials: asphalt, water, stone (a traffic cone is around 100)."""
_SKY_BLUE = -5.0
"""Lab b (centred) below which a bright region's colour can be a reflection of the sky."""
_GRAVEL_DENSITY = 0.35
_LINE_COHERENCE = 0.75
"""The structure tensor's coherence, ((λ1 − λ2) / (λ1 + λ2))², above which texture runs along a line: near 1
beside a painted line, well below it among scattered stones."""
_SMOOTH_DENSITY = 0.10
_PAINT_ASPECT = 3.0
_PAINT_MIN_ANGLE = math.radians(30.0)
_CONE_MIN_SATURATION = 130
_CONE_MIN_VALUE = 110
_MIN_AREA_RATIO = 0.0005
_SURFACE_WIDTH = 320
_DETAIL_WIDTH = 640
_FEW_REGIONS = 8
"""Up to this many regions, each one's area is counted on its own mask (which is made anyway) rather than by a
histogram of the labels, which costs as much as about ten masks."""


@dataclass(frozen=True)
class Cue:
    """One connected region that the rules name as a hazard."""

    kind: str
    """One of KINDS."""
    mask: np.ndarray
    """(H, W) bool, frame-sized."""
    strength: float
    """How clearly the region shows its kind, in [0, 1]: contrast, texture density or saturation."""
    centroid: tuple[float, float]
    """(u, v) in pixels."""
    area_ratio: float
    """Region pixels over frame pixels."""


@dataclass(frozen=True)
class _Scale:
    """Filter sizes that follow the frame size, so a downscaled frame gives the same cues."""

    blur_sigma: float
    kernel: np.ndarray
    texture_window: int
    min_area: int

    @classmethod
    def of(cls, height: int, width: int) -> _Scale:
        base = min(height, width)
        side = _odd(max(3, round(base / 72)))
        return cls(
            blur_sigma=max(1.0, base / 180),
            kernel=cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (side, side)),
            texture_window=_odd(max(5, round(base / 24))),
            min_area=max(9, math.ceil(_MIN_AREA_RATIO * height * width)),
        )


def _odd(value: int) -> int:
    return value if value % 2 else value + 1


def find_cues(frame: np.ndarray, cone_min_pixels: int | None = None, potholes: bool = True) -> list[Cue]:
    """Every hazard cue in an (H, W, 3) uint8 BGR frame, in KINDS order; deterministic and stateless.

    ``cone_min_pixels`` replaces the size floor for traffic cones (in pixels of the image analysed), for a
    caller that judges their size in metres instead: a cone 20 m ahead is a few dozen pixels. ``potholes=False``
    skips the pothole cues, for a caller that finds potholes another way (the other cues stay the same)."""
    if frame.ndim != 3 or frame.shape[2] != 3 or frame.dtype != np.uint8 or 0 in frame.shape:
        raise InputError("frame", f"must be a non-empty (H, W, 3) uint8 BGR image, got {frame.dtype} {frame.shape}")
    height, width = frame.shape[:2]
    detail = _at_most(frame, _DETAIL_WIDTH)
    surface = _at_most(detail, _SURFACE_WIDTH)
    detail_scale, scale = _Scale.of(*detail.shape[:2]), _Scale.of(*surface.shape[:2])
    blurred = cv2.GaussianBlur(surface, (0, 0), scale.blur_sigma)
    top = int(ROAD_TOP * surface.shape[0])
    texture = _band_texture(detail, detail_scale, (surface.shape[1], surface.shape[0] - top))
    findings = [
        (kind, np.pad(band, ((top, 0), (0, 0))), strength)
        for kind, band, strength in _surface_findings(blurred[top:], texture, scale, potholes)
    ]
    if blurred.shape != detail.shape:
        blurred = cv2.resize(blurred, (detail.shape[1], detail.shape[0]), interpolation=cv2.INTER_LINEAR)
    cone_scale = (
        detail_scale if cone_min_pixels is None else dataclasses.replace(detail_scale, min_area=cone_min_pixels)
    )
    findings += _cone_findings(cv2.cvtColor(blurred, cv2.COLOR_BGR2HSV), cone_scale)
    return [cue_of(kind, _resize_mask(mask, height, width), strength) for kind, mask, strength in findings]


def surface_scale(width: int) -> float:
    """The brightness and colour rules' pixels per frame pixel, for a frame ``width`` px wide (``_at_most``)."""
    return min(1.0, _SURFACE_WIDTH / width)


def _at_most(image: np.ndarray, width: int) -> np.ndarray:
    """``image`` shrunk (by area) to ``width`` px wide if it is wider."""
    height, own_width = image.shape[:2]
    if own_width <= width:
        return image
    return cv2.resize(image, (width, max(1, round(height * width / own_width))), interpolation=cv2.INTER_AREA)


def _band_texture(detail: np.ndarray, scale: _Scale, size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """``_texture_density`` of the road band of the frame at the detail scale, averaged down to ``size`` (width,
    height): the surface band's."""
    top = int(ROAD_TOP * detail.shape[0])
    fields = _texture_density(cv2.cvtColor(detail[top:], cv2.COLOR_BGR2Lab)[..., 0], scale.texture_window)
    if fields[0].shape[::-1] == size:
        return fields
    density, stony = (cv2.resize(field, size, interpolation=cv2.INTER_AREA) for field in fields)
    return density, stony


_Finding = tuple[str, np.ndarray, float]
"""Kind, region mask and strength, in the coordinates of the image analysed (the surface or the detail scale)."""


def _surface_findings(
    blurred: np.ndarray, texture: tuple[np.ndarray, np.ndarray], scale: _Scale, potholes: bool
) -> list[_Finding]:
    """Potholes (if asked), puddles and gravel in the road band: ``blurred`` is the blurred frame's rows below
    ROAD_TOP, ``texture`` their (density, stony) fields."""
    lab = cv2.cvtColor(blurred, cv2.COLOR_BGR2Lab)
    lightness = lab[..., 0]
    b = lab[..., 2].astype(np.int32) - 128
    grey = chroma_squared(lab) < _MAX_GREY_CHROMA**2
    contrast = lightness.astype(np.float32) - _road_level(lightness)
    density, stony = texture
    findings: list[_Finding] = []
    if potholes:
        findings += [
            ("pothole", region, _contrast_strength(contrast, region))
            for region in _regions((contrast < -_CONTRAST) & grey, scale, drop_top=True)
        ]
    bright = (contrast > _CONTRAST) & (grey | (b < _SKY_BLUE))
    findings += [
        ("puddle", region, _contrast_strength(contrast, region))
        for region in _regions(bright, scale, drop_top=True)
        if float(density[region].mean()) <= _SMOOTH_DENSITY and not _looks_like_paint(region)
    ]
    rough = (stony > _GRAVEL_DENSITY) & grey & (np.abs(contrast) < 2 * _CONTRAST)
    findings += [("gravel", region, float(stony[region].mean())) for region in _regions(rough, scale, drop_top=True)]
    return findings


def _cone_findings(hsv: np.ndarray, scale: _Scale) -> list[_Finding]:
    floor = (_CONE_MIN_SATURATION, _CONE_MIN_VALUE)  # and hue in 0..22 or 170..179 (OpenCV's 8-bit hue scale)
    orange = (cv2.inRange(hsv, (0, *floor), (22, 255, 255)) | cv2.inRange(hsv, (170, *floor), (179, 255, 255))) > 0
    return [
        ("traffic cone", region, float(hsv[..., 1][region].mean()) / 255.0)
        for region in _regions(orange, scale, drop_top=False)
    ]


def _road_level(lightness: np.ndarray) -> np.ndarray:
    """The road's lightness in each row: the row's median, which a hazard narrower than half the frame cannot move.

    Rows, not a 2-D window, so that perspective (haze and sheen rising towards the horizon) is followed and the
    sky above the horizon cannot leak into the level of the road below it.
    """
    ordered = np.sort(lightness, axis=1, kind="stable")  # a radix sort for 8-bit levels, faster than a partition
    width = lightness.shape[1]
    middle = (ordered[:, (width - 1) // 2].astype(np.float32) + ordered[:, width // 2]) / 2
    return middle[:, None]


def _texture_density(lightness: np.ndarray, window: int) -> tuple[np.ndarray, np.ndarray]:
    """Fraction of pixels in each window that are fine texture: all of it (what smooth water lacks), and the part
    not along a line (what gravel is made of).

    Texture is a Laplacian far above the road's typical (noise) response, away from strong edges: a pothole's
    rim or the horizon also has a high Laplacian, but along a line, and a coarse gradient that texture lacks. A
    thin line (paint far off) has no coarse gradient to speak of, but its fine gradients share one direction.
    """
    fine = cv2.GaussianBlur(lightness, (3, 3), 0)
    response = np.abs(cv2.Laplacian(fine, cv2.CV_16S))  # whole numbers: the 3x3 Laplacian of whole levels
    busy = response > max(4.0 * _median_count(response), 8.0)
    sigma = window / 2
    # Sobel's 3x3 kernel is 8x the derivative; a step of _CONTRAST levels peaks at _CONTRAST / (σ√(2π)).
    busy &= _coarse_gradient(lightness, sigma) <= 8.0 * _CONTRAST / (sigma * math.sqrt(2 * math.pi))
    stones = _off_lines(fine, busy, _odd(window // 2))
    # Counted as whole numbers (exact in float32) from the masks' bytes, then made fractions: no float masks.
    counts = (
        cv2.boxFilter(mask.view(np.uint8), cv2.CV_32F, (window, window), normalize=False) for mask in (busy, stones)
    )
    density, stony = (count * (1.0 / window**2) for count in counts)
    return density, stony


def _coarse_gradient(lightness: np.ndarray, sigma: float) -> np.ndarray:
    """Sobel's gradient magnitude of ``lightness`` blurred by ``sigma`` (in its pixels), computed at half size:
    blurred that much, the image holds little that a half-size grid loses, and the blur costs an eighth. On 168
    simulator frames of all seven scenarios every cue came out as at full size (a test checks 14 of them); in
    the 450 trials of ``aras eval`` 18 moved, by 1 cm of clearance at most. The gradient is then per full-size
    pixel: half the half-size one."""
    height, width = lightness.shape
    half = cv2.resize(lightness, (max(1, width // 2), max(1, height // 2)), interpolation=cv2.INTER_AREA)
    coarse = cv2.GaussianBlur(half.astype(np.float32), (0, 0), sigma / 2)
    gradient = cv2.magnitude(cv2.Sobel(coarse, cv2.CV_32F, 1, 0), cv2.Sobel(coarse, cv2.CV_32F, 0, 1))
    return cv2.resize(gradient, (width, height), interpolation=cv2.INTER_LINEAR) * 0.5


def _off_lines(image: np.ndarray, busy: np.ndarray, window: int) -> np.ndarray:
    """The ``busy`` pixels whose window's gradients do not share one direction: where the structure tensor's
    coherence is at most _LINE_COHERENCE, found by comparing (λ1 − λ2)² with c · (λ1 + λ2)² rather than dividing
    (flat windows, where both are 0, are not lines). The comparison is made at the busy pixels only, a few of all.

    The window means are a separable filter of 1/window taps, in float32 arithmetic: ``cv2.blur`` of a float
    image sums in double and took 1.24 ms here against 0.73, and on 252 simulator frames of all seven scenarios
    not one pixel's answer changed."""
    dx, dy = (cv2.Sobel(image, cv2.CV_32F, *order) for order in ((1, 0), (0, 1)))
    at = np.flatnonzero(busy)
    taps = np.full(window, 1.0 / window, np.float32)
    jxx, jyy, jxy = (
        cv2.sepFilter2D(product, -1, taps, taps).reshape(-1)[at] for product in (dx * dx, dy * dy, dx * dy)
    )
    trace = jxx + jyy
    spread = jxx - jyy
    stones = np.zeros_like(busy)
    stones.reshape(-1)[at] = spread * spread + 4.0 * jxy * jxy <= _LINE_COHERENCE * trace * trace
    return stones


def _median_count(values: np.ndarray) -> float:
    """The median of non-negative whole numbers below 2¹⁶, by counting them: np.median's answer, several times
    faster. OpenCV's histogram counts 16-bit values four times faster than np.bincount (exactly: a bin a value)."""
    bins = int(values.max()) + 1
    counts = cv2.calcHist([values.astype(np.uint16, copy=False)], [0], None, [bins], [0, bins])
    at_most = np.cumsum(counts.ravel(), dtype=np.float64)  # float32 counts are exact; their sums need not be
    middle = [int(np.searchsorted(at_most, rank, side="right")) for rank in ((values.size - 1) // 2, values.size // 2)]
    return sum(middle) / 2


def _regions(candidates: np.ndarray, scale: _Scale, drop_top: bool) -> list[np.ndarray]:
    """Connected regions of the cleaned candidate mask that are large enough (and, if asked, clear of row 0)."""
    cleaned = cv2.morphologyEx(candidates.astype(np.uint8), cv2.MORPH_OPEN, scale.kernel)
    cleaned = cv2.morphologyEx(cleaned, cv2.MORPH_CLOSE, scale.kernel)
    if cv2.countNonZero(cleaned) < scale.min_area:  # no region can be large enough
        return []
    count, labels = cv2.connectedComponents(cleaned, connectivity=8)
    topmost = set(np.unique(labels[0]).tolist()) if drop_top else set()
    kept = [index for index in range(1, count) if index not in topmost]
    if len(kept) > _FEW_REGIONS:
        # Areas counted from the labels at once: OpenCV's per-component statistics cost more than labelling.
        areas = np.bincount(labels.ravel(), minlength=count)
        return [labels == index for index in kept if areas[index] >= scale.min_area]
    regions = (labels == index for index in kept)
    return [region for region in regions if cv2.countNonZero(region.view(np.uint8)) >= scale.min_area]


def chroma_squared(lab: np.ndarray) -> np.ndarray:
    """The squared Lab chroma (a² + b², centred) of an 8-bit Lab image, in whole numbers: compared with a bound's
    square, it gives what the float chroma would, several times faster."""
    a, b = (lab[..., channel].astype(np.int32) - 128 for channel in (1, 2))
    return a * a + b * b


def _contrast_strength(contrast: np.ndarray, region: np.ndarray) -> float:
    return min(1.0, float(np.abs(contrast[region]).mean()) / _FULL_CONTRAST)


def _looks_like_paint(region: np.ndarray) -> bool:
    """Lane paint: elongated (axis ratio ≥ 3) along a line steeper than 30°, as lanes run towards the horizon.

    Puddles seen in perspective are flat and wide, so they pass.
    """
    moments = cv2.moments(region.astype(np.uint8), binaryImage=True)
    mean = (moments["mu20"] + moments["mu02"]) / 2
    spread = math.hypot((moments["mu20"] - moments["mu02"]) / 2, moments["mu11"])
    minor = mean - spread
    if minor > 0 and math.sqrt((mean + spread) / minor) < _PAINT_ASPECT:
        return False
    angle = 0.5 * math.atan2(2 * moments["mu11"], moments["mu20"] - moments["mu02"])  # major axis vs the u axis
    return abs(angle) > _PAINT_MIN_ANGLE


def _resize_mask(mask: np.ndarray, height: int, width: int) -> np.ndarray:
    if mask.shape == (height, width):
        return mask
    return cv2.resize(mask.view(np.uint8), (width, height), interpolation=cv2.INTER_NEAREST).astype(bool)


def cue_of(kind: str, mask: np.ndarray, strength: float) -> Cue:
    """A cue of a non-empty (H, W) bool region, its strength clipped to [0, 1]."""
    moments = cv2.moments(mask.view(np.uint8), binaryImage=True)
    return Cue(
        kind=kind,
        mask=mask,
        strength=float(np.clip(strength, 0.0, 1.0)),
        centroid=(moments["m10"] / moments["m00"], moments["m01"] / moments["m00"]),
        area_ratio=moments["m00"] / mask.size,
    )
