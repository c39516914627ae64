"""The embedded default segmenter: masks straight from classical computer vision (not a learned model).

Puddles, gravel and traffic cones come from the appearance cues (``cues.find_cues``). Potholes do too when the
request has no depth; with metric depth they come from the road's geometry instead (``relief``): a hole lies
below the road plane whatever it looks like, and a tree's shadow, which looks like a hole, does not.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from service.backends.base import MetricDepth, Segment
from service.backends.cues import KINDS, Cue, find_cues, surface_scale
from service.backends.relief import find_depressions

# Phrases a reasoner may use for the cue kinds. A water-filled pothole can look like either, so it gets both.
_SYNONYMS: dict[str, tuple[str, ...]] = {
    **{kind: (kind,) for kind in KINDS},
    "cone": ("traffic cone",),
    "road cone": ("traffic cone",),
    "roadwork": ("traffic cone",),
    "hole": ("pothole",),
    "water": ("puddle",),
    "water puddle": ("puddle",),
    "standing water": ("puddle",),
    "loose gravel": ("gravel",),
    "water-filled pothole": ("pothole", "puddle"),
}


def cue_kinds(label: str) -> tuple[str, ...]:
    """The cue kinds a label asks for (case and spacing ignored, plurals accepted); () when unknown."""
    key = " ".join(label.lower().split())
    return _SYNONYMS.get(key) or _SYNONYMS.get(key.removesuffix("s"), ())


class ClassicalSegmenter:
    """Segmenter protocol on classical computer vision: one Segment per region of a requested kind.

    The confidence is the region's strength (a cue's contrast or texture, a depression's depth). Stateless; the
    regions are recomputed on every call.
    """

    name = "classical-cv"

    def segment(self, frame: np.ndarray, labels: Sequence[str], depth: MetricDepth | None = None) -> list[Segment]:
        wanted = {label: cue_kinds(label) for label in labels}
        if not any(wanted.values()):
            return []
        regions = _regions(frame, depth, potholes_wanted=any("pothole" in kinds for kinds in wanted.values()))
        return [
            Segment(label=label, mask=mask, confidence=strength)
            for label, kinds in wanted.items()
            for kind, mask, strength in regions
            if kind in kinds
        ]

    def row_scale(self, frame_shape: tuple[int, int]) -> float:
        """The surface rules' scale (``cues._SURFACE_WIDTH``), where puddles and gravel are looked for."""
        return surface_scale(frame_shape[1])


CONE_MIN_FACE_M2 = 0.02
"""With depth, a traffic cone's size floor is its face in square metres (a road cone's is about 0.1 m²)."""
_CONE_MIN_PIXELS = 12


def _regions(
    frame: np.ndarray, depth: MetricDepth | None, potholes_wanted: bool
) -> list[tuple[str, np.ndarray, float]]:
    """(kind, mask, strength) of every region found: potholes from the geometry when there is depth, and cones
    judged by their size in metres, so that both are found as far off as depth reaches."""
    if depth is None:
        return [(cue.kind, cue.mask, cue.strength) for cue in find_cues(frame)]
    regions = []
    for cue in find_cues(frame, cone_min_pixels=_CONE_MIN_PIXELS, potholes=False):
        if cue.kind == "traffic cone" and _face_m2(cue, depth) < CONE_MIN_FACE_M2:
            continue
        regions.append((cue.kind, cue.mask, cue.strength))
    if potholes_wanted:
        regions += [("pothole", hole.mask, hole.strength) for hole in find_depressions(depth)]
    return regions


def _face_m2(cue: Cue, depth: MetricDepth) -> float:
    """The area a region covers facing the camera: pixels × (z / f)², at its median depth (0 if none)."""
    values = depth.depth[cue.mask]
    values = values[np.isfinite(values) & (values > 0)]
    if values.size == 0:
        return 0.0
    z = float(np.median(values))
    return float(cue.mask.sum()) * z * z / (depth.intrinsics.fx * depth.intrinsics.fy)
