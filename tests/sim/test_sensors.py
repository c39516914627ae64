"""Depth sensor models on rendered frames: the stereo error grows as z², and matching fails where it should."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from clients.sim.render import Appearance, Renderer
from clients.sim.sensors import STEREO_PRESETS, StereoSensor, sensed_depth
from clients.sim.world import Road, World
from service.core.camera import CameraMount, Intrinsics


@pytest.fixture(scope="module")
def frame():
    intrinsics = Intrinsics.from_fov(640, 360, math.radians(70.0))
    renderer = Renderer(intrinsics, CameraMount(height=1.2, pitch=math.radians(7.0)))
    appearance = Appearance(noise_sigma=3.0, asphalt_wear=0.8)
    return renderer.render(World(Road("straight", 200.0)), appearance, 0.0, 0.0, 0.0, rng=np.random.default_rng(3))


def test_the_stereo_error_grows_as_the_square_of_the_depth(frame):
    sensor = StereoSensor(baseline_m=0.12, disparity_sigma_px=0.1, min_texture=0.0)
    focal = frame.intrinsics.fx
    rng = np.random.default_rng(0)
    errors = np.stack([sensor.measure(frame.depth, frame.image, focal, rng) for _ in range(12)]) - frame.depth
    seen = (frame.depth > 0) & (frame.depth < sensor.max_range_m(focal) / 3)  # well inside the range
    depths, spreads = [], []
    edges = np.geomspace(4.0, frame.depth[seen].max(), 7)
    for low, high in itertools.pairwise(edges):
        band = seen & (frame.depth >= low) & (frame.depth < high)
        if band.sum() > 500:
            depths.append(float(np.sqrt(low * high)))
            spreads.append(float(errors[:, band].std()))
    slope, intercept = np.polyfit(np.log(depths), np.log(spreads), 1)
    assert slope == pytest.approx(2.0, abs=0.25)
    # and its size is the model's: σ_z = z² σ_d / (f B)
    assert math.exp(intercept) == pytest.approx(0.1 / (focal * 0.12), rel=0.35)


def test_stereo_has_holes_in_the_sky_the_far_field_and_featureless_patches(frame):
    sensor = STEREO_PRESETS["stereo"]
    depth = sensor.measure(frame.depth, frame.image, frame.intrinsics.fx, np.random.default_rng(1))
    assert (depth[frame.depth == 0] == 0).all()  # the sky
    assert depth.max() <= sensor.max_range_m(frame.intrinsics.fx) * 1.01
    flat = frame.image.copy()
    flat[200:260, 200:300] = 128  # no texture for the matcher
    holes = sensor.measure(frame.depth, flat, frame.intrinsics.fx, np.random.default_rng(1))
    assert (holes[210:250, 210:290] == 0).all() and (holes[300:, :] > 0).mean() > 0.9


def test_ideal_is_exact_and_none_sends_no_depth(frame):
    rng = np.random.default_rng(0)
    assert sensed_depth("ideal", frame.depth, frame.image, frame.intrinsics.fx, rng) is frame.depth
    assert sensed_depth("none", frame.depth, frame.image, frame.intrinsics.fx, rng) is None
    automotive = sensed_depth("stereo-automotive", frame.depth, frame.image, frame.intrinsics.fx, rng)
    zed = sensed_depth("stereo", frame.depth, frame.image, frame.intrinsics.fx, rng)
    far = (frame.depth > 20) & (automotive > 0) & (zed > 0)
    # The wider rig's error at 20 m and beyond is the smaller, by about its baseline ratio over its σ_d ratio (1.8).
    assert np.abs(automotive - frame.depth)[far].mean() < np.abs(zed - frame.depth)[far].mean() / 1.5
