import numpy as np
import pytest
import torch

from service.core.camera import backproject_depth, project_points
from service.core.errors import InputError
from service.core.road_plane import RoadPlaneParams, depths_below_frame_plane, estimate_hazard_depths, road_geometry
from service.synthetic import Pothole, road_scene

POTHOLE = Pothole(x=9.0, y=0.3, semi_x=0.6, semi_y=0.4, depth=0.08)


@pytest.mark.parametrize("noise_m", [0.0, 0.003])
def test_an_8cm_pothole_measures_8cm(noise_m):
    scene = road_scene([POTHOLE, Pothole(15.0, -1.5, 1.0, 0.6, 0.03)], noise_m=noise_m, seed=1)
    deep, shallow = estimate_hazard_depths(scene.depth, scene.masks, scene.intrinsics)
    assert deep.status == "ok" and deep.depth_m == pytest.approx(0.08, abs=0.01)
    assert shallow.status == "ok" and shallow.depth_m == pytest.approx(0.03, abs=0.01)
    assert deep.inlier_ratio > 0.9


def test_a_flat_patch_has_zero_depth():
    scene = road_scene([Pothole(9.0, 0.0, 0.5, 0.4, 0.0)], noise_m=0.002)
    (estimate,) = estimate_hazard_depths(scene.depth, scene.masks, scene.intrinsics)
    assert estimate.status == "ok" and estimate.depth_m < 0.01


def test_no_depth_means_unknown_not_zero():
    scene = road_scene([POTHOLE])
    (estimate,) = estimate_hazard_depths(None, scene.masks, scene.intrinsics)
    assert estimate.depth_m is None and estimate.status == "no-depth"


def test_missing_road_depth_around_the_hazard_means_unknown():
    scene = road_scene([POTHOLE])
    depth = np.where(scene.masks[0], scene.depth, 0.0)  # only the pothole itself has depth
    (estimate,) = estimate_hazard_depths(depth, scene.masks, scene.intrinsics)
    assert estimate.depth_m is None and estimate.status == "too-few-road-points"


def test_a_road_that_is_no_plane_fails_the_fit():
    scene = road_scene([POTHOLE])
    rng = np.random.default_rng(0)
    depth = scene.depth * rng.uniform(0.5, 1.5, scene.depth.shape).astype(np.float32)
    (estimate,) = estimate_hazard_depths(depth, scene.masks, scene.intrinsics, RoadPlaneParams(min_inlier_ratio=0.5))
    assert estimate.depth_m is None and estimate.status == "plane-fit-failed"


def test_mask_without_valid_depth_is_unknown():
    scene = road_scene([POTHOLE])
    depth = np.where(scene.masks[0], np.nan, scene.depth)
    (estimate,) = estimate_hazard_depths(depth, scene.masks, scene.intrinsics)
    assert estimate.status == "no-depth-in-mask"


def test_depth_of_the_wrong_size_is_refused():
    scene = road_scene([POTHOLE])
    with pytest.raises(InputError) as error:
        estimate_hazard_depths(scene.depth[:-1], scene.masks, scene.intrinsics)
    assert error.value.field == "depth"


@pytest.mark.parametrize("noise_m", [0.0, 0.002])
def test_one_frame_plane_measures_every_hazard_as_the_ring_planes_do(noise_m):
    potholes = [
        Pothole(x=9.0, y=0.8, semi_x=0.8, semi_y=0.5, depth=0.08),
        Pothole(x=14.0, y=-1.0, semi_x=1.0, semi_y=0.6, depth=0.05),
    ]
    scene = road_scene(potholes, noise_m=noise_m, seed=2)
    geometry = road_geometry(scene.depth, scene.intrinsics)
    assert geometry is not None and geometry.plane.inlier_ratio > 0.9
    frame = depths_below_frame_plane(geometry, scene.masks)
    rings = estimate_hazard_depths(scene.depth, scene.masks, scene.intrinsics)
    for pothole, one, ring in zip(potholes, frame, rings):
        assert one.status == "ok" and abs(one.depth_m - pothole.depth) < 0.01
        assert abs(one.depth_m - ring.depth_m) < 0.005
    (empty,) = depths_below_frame_plane(geometry, [np.zeros_like(scene.masks[0])])
    assert empty.depth_m is None and empty.status == "no-depth-in-mask"


def test_ground_scale_is_the_pixels_a_metre_of_road_spans_at_the_hazard():
    pothole = Pothole(x=12.0, y=0.0, semi_x=0.6, semi_y=0.4, depth=0.05)
    scene = road_scene([pothole])
    geometry = road_geometry(scene.depth, scene.intrinsics)
    assert geometry is not None
    across, along = geometry.ground_scale(scene.masks[0], scene.intrinsics)
    # The pixels of road points a metre apart around the pothole, projected by the core camera model.
    points = torch.tensor(
        [[12.0, -0.5, 0.0], [12.0, 0.5, 0.0], [11.5, 0.0, 0.0], [12.5, 0.0, 0.0]], dtype=torch.float64
    )
    intrinsics, extrinsics = scene.intrinsics.tensor(dtype=torch.float64), scene.extrinsics.tensor(dtype=torch.float64)
    uv = project_points(points, intrinsics, extrinsics).uv
    assert across == pytest.approx(float(abs(uv[0, 0] - uv[1, 0])), rel=0.05)
    assert along == pytest.approx(float(abs(uv[2, 1] - uv[3, 1])), rel=0.15)
    assert geometry.ground_scale(np.zeros_like(scene.masks[0]), scene.intrinsics) is None


def test_the_height_and_window_points_are_those_of_the_back_projected_frame():
    scene = road_scene([Pothole(x=10.0, y=0.5, semi_x=0.7, semi_y=0.5, depth=0.06)], noise_m=0.002, seed=4)
    geometry = road_geometry(scene.depth, scene.intrinsics)
    assert geometry is not None
    depth = torch.where(geometry.valid, geometry.depth, 0.0).double()
    points = backproject_depth(depth, scene.intrinsics.tensor(dtype=torch.float64))
    height = points @ geometry.plane.normal.double() + geometry.plane.offset
    torch.testing.assert_close(geometry.height.double(), height, atol=1e-6, rtol=0)
    window = (slice(200, 260), slice(300, 380))
    torch.testing.assert_close(geometry.points(window).double(), points[window], atol=1e-5, rtol=0)
