"""The bike's front camera: every pixel ray-cast against the world, vectorized in numpy.

Rays meet the ground plane z = 0, dip into pothole bowls (``World`` docstring: depth_m·(1 - r²), solved exactly
as a ray–paraboloid quadratic) and stop at cones and signs in front of the ground. The ground is coloured by road
coordinates (asphalt, lane paint, shoulder, grass) with a texture and tree shadows fixed in world coordinates, so
a world point looks the same from every pose. The depth image is metric z-depth along the optical axis: each
ray's camera-frame z component is 1, so the ray parameter is the depth. A water-filled pothole shows its water
surface (z = 0), which is what a camera sees, while ``Hazard.depth_at`` still reports the bowl below.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field

import cv2
import numpy as np
import torch

from clients.sim.world import VERTICAL_KINDS, Distractor, Hazard, Road, World, outline_scale
from service.core.camera import CameraMount, Extrinsics, Intrinsics, extrinsics_from_mount, project_points

FAR_M = 250.0
"""Rays meeting the ground further than this see the sky instead (the horizon haze)."""
TEXTURE_CELL_M = 0.05
"""Ground texture resolution; the texture tile repeats every ``TEXTURE_CELL_M · _TILE`` metres."""
PAINT_HALF_WIDTH_M = 0.06
_TILE = 1024
_DASH_M, _GAP_M = 3.0, 9.0
_GRAVEL_SCALE = 1.7
"""Gravel speckle is finer than the asphalt grain by this factor."""
_SKY_HORIZON = np.array([228.0, 214.0, 200.0], dtype=np.float32)
_SKY_ZENITH = np.array([205.0, 150.0, 95.0], dtype=np.float32)
_SKY_RISE = _SKY_ZENITH - _SKY_HORIZON
_PAINT = np.array([225.0, 228.0, 230.0], dtype=np.float32)
_SHOULDER = np.array([112.0, 128.0, 140.0], dtype=np.float32)
_GRASS = np.array([55.0, 112.0, 66.0], dtype=np.float32)
_VERGE = _SHOULDER + (_GRASS - _SHOULDER)
"""The grass colour as the shoulder-to-grass blend reaches it (float32 rounding included)."""
_CONE = np.array([30.0, 115.0, 250.0], dtype=np.float32)
_WHITE = np.array([235.0, 235.0, 235.0], dtype=np.float32)
_SIGN_PANEL = np.array([170.0, 85.0, 25.0], dtype=np.float32)
_POST = np.array([150.0, 150.0, 150.0], dtype=np.float32)
_ASPHALT_TINT = np.array([1.02, 1.01, 1.0], dtype=np.float32)
_GRAVEL_TINT = np.array([0.95, 1.0, 1.05], dtype=np.float32)
_RIM_BRIGHTNESS = 1.18
"""A pothole's broken edge is lighter than the asphalt around it."""
_NOISE_PAD = 64
"""Sensor noise is a random crop of a precomputed noise field this much larger than the frame."""
_POST_HALF_M = 0.04
_PANEL_HALF_THICKNESS_M = 0.02


@dataclass(frozen=True)
class CameraPose:
    """A camera's projection and its pose: what /plan is told of the frame its risk map was made from."""

    intrinsics: Intrinsics
    extrinsics: Extrinsics


@dataclass(frozen=True)
class Frame:
    image: np.ndarray
    """(H, W, 3) uint8 BGR."""
    depth: np.ndarray | None
    """(H, W) float32 metric z-depth along the optical axis; 0 where the ray meets nothing (sky), or where a
    depth sensor model (clients/sim/sensors.py) finds none; None where the bike has no depth sensor."""
    instances: np.ndarray
    """(H, W) int16: 0 for no hazard, i + 1 where the pixel sees ``world.hazards[i]``."""
    extrinsics: Extrinsics
    intrinsics: Intrinsics
    off_road: np.ndarray | None = None
    """(H, W) bool: the pixels that see the ground beyond the asphalt's edges (shoulder, verge); None where the
    world does not say."""
    marks: np.ndarray | None = None
    """(H, W) int16: 0, or j + 1 where the pixel sees ``world.distractors[j]`` and no hazard; None where the world
    does not say."""

    @property
    def camera(self) -> CameraPose:
        return CameraPose(self.intrinsics, self.extrinsics)


@dataclass(frozen=True)
class Appearance:
    """How a trial looks. The defaults are a neutral, noise-free look; ``sample`` draws plausible variations."""

    asphalt_tone: float = 120.0
    """Mean grey level of the asphalt (0..255)."""
    asphalt_wear: float = 0.5
    """Strength of the large, world-fixed light and dark patches of worn asphalt (0..1)."""
    sun_elevation: float = math.radians(45.0)
    sun_azimuth: float = math.radians(135.0)
    """World azimuth the sunlight comes from (counter-clockwise from +x); it shades cones and signs."""
    shadow_strength: float = 0.0
    """How much tree shadows darken the ground (0..1)."""
    shadow_cover: float = 0.0
    """Fraction of the ground in tree shadow."""
    noise_sigma: float = 0.0
    """Sensor noise, grey levels."""
    jpeg_quality: int = 90
    pothole_tone: float = 0.45
    """A pothole's brightness as a fraction of the asphalt around it."""
    puddle_sky_mix: float = 0.75
    """How much of a water surface's colour is reflected sky rather than the dark bed under it."""
    gravel_tone: float = 1.0
    """Gravel brightness relative to the asphalt."""
    texture_shift_m: tuple[float, float] = field(default=(0.0, 0.0))
    """Where in the world the texture and shadow pattern starts, so each trial gets its own."""

    @classmethod
    def sample(cls, rng: np.random.Generator) -> Appearance:
        return cls(
            asphalt_tone=float(rng.uniform(95.0, 140.0)),
            asphalt_wear=float(rng.uniform(0.2, 1.0)),
            sun_elevation=float(rng.uniform(math.radians(15.0), math.radians(70.0))),
            sun_azimuth=float(rng.uniform(-math.pi, math.pi)),
            shadow_strength=float(rng.uniform(0.15, 0.45)),
            shadow_cover=float(rng.uniform(0.0, 0.3)),
            noise_sigma=float(rng.uniform(1.0, 4.0)),
            jpeg_quality=int(rng.integers(60, 96)),
            pothole_tone=float(rng.uniform(0.35, 0.55)),
            puddle_sky_mix=float(rng.uniform(0.65, 0.9)),
            gravel_tone=float(rng.uniform(0.9, 1.15)),
            texture_shift_m=(float(rng.uniform(0.0, 50.0)), float(rng.uniform(0.0, 50.0))),
        )

    @property
    def light(self) -> float:
        """Overall brightness: ambient sky light plus direct sun that grows with its elevation."""
        return 0.6 + 0.4 * math.sin(self.sun_elevation)

    def sun_direction(self) -> np.ndarray:
        """Unit world vector towards the sun."""
        c = math.cos(self.sun_elevation)
        return np.array([c * math.cos(self.sun_azimuth), c * math.sin(self.sun_azimuth), math.sin(self.sun_elevation)])


@functools.cache
def _texture_tile() -> np.ndarray:
    """Periodic (TILE, TILE, 4) float32 texture: fine grain, wear patches, shadow field (the last two ranked to be
    uniform on [0, 1], so a threshold on them covers a known fraction of the ground) and an unused zero channel.
    Interleaved, because OpenCV vectorizes four-float pixels: one remap of them is about twice as fast as three
    one-channel remaps, strided planes and all."""
    rng = np.random.default_rng(20240611)
    grain = rng.random((_TILE, _TILE), dtype=np.float32)
    layers = [grain]
    for sigma_m in (0.8, 1.5):
        blurred = _periodic_blur(rng.random((_TILE, _TILE), dtype=np.float32), sigma_m / TEXTURE_CELL_M)
        ranks = np.empty(blurred.size, dtype=np.float32)
        ranks[np.argsort(blurred, axis=None)] = np.linspace(0.0, 1.0, blurred.size, dtype=np.float32)
        layers.append(ranks.reshape(blurred.shape))
    layers.append(np.zeros_like(grain))
    return cv2.merge(layers)


def _periodic_blur(image: np.ndarray, sigma: float) -> np.ndarray:
    pad = int(3 * sigma) + 1
    padded = np.pad(image, pad, mode="wrap")
    return cv2.GaussianBlur(padded, (0, 0), sigma)[pad:-pad, pad:-pad]


def _nearest_grain(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """The texture tile's grain at world points, unfiltered: the hard-edged speckle of loose stones."""
    rows = np.floor(y / TEXTURE_CELL_M).astype(np.int64) % _TILE
    cols = np.floor(x / TEXTURE_CELL_M).astype(np.int64) % _TILE
    return _texture_tile()[rows, cols, 0]


def _smoothstep(x: np.ndarray) -> np.ndarray:
    """Smoothstep of ``x``, computed in place."""
    np.clip(x, 0.0, 1.0, out=x)
    rise = np.multiply(x, 2.0)
    np.subtract(3.0, rise, out=rise)
    x *= x
    x *= rise
    return x


class Renderer:
    """Renders one camera. Camera rays are computed once here, each frame only rotates them; images are built
    as planar (3, H, W) float32 channels, which numpy processes several times faster than interleaved pixels.
    A frame is built in place where it can, and the ground only in the band of rows that sees it."""

    def __init__(self, intrinsics: Intrinsics, mount: CameraMount, size: tuple[int, int] | None = None) -> None:
        """``size`` is (width, height); by default the one whose centre is the principal point."""
        width, height = size or (round(2 * intrinsics.cx + 1), round(2 * intrinsics.cy + 1))
        self.intrinsics, self.mount, self.width, self.height = intrinsics, mount, width, height
        # A camera ray (x, y, 1) takes its x from the pixel's column and its y from its row.
        self._ray_x = (np.arange(width, dtype=np.float32) - intrinsics.cx) / intrinsics.fx
        self._ray_y = (np.arange(height, dtype=np.float32) - intrinsics.cy) / intrinsics.fy
        self._ray_norm = np.sqrt(1.0 + self._ray_x**2 + self._ray_y[:, None] ** 2)
        self._detail_scale = TEXTURE_CELL_M * intrinsics.fy * mount.height
        self._k = intrinsics.tensor(dtype=torch.float64)
        self._tile = _texture_tile()
        self._noise = np.random.default_rng(7).standard_normal((3, height + _NOISE_PAD, width + _NOISE_PAD), np.float32)
        self._scaled_noise = (1.0, self._noise)  # (sigma, the noise field times it): a trial keeps its sigma

    def render(
        self,
        world: World,
        appearance: Appearance,
        x: float,
        y: float,
        yaw: float,
        lean: float = 0.0,
        rng: np.random.Generator | None = None,
        jpeg: bool = False,
    ) -> Frame:
        """The frame from a bike at ``(x, y, yaw)`` leaned by ``lean``; sensor noise is drawn from ``rng`` (none
        without one), and ``jpeg`` round-trips the image through the appearance's JPEG quality."""
        extrinsics = self.camera(x, y, yaw, lean).extrinsics
        center = extrinsics.camera_center.astype(np.float32)
        rays = self._world_rays(extrinsics.rotation.astype(np.float32))
        depth = _ground_depth(center, rays[2])
        # The ground is textured only from the first row that sees it: the rows above are all sky.
        seen = np.flatnonzero((depth > 0).any(axis=1))
        top = int(seen[0]) if seen.size else self.height
        band_rays, band_depth = rays[:, top:], depth[top:]
        colour = np.empty((3, self.height, self.width), dtype=np.float32)
        band_colour = colour[:, top:]
        gx, gy, band_off_road, light = self._ground(world.road, appearance, center, band_rays, band_depth, band_colour)
        instances = np.zeros(depth.shape, dtype=np.int16)
        marks = np.zeros(depth.shape, dtype=np.int16)
        mark_windows = self._windows(world.distractors, extrinsics) if world.distractors else []
        in_view = [
            (index + 1, mark, self._band_window(window, top))
            for index, (mark, window) in enumerate(zip(world.distractors, mark_windows))
            if window is not None
        ]
        for number, mark, window in in_view:
            if mark.kind != "shadow":
                _paint_mark(mark, gx, gy, band_depth, window, band_colour, marks[top:], number)
        windows = self._windows(world.hazards, extrinsics) if world.hazards else []
        for index, (hazard, window) in enumerate(zip(world.hazards, windows)):
            if window is not None and hazard.kind not in VERTICAL_KINDS:
                band_window = self._band_window(window, top)
                _SurfaceWindow(hazard, appearance, center, band_rays, gx, gy, band_depth, band_window).paint(
                    band_colour, instances[top:], index + 1
                )
        for number, mark, window in in_view:  # hard shadows fall across the hazards too
            if mark.kind == "shadow":
                _paint_mark(mark, gx, gy, band_depth, window, light, marks[top:], number)
        band_colour *= light
        self._paint_sky(colour, rays[2], depth, top)
        for index, (hazard, window) in enumerate(zip(world.hazards, windows)):
            if window is not None and hazard.kind in VERTICAL_KINDS:
                _paint_vertical(hazard, appearance, center, rays, depth, window, colour, instances, index + 1)
        if rng is not None and appearance.noise_sigma > 0:
            row, col = rng.integers(0, _NOISE_PAD, 2)
            colour += self._noise_field(appearance.noise_sigma)[:, row : row + self.height, col : col + self.width]
        image = _to_image(colour)
        if jpeg:
            _, encoded = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, appearance.jpeg_quality])
            image = cv2.imdecode(encoded, cv2.IMREAD_COLOR)
        off_road = np.zeros(depth.shape, dtype=bool)
        off_road[top:] = band_off_road & (band_depth > 0)  # with the depth cones and signs have set
        marks[instances > 0] = 0  # a hazard over a mark, or a cone in front of it, is the hazard
        return Frame(image, depth, instances, extrinsics, self.intrinsics, off_road, marks)

    def camera(self, x: float, y: float, yaw: float, lean: float = 0.0) -> CameraPose:
        """The camera of a bike at ``(x, y, yaw)`` leaned by ``lean``, without drawing its frame."""
        return CameraPose(self.intrinsics, extrinsics_from_mount(self.mount, x, y, yaw, lean))

    def _world_rays(self, rotation: np.ndarray) -> np.ndarray:
        """(3, H, W) world directions of the camera rays (x, y, 1): R^T applied to each. Their x and y terms vary
        along one image axis only, so they are multiplied per column and per row before broadcasting. The row
        term is copied out first: numpy adds a broadcast row to a plane far faster than a broadcast column."""
        rays = np.empty((3, self.height, self.width), dtype=np.float32)
        for j, ray in enumerate(rays):
            np.copyto(ray, (self._ray_y * rotation[1, j])[:, None])
            ray += self._ray_x * rotation[0, j]
            ray += rotation[2, j]
        return rays

    def _ground(
        self,
        road: Road,
        appearance: Appearance,
        center: np.ndarray,
        rays: np.ndarray,
        depth: np.ndarray,
        out: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Write the unlit colour of the ground that ``rays`` from ``center`` meet at ``depth`` into ``out``;
        return the world points (x, y), where they lie off the road, and the light on them."""
        gx, gy = (np.multiply(depth, rays[axis]) for axis in range(2))
        gx += center[0]
        gy += center[1]
        grain, wear, shadow = self._texture(appearance, gx, gy)
        off_road = self._ground_colour(road, appearance, gx, gy, depth, grain, wear, out)
        return gx, gy, off_road, _light(appearance, shadow)

    def _band_window(self, window: tuple[slice, slice], top: int) -> tuple[slice, slice]:
        """``window`` in the rows from ``top`` down: a surface hazard is not seen above them, where all is sky."""
        rows = range(self.height)[window[0]]
        return slice(max(rows.start - top, 0), max(rows.stop - top, 0)), window[1]

    def _ground_colour(
        self,
        road: Road,
        appearance: Appearance,
        gx: np.ndarray,
        gy: np.ndarray,
        depth: np.ndarray,
        grain: np.ndarray,
        wear: np.ndarray,
        out: np.ndarray,
    ) -> np.ndarray:
        """Write the unlit (3, H, W) colour of the flat ground (textured asphalt, lane paint, shoulders and grass)
        into ``out``; return where it lies beyond the asphalt's edges."""
        grey = self._asphalt_grey(appearance, depth, grain, wear)
        offset = road.offset(gx, gy)
        beyond = road.past_edge_m(offset)
        on_verge, off_road = beyond >= road.shoulder_m, beyond > 0
        roughness = np.multiply(grain, 0.3)
        roughness += 0.85
        painted, paint = _paint_cover(road, gx, gy, offset - road.right_edge_m, depth, self.intrinsics.fx)
        for ground, tint, shoulder, verge, paint_colour in zip(out, _ASPHALT_TINT, _SHOULDER, _VERGE, _PAINT):
            np.multiply(grey, tint, out=ground)
            edge = np.multiply(roughness, shoulder)
            np.multiply(roughness, verge, out=edge, where=on_verge)
            edge -= ground
            edge *= off_road
            ground += edge
            pixels = ground.reshape(-1)
            under = pixels[painted]
            pixels[painted] = under + (paint_colour - under) * paint
        return off_road

    def _asphalt_grey(
        self, appearance: Appearance, depth: np.ndarray, grain: np.ndarray, wear: np.ndarray
    ) -> np.ndarray:
        """The asphalt's grey level: its tone, worn patches and grain. The grain fades once a pixel covers more
        than a texture cell, so distant asphalt does not sparkle."""
        detail = np.multiply(depth, depth)
        detail += 1e-6
        np.divide(self._detail_scale, detail, out=detail)
        np.minimum(detail, 1.0, out=detail)
        detail *= 0.14
        detail *= grain - 0.5
        grey = np.multiply(wear, 2.0)
        grey -= 1.0
        grey *= 0.12 * appearance.asphalt_wear
        grey += 1.0
        grey += detail
        grey *= appearance.asphalt_tone
        return grey

    def _texture(self, appearance: Appearance, gx: np.ndarray, gy: np.ndarray) -> tuple[np.ndarray, ...]:
        """Grain, wear and shadow fields sampled (bilinear, wrapping) at world points."""
        if gx.size == 0:  # no ground in view (a camera pitched up): OpenCV's remap refuses an empty map
            return (np.empty_like(gx),) * 3
        maps = []
        for coordinate, shift in zip((gx, gy), appearance.texture_shift_m):
            cells = np.add(coordinate, shift)
            cells /= TEXTURE_CELL_M
            maps.append(_wrap(cells, _TILE))
        fields = cv2.remap(self._tile, *maps, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
        return fields[..., 0], fields[..., 1], fields[..., 2]

    def _paint_sky(self, colour: np.ndarray, up: np.ndarray, depth: np.ndarray, top: int) -> None:
        """Put sky, brightening from the horizon up, where rays see no ground: in all rows above ``top`` (which
        ``colour`` holds nothing for) and where ``depth`` is 0 below it. ``up``: the rays' world z components."""
        # From row `level` on, every ray points below the horizon, where the sky is the horizon's colour.
        rising = np.flatnonzero((up > 0).any(axis=1))
        level = max(int(rising[-1]) + 1 if rising.size else 0, top)
        elevation = np.divide(up[:level], self._ray_norm[:level])
        np.clip(elevation, 0.0, 1.0, out=elevation)
        np.sqrt(elevation, out=elevation)
        ground = depth[top:] > 0
        for plane, horizon, rise in zip(colour, _SKY_HORIZON, _SKY_RISE):
            sky = np.multiply(elevation, rise)
            sky += horizon
            plane[:top] = sky[:top]
            _blend_sky(plane[top:level], sky[top:], ground[: level - top])
            _blend_sky(plane[level:], horizon, ground[level - top :])

    def _noise_field(self, sigma: float) -> np.ndarray:
        """The noise field scaled to ``sigma``, kept between frames."""
        if self._scaled_noise[0] != sigma:
            self._scaled_noise = (sigma, sigma * self._noise)
        return self._scaled_noise[1]

    def _windows(
        self, hazards: tuple[Hazard, ...] | tuple[Distractor, ...], extrinsics: Extrinsics
    ) -> list[tuple[slice, slice] | None]:
        """Per hazard (or distractor), the pixel rectangle that can see it: its bounding box projected, the whole
        frame when part of the box is behind the camera, or None when all of it is (the hazards the bike has passed)."""
        corners = [
            [hazard.x + dx, hazard.y + dy, z]
            for hazard in hazards
            for reach in (1.3 * hazard.reach_m,)
            for dx in (-reach, reach)
            for dy in (-reach, reach)
            for z in (-hazard.depth_m, hazard.height_m)
        ]
        t_cw = extrinsics.tensor(dtype=torch.float64)
        projection = project_points(torch.tensor(corners, dtype=torch.float64).reshape(-1, 8, 3), self._k, t_cw)
        windows: list[tuple[slice, slice] | None] = []
        for uv, valid in zip(projection.uv.numpy(), projection.valid.numpy()):
            if not valid.any():
                windows.append(None)
                continue
            if not valid.all():
                windows.append((slice(None), slice(None)))
                continue
            u0, v0 = np.clip(np.floor(uv.min(axis=0)).astype(int) - 1, 0, [self.width, self.height])
            u1, v1 = np.clip(np.ceil(uv.max(axis=0)).astype(int) + 2, 0, [self.width, self.height])
            windows.append((slice(v0, v1), slice(u0, u1)))
        return windows


def _wrap(values: np.ndarray, period: float) -> np.ndarray:
    """``values`` modulo ``period``, as float32 (np.mod is several times slower on float32 frames)."""
    turns = values / period
    np.floor(turns, out=turns)
    turns *= period
    np.subtract(values, turns, out=turns)
    return turns.astype(np.float32, copy=False)


def _ground_depth(center: np.ndarray, up: np.ndarray) -> np.ndarray:
    """Ray parameters where rays from ``center`` with world z components ``up`` meet the ground z = 0, which are
    their z-depths; 0 where a ray sees no ground (at or above the horizon, or beyond FAR_M)."""
    depth = np.minimum(up, -1e-6)
    np.divide(-center[2], depth, out=depth)
    depth *= (up < -1e-6) & (depth <= FAR_M)
    return depth


def _light(appearance: Appearance, shadow: np.ndarray) -> np.ndarray:
    """Brightness of the ground: the sun's light, dimmed with soft edges where the world-fixed ``shadow`` field
    falls below the appearance's shadow cover."""
    inside = np.subtract(appearance.shadow_cover, shadow)
    inside /= 0.03
    inside += 0.5
    light = _smoothstep(inside)  # in place: ``inside`` becomes the light
    light *= appearance.shadow_strength
    np.subtract(1.0, light, out=light)
    light *= appearance.light
    return light


def _paint_cover(
    road: Road, x: np.ndarray, y: np.ndarray, from_right: np.ndarray, depth: np.ndarray, fx: float
) -> tuple[np.ndarray, np.ndarray]:
    """How much of the pixels seeing world points (x, y) is lane paint: solid edge lines just inside the road's
    edges and dashed lines between lanes, antialiased by the pixel's lateral footprint depth / fx. Paint covers
    few pixels, so this is the flat indices of those it can reach and its (float64) cover of them."""
    width, lane = road.width_m, road.lane_width_m
    edge_inset = 0.1 + PAINT_HALF_WIDTH_M
    to_edge = np.abs(from_right - edge_inset)
    np.minimum(to_edge, np.abs(from_right - (width - edge_inset)), out=to_edge)
    lane_phase = _wrap(from_right, lane)
    to_divider = np.minimum(lane_phase, lane - lane_phase, out=lane_phase)
    reach = np.divide(depth, fx)
    reach += PAINT_HALF_WIDTH_M + 1e-4  # beyond this the cover is 0, with a margin for rounding
    near = np.flatnonzero(np.minimum(to_edge, to_divider) < reach)
    # Only the pixels near a line need to know whether a divider's dash is there, from their arc length.
    to_edge, to_divider, from_right, x, y, depth = (
        values.reshape(-1)[near] for values in (to_edge, to_divider, from_right, x, y, depth)
    )
    s = road.arc_length(x, y)
    dashed = (from_right > lane / 2) & (from_right < width - lane / 2) & (_wrap(s, _DASH_M + _GAP_M) < _DASH_M)
    distance = np.where(dashed, np.minimum(to_edge, to_divider), to_edge)
    cover = (PAINT_HALF_WIDTH_M - distance.astype(np.float64)) / (depth / fx + 1e-4) + 0.5
    return near, np.clip(cover, 0.0, 1.0, out=cover)


def _blend_sky(colour: np.ndarray, sky: np.ndarray | np.float32, ground: np.ndarray) -> None:
    """``colour`` where ``ground``, else ``sky``: computed as sky + (colour - sky) · ground, as it always was."""
    colour -= sky
    colour *= ground
    colour += sky


def _to_image(colour: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 of planar float colour, clipped and truncated like ``astype`` (cv2's conversions round)."""
    np.clip(colour, 0.0, 255.0, out=colour)
    return cv2.merge(list(colour.astype(np.uint8)))


@dataclass
class _SurfaceWindow:
    """A pothole, puddle or gravel patch within the pixel window that can see it."""

    hazard: Hazard
    appearance: Appearance
    center: np.ndarray
    rays: np.ndarray
    gx: np.ndarray
    gy: np.ndarray
    depth: np.ndarray
    window: tuple[slice, slice]

    def paint(self, colour: np.ndarray, instances: np.ndarray, instance: int) -> None:
        """Draw the hazard into ``colour`` (unlit), ``self.depth`` and ``instances``, inside the window."""
        hazard, appearance, window = self.hazard, self.appearance, self.window
        depth = self.depth[window]
        radius2 = hazard.radius2(self.gx[window], self.gy[window])
        inside = (depth > 0) & (radius2 < 1.0)
        patch = colour[(slice(None), *window)]
        local_tone = patch.mean(axis=0)
        if hazard.kind == "pothole":
            patch *= np.where((depth > 0) & (radius2 >= 1.0) & (radius2 < 1.0 + hazard.rim), _RIM_BRIGHTNESS, 1.0)
        if hazard.kind == "pothole" and not hazard.water_filled and hazard.depth_m > 0:
            bottom = self._bowl_hit(inside)
            depth[inside] = bottom
            dip = -(self.center[2] + bottom * self.rays[2][window][inside]) / hazard.depth_m
            surface = np.broadcast_to(local_tone[inside] * appearance.pothole_tone * (1.0 - 0.3 * dip), (3, len(dip)))
        elif hazard.kind == "gravel":
            speckle = _nearest_grain(self.gx[window][inside] * _GRAVEL_SCALE, self.gy[window][inside] * _GRAVEL_SCALE)
            stones = local_tone[inside] * appearance.gravel_tone * (0.7 + 0.6 * speckle)
            surface = stones * _GRAVEL_TINT[:, None]
        else:  # a puddle, or a pothole under water: a smooth surface reflecting the sky over a dark bed
            mix = appearance.puddle_sky_mix
            surface = mix * _SKY_HORIZON[:, None] / appearance.light + (1.0 - mix) * 0.5 * local_tone[inside]
        patch[:, inside] = surface
        instances[window][inside] = instance

    def _bowl_hit(self, inside: np.ndarray) -> np.ndarray:
        """Ray parameters where rays entering the bowl meet its surface z = -D·(1 - q(x, y)), q the elliptic
        radius²: along the ray q is quadratic and z linear, so the hit is the larger root of a quadratic. An
        irregular outline scales the ellipse by its angle's factor, which changes little along one ray inside the
        bowl: the quadratic is solved with the factor at the ground point, then twice more at the hit found."""
        hazard = self.hazard
        rx, ry, rz = (self.rays[axis][self.window][inside].astype(np.float64) for axis in range(3))
        c, s = math.cos(hazard.yaw), math.sin(hazard.yaw)
        ox, oy = float(self.center[0]) - hazard.x, float(self.center[1]) - hazard.y
        origin_u, origin_v = c * ox + s * oy, -s * ox + c * oy
        ray_u, ray_v = c * rx + s * ry, -s * rx + c * ry
        hit = self.depth[self.window][inside].astype(np.float64)  # the ground point, where the ray enters
        for _ in range(3 if hazard.outline else 1):
            u, v = origin_u + hit * ray_u, origin_v + hit * ray_v
            scale = outline_scale(hazard.outline, np.arctan2(v / hazard.semi_y, u / hazard.semi_x))
            semi_x, semi_y = hazard.semi_x * scale, hazard.semi_y * scale
            u0, v0, du, dv = origin_u / semi_x, origin_v / semi_y, ray_u / semi_x, ray_v / semi_y
            bowl = hazard.depth_m
            a = bowl * (du * du + dv * dv)
            b = bowl * 2.0 * (u0 * du + v0 * dv) - rz
            constant = -(float(self.center[2]) + bowl * (1.0 - u0 * u0 - v0 * v0))
            root = np.sqrt(np.maximum(b * b - 4.0 * a * constant, 0.0))
            hit = (-b + root) / (2.0 * a)
        return hit.astype(np.float32)


_MARK_TONE = {"manhole": 0.55, "patch": 0.8, "tar-seam": 0.4, "oil-stain": 0.62, "tyre-marks": 0.68}
"""A dark mark's brightness as a fraction of the asphalt under it."""
_OIL_TINT = np.array([1.08, 0.95, 1.0], dtype=np.float32)
_SHADOW_LIGHT = 0.5
"""What a hard shadow leaves of the light."""


def _mark_shape(mark: Distractor, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Where local points ``(u, v)`` lie on the mark: ellipses (manhole, oil stain), rectangles (patch, tar seam,
    shadow), an arrow pointing along +u, three blocky letters along u, or two parallel tyre tracks."""
    a, b = mark.semi_x, mark.semi_y
    box = (np.abs(u) <= a) & (np.abs(v) <= b)
    if mark.kind in ("manhole", "oil-stain"):
        return (u / a) ** 2 + (v / b) ** 2 <= 1.0
    if mark.kind == "arrow":
        shaft = (u <= 0.3 * a) & (np.abs(v) <= 0.25 * b)
        head = (u > 0.3 * a) & (np.abs(v) <= b * (a - u) / (0.7 * a))
        return box & (shaft | head)
    if mark.kind == "text":
        cell = 2 * a / 3  # three letters, each a box with a middle bar (like a blocky "B")
        along = np.mod(u + a, cell)
        stroke = 0.15 * min(cell, 2 * b)
        edge = (along < stroke) | (along > 0.8 * cell - stroke) & (along < 0.8 * cell)
        bars = (np.abs(v) > b - stroke) | (np.abs(v) < stroke / 2)
        return box & (along < 0.8 * cell) & (edge | bars)
    if mark.kind == "tyre-marks":
        return box & (np.abs(np.abs(v) - 0.65 * b) <= 0.2 * b)
    return box


def _paint_mark(
    mark: Distractor,
    gx: np.ndarray,
    gy: np.ndarray,
    depth: np.ndarray,
    window: tuple[slice, slice],
    out: np.ndarray,
    marks: np.ndarray,
    index: int,
) -> None:
    """Draw a distractor inside the window: a hard shadow dims ``out``, the light; any other mark recolours
    ``out``, the unlit (3, H, W) colour (paint white, the others a darker tone of the asphalt)."""
    u, v = mark.local(gx[window], gy[window])
    on = _mark_shape(mark, u, v) & (depth[window] > 0)
    if mark.kind == "shadow":
        out[window][on] *= _SHADOW_LIGHT
    else:
        patch = out[(slice(None), *window)]
        if mark.kind in ("arrow", "text"):
            patch[:, on] = _PAINT[:, None] * 0.95
        elif mark.kind == "oil-stain":
            patch[:, on] *= _MARK_TONE["oil-stain"] * _OIL_TINT[:, None]
        else:
            patch[:, on] *= _MARK_TONE[mark.kind]
    marks[window][on] = index


def _paint_vertical(
    hazard: Hazard,
    appearance: Appearance,
    center: np.ndarray,
    rays: np.ndarray,
    depth: np.ndarray,
    window: tuple[slice, slice],
    colour: np.ndarray,
    instances: np.ndarray,
    instance: int,
) -> None:
    """Draw a cone or sign where it is nearer than what the rays already see (lit by the sun, not shadowed)."""
    rx, ry, rz = (rays[axis][window].astype(np.float64) for axis in range(3))
    c, s = math.cos(hazard.yaw), math.sin(hazard.yaw)
    ox, oy = float(center[0]) - hazard.x, float(center[1]) - hazard.y
    origin = np.array([c * ox + s * oy, -s * ox + c * oy, float(center[2])])
    local_rays = np.stack((c * rx + s * ry, -s * rx + c * ry, rz), axis=-1)
    hit_t, normal, albedo = (_cone_hit if hazard.kind == "cone" else _sign_hit)(hazard, origin, local_rays)
    seen = depth[window]
    nearer = np.isfinite(hit_t) & ((seen == 0) | (hit_t < seen))
    world_normal = np.stack(
        (c * normal[..., 0] - s * normal[..., 1], s * normal[..., 0] + c * normal[..., 1], normal[..., 2]), axis=-1
    )
    shade = appearance.light * (0.65 + 0.35 * np.clip(world_normal @ appearance.sun_direction(), 0.0, 1.0))
    colour[:, *window][:, nearer] = (albedo[nearer] * shade[nearer][:, None]).T
    seen[nearer] = hit_t[nearer]
    instances[window][nearer] = instance


def _cone_hit(hazard: Hazard, origin: np.ndarray, rays: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """First hit of rays on a cone of base radius semi_x and apex height height_m standing at the origin:
    horizontal distance = k·(height - z), k = radius / height, squared into a quadratic in the ray parameter."""
    height, k = hazard.height_m, hazard.semi_x / hazard.height_m
    dx, dy, dz = rays[..., 0], rays[..., 1], rays[..., 2]
    ox, oy, oz = origin[0], origin[1], height - origin[2]
    a = dx * dx + dy * dy - k * k * dz * dz
    b = 2.0 * (ox * dx + oy * dy + k * k * oz * dz)
    constant = ox * ox + oy * oy - k * k * oz * oz
    disc = b * b - 4.0 * a * constant
    root = np.sqrt(np.maximum(disc, 0.0))
    with np.errstate(divide="ignore", invalid="ignore"):
        candidates = np.stack(((-b - root) / (2.0 * a), (-b + root) / (2.0 * a)))
    z = origin[2] + candidates * dz
    valid = (disc >= 0) & (candidates > 0) & (z >= 0.0) & (z <= height)
    hit_t = np.where(valid, candidates, np.inf).min(axis=0)
    along = np.where(np.isfinite(hit_t), hit_t, 0.0)
    hx, hy, hz = origin[0] + along * dx, origin[1] + along * dy, origin[2] + along * dz
    radial = np.sqrt(hx * hx + hy * hy) + 1e-9
    normal = np.stack((hx / radial, hy / radial, np.full_like(hx, k)), axis=-1) / math.sqrt(1.0 + k * k)
    band = (hz > 0.4 * height) & (hz < 0.6 * height)
    return hit_t, normal, np.where(band[..., None], _WHITE, _CONE)


def _sign_hit(hazard: Hazard, origin: np.ndarray, rays: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """First hit of rays on a sign: a post up to height_m carrying a square panel of side 2·semi_y at its top,
    facing along the hazard's x."""
    top, half = hazard.height_m, hazard.semi_y
    post_t, post_normal = _box_hit(origin, rays, (-_POST_HALF_M, -_POST_HALF_M, 0.0), (_POST_HALF_M, _POST_HALF_M, top))
    panel_low = (-_PANEL_HALF_THICKNESS_M - _POST_HALF_M, -half, max(top - 2 * half, 0.0))
    panel_t, panel_normal = _box_hit(origin, rays, panel_low, (-_POST_HALF_M, half, top))
    on_panel = panel_t <= post_t
    hit_t = np.minimum(panel_t, post_t)
    along = np.where(np.isfinite(hit_t), hit_t, 0.0)
    hy, hz = origin[1] + along * rays[..., 1], origin[2] + along * rays[..., 2]
    border = (np.abs(hy) > 0.85 * half) | (np.abs(hz - (top - half)) > 0.85 * half)
    panel_colour = np.where(border[..., None], _WHITE, _SIGN_PANEL)
    normal = np.where(on_panel[..., None], panel_normal, post_normal)
    return hit_t, normal, np.where(on_panel[..., None], panel_colour, _POST)


def _box_hit(
    origin: np.ndarray, rays: np.ndarray, low: tuple[float, ...], high: tuple[float, ...]
) -> tuple[np.ndarray, np.ndarray]:
    """Slab test against an axis-aligned box: entry ray parameter (inf on a miss) and the entered face's normal."""
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (np.asarray(low) - origin) / rays
        t2 = (np.asarray(high) - origin) / rays
    near, far = np.minimum(t1, t2), np.maximum(t1, t2)
    t_near, t_far = np.nanmax(near, axis=-1), np.nanmin(far, axis=-1)
    hit = (t_near <= t_far) & (t_near > 0)
    axis = np.nanargmax(near, axis=-1)
    normal = -np.sign(rays) * (np.arange(3) == axis[..., None])
    return np.where(hit, t_near, np.inf), normal
