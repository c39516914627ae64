"""Potholes from geometry: regions of the depth image below the fitted road plane, whatever they look like."""

from __future__ import annotations

import numpy as np
import pytest

from service.backends.base import MetricDepth
from service.backends.classical import ClassicalSegmenter
from service.backends.cues import find_cues
from service.backends.relief import ReliefParams, find_depressions
from service.synthetic import Pothole, road_frame, road_scene


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max((a | b).sum(), 1))


@pytest.mark.parametrize("ahead_m", [6.0, 12.0, 20.0])
def test_a_pothole_is_found_below_the_road_plane_near_and_far(ahead_m: float):
    scene = road_scene([Pothole(x=ahead_m, y=0.3, semi_x=0.6, semi_y=0.4, depth=0.06)])
    (hole,) = find_depressions(MetricDepth(scene.depth, scene.intrinsics))
    assert _iou(hole.mask, scene.masks[0]) > 0.6
    # Far off, the camera sees only the far wall of the bowl, not its deepest point.
    assert (0.025 if ahead_m > 15 else 0.045) < hole.max_dip_m <= 0.061
    assert hole.area_m2 == pytest.approx(np.pi * 0.6 * 0.4, rel=0.35)


def test_a_flat_road_has_no_depression_and_depth_noise_below_the_threshold_makes_none():
    flat = road_scene([])
    assert find_depressions(MetricDepth(flat.depth, flat.intrinsics)) == []
    noisy = road_scene([], noise_m=0.003, seed=4)
    assert find_depressions(MetricDepth(noisy.depth, noisy.intrinsics)) == []


def _stereo_like(depth: np.ndarray, seed: int) -> np.ndarray:
    """A stereo pair's depth: its error grows with depth squared (0.25 m at 10 m), in 8-pixel blocks."""
    rng = np.random.default_rng(seed)
    blocks = rng.standard_normal((depth.shape[0] // 8 + 1, depth.shape[1] // 8 + 1))
    error = np.kron(blocks, np.ones((8, 8)))[: depth.shape[0], : depth.shape[1]]
    return np.where(depth > 0, depth + 0.0025 * depth**2 * error, 0.0).astype(np.float32)


def test_noise_that_grows_with_depth_raises_the_threshold_far_off_and_a_near_hole_is_still_found():
    flat = road_scene([])
    assert find_depressions(MetricDepth(_stereo_like(flat.depth, 1), flat.intrinsics)) == []
    scene = road_scene([Pothole(x=5.0, y=0.0, semi_x=0.6, semi_y=0.4, depth=0.1)])
    (hole,) = find_depressions(MetricDepth(_stereo_like(scene.depth, 1), scene.intrinsics))
    assert _iou(hole.mask, scene.masks[0]) > 0.5


def test_a_shallow_dip_is_ignored_and_missing_depth_gives_nothing():
    scene = road_scene([Pothole(x=10.0, y=0.0, semi_x=0.6, semi_y=0.4, depth=0.015)])
    depth = MetricDepth(scene.depth, scene.intrinsics)
    assert find_depressions(depth) == []
    assert find_depressions(MetricDepth(np.zeros_like(scene.depth), scene.intrinsics)) == []
    assert find_depressions(depth, ReliefParams(min_dip_m=0.01)) != []


def test_with_depth_the_segmenter_finds_a_pothole_appearance_misses_and_ignores_dark_shading():
    scene = road_scene([Pothole(x=20.0, y=0.0, semi_x=0.6, semi_y=0.4, depth=0.06)])
    frame = road_frame(scene)
    assert not [cue for cue in find_cues(frame) if cue.kind == "pothole"]  # too few pixels for appearance
    depth = MetricDepth(scene.depth, scene.intrinsics)
    (segment,) = ClassicalSegmenter().segment(frame, ["pothole"], depth)
    assert _iou(segment.mask, scene.masks[0]) > 0.5 and segment.confidence > 0.3
    # A dark patch like a tree's shadow, 8 m ahead on a flat road: appearance calls it a pothole, geometry does not.
    flat = road_scene([])
    shaded = road_frame(flat).copy()
    shaded[260:300, 200:420] = (shaded[260:300, 200:420] * 0.4).astype(np.uint8)
    assert [cue for cue in find_cues(shaded) if cue.kind == "pothole"]
    assert ClassicalSegmenter().segment(shaded, ["pothole"], MetricDepth(flat.depth, flat.intrinsics)) == []
