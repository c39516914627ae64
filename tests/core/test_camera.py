import math

import numpy as np
import pytest
import torch

from service.core.camera import (
    CameraMount,
    Extrinsics,
    Intrinsics,
    extrinsics_from_mount,
    ground_homography,
    pixels_to_ground,
    project_points,
)
from service.core.errors import InputError

INTRINSICS = Intrinsics(fx=400.0, fy=400.0, cx=320.0, cy=180.0)


def test_level_camera_sees_a_point_ahead_below_the_image_centre():
    extrinsics = extrinsics_from_mount(CameraMount(height=1.2, pitch=0.0), 0.0, 0.0, 0.0)
    # 10 m ahead on the ground is 1.2 m below a level camera: 48 px below the principal point.
    projection = project_points(torch.tensor([[10.0, 0.0, 0.0]]), INTRINSICS.tensor(), extrinsics.tensor())
    assert projection.valid.tolist() == [True]
    assert projection.uv[0].tolist() == pytest.approx([320.0, 180.0 + 400.0 * 1.2 / 10.0], abs=1e-4)
    assert projection.depth.item() == pytest.approx(10.0)


def test_points_to_the_left_project_left_and_a_left_yaw_turns_the_view():
    extrinsics = extrinsics_from_mount(CameraMount(pitch=0.0), 0.0, 0.0, 0.0)
    left = project_points(torch.tensor([[10.0, 2.0, 0.0]]), INTRINSICS.tensor(), extrinsics.tensor())
    assert left.uv[0, 0] < INTRINSICS.cx
    turned = extrinsics_from_mount(CameraMount(pitch=0.0), 0.0, 0.0, math.atan2(2.0, 10.0))
    centred = project_points(torch.tensor([[10.0, 2.0, 0.0]]), INTRINSICS.tensor(), turned.tensor())
    assert centred.uv[0, 0].item() == pytest.approx(INTRINSICS.cx, abs=1e-3)


def test_lean_moves_the_camera_over_the_contact_line():
    upright = extrinsics_from_mount(CameraMount(height=1.2), 0.0, 0.0, 0.0)
    leaned = extrinsics_from_mount(CameraMount(height=1.2), 0.0, 0.0, 0.0, lean=math.radians(30))
    assert upright.camera_center == pytest.approx([0.0, 0.0, 1.2])
    assert leaned.camera_center == pytest.approx(
        [0.0, 1.2 * math.sin(math.radians(30)), 1.2 * math.cos(math.radians(30))]
    )


def test_pitch_down_moves_the_horizon_up_and_ground_points_are_round_trip_exact():
    extrinsics = extrinsics_from_mount(
        CameraMount(height=1.1, pitch=0.15, roll=0.05, yaw=-0.02, forward=0.3), 5.0, -2.0, 0.4, lean=0.1
    )
    rng = np.random.default_rng(0)
    ground = torch.tensor(
        np.column_stack(
            (
                5 + rng.uniform(4, 40, 200) * math.cos(0.4),
                -2 + rng.uniform(4, 40, 200) * math.sin(0.4) + rng.uniform(-3, 3, 200),
                np.zeros(200),
            )
        ),
        dtype=torch.float64,
    )
    K, T = INTRINSICS.tensor(dtype=torch.float64), extrinsics.tensor(dtype=torch.float64)
    projection = project_points(ground, K, T)
    assert bool(projection.valid.all())
    back, valid = pixels_to_ground(projection.uv, K, T)
    assert bool(valid.all())
    torch.testing.assert_close(back, ground, atol=1e-7, rtol=0)
    # The homography agrees with the full projection on the ground plane.
    homogeneous = torch.cat((ground[:, :2], torch.ones(200, 1, dtype=torch.float64)), 1) @ ground_homography(K, T).T
    torch.testing.assert_close(homogeneous[:, :2] / homogeneous[:, 2:], projection.uv)


def test_points_behind_or_at_the_camera_are_invalid_and_never_get_pixels():
    extrinsics = extrinsics_from_mount(CameraMount(pitch=0.0), 0.0, 0.0, 0.0)
    points = torch.tensor([[-5.0, 0.0, 0.0], [0.0, 0.0, 1.2], [0.05, 0.0, 1.2], [5.0, 0.0, 0.0]])
    projection = project_points(points, INTRINSICS.tensor(), extrinsics.tensor())
    assert projection.valid.tolist() == [False, False, False, True]
    assert torch.isnan(projection.uv[:3]).all()


def test_pixels_above_the_horizon_do_not_meet_the_ground():
    extrinsics = extrinsics_from_mount(CameraMount(pitch=0.0), 0.0, 0.0, 0.0)
    _, valid = pixels_to_ground(
        torch.tensor([[320.0, 10.0], [320.0, 179.0], [320.0, 300.0]]), INTRINSICS.tensor(), extrinsics.tensor()
    )
    assert valid.tolist() == [False, False, True]


def test_batched_projection_uses_each_requests_own_camera():
    cameras = torch.stack([extrinsics_from_mount(CameraMount(), 0.0, 0.0, yaw).tensor() for yaw in (0.0, 0.3)])
    K = INTRINSICS.tensor().expand(2, 3, 3)
    points = torch.tensor([[[10.0, 0.0, 0.0]], [[10.0, 0.0, 0.0]]])
    projection = project_points(points, K, cameras)
    assert projection.uv.shape == (2, 1, 2)
    assert projection.uv[0, 0, 0].item() == pytest.approx(320.0, abs=1e-3)
    assert projection.uv[1, 0, 0].item() > 320.0  # camera turned left: a point straight ahead moves right


@pytest.mark.parametrize(
    ("values", "field"),
    [
        ({"fx": 0.0, "fy": 400, "cx": 1, "cy": 1}, "intrinsics.fx"),
        ({"fx": 400, "fy": -1.0, "cx": 1, "cy": 1}, "intrinsics.fy"),
        ({"fx": 400, "fy": 400, "cx": float("nan"), "cy": 1}, "intrinsics.cx"),
        ({"fx": 400, "fy": 400, "cx": 1, "cy": float("inf")}, "intrinsics.cy"),
    ],
)
def test_bad_intrinsics_name_the_field(values, field):
    with pytest.raises(InputError) as error:
        Intrinsics(**values)
    assert error.value.field == field


@pytest.mark.parametrize(
    ("matrix", "words"),
    [
        (np.eye(3), "4x4"),
        (np.diag([1.0, 1.0, -1.0, 1.0]), "determinant"),
        (np.diag([2.0, 1.0, 1.0, 1.0]), "orthonormal"),
        (np.vstack((np.eye(4)[:3], [0.0, 0.0, 1.0, 1.0])), "last row"),
        (np.full((4, 4), np.nan), "finite"),
        ([[1, 0, 0, 0], [0, 1, 0], [0, 0, 1, 0], [0, 0, 0, 1]], "4x4"),
    ],
)
def test_non_rigid_extrinsics_are_refused(matrix, words):
    with pytest.raises(InputError) as error:
        Extrinsics(matrix)
    assert error.value.field == "extrinsics"
    assert words in error.value.message


def test_extrinsics_tolerate_json_round_off():
    rounded = np.round(extrinsics_from_mount(CameraMount(), 1.0, 2.0, 0.3).matrix, 5)
    assert Extrinsics(rounded.tolist()).matrix.shape == (4, 4)
