"""The simulator's world geometry, scenario files and camera renderer, checked against the core camera model."""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from clients.sim.render import Appearance, Renderer
from clients.sim.scenario import Scenario, ScenarioError, load_scenario
from clients.sim.world import Hazard, Road, World
from service.backends import cues
from service.backends.cues import find_cues
from service.core.camera import CameraMount, Intrinsics, project_points

SCENARIOS = sorted((Path(__file__).parents[2] / "clients" / "sim" / "scenarios").glob("*.json"))
INTRINSICS = Intrinsics.from_fov(640, 360, math.radians(70.0))
MOUNT = CameraMount(height=1.2, pitch=math.radians(7.0))
STRAIGHT = Road("straight", 100.0)
PAPER_1 = next(path for path in SCENARIOS if path.stem == "paper-1-small-pothole-in-lane")


@pytest.fixture(scope="module")
def renderer() -> Renderer:
    return Renderer(INTRINSICS, MOUNT)


def _project(frame, points: list[list[float]]) -> np.ndarray:
    projection = project_points(
        torch.tensor(points, dtype=torch.float64),
        frame.intrinsics.tensor(dtype=torch.float64),
        frame.extrinsics.tensor(dtype=torch.float64),
    )
    return projection.uv.numpy()


@pytest.mark.parametrize("road", [STRAIGHT, Road("arc", 80.0, radius_m=40.0), Road("arc", 80.0, radius_m=-40.0)])
def test_road_coordinates_round_trip(road: Road) -> None:
    s = np.linspace(0.0, 80.0, 17)
    offset = np.linspace(-2.5, 6.0, 17)
    x, y = road.to_world(s, offset)
    back_s, back_offset = road.to_road(x, y)
    np.testing.assert_allclose(back_s, s, atol=1e-9)
    np.testing.assert_allclose(back_offset, offset, atol=1e-9)


def test_arc_bends_the_way_its_radius_says() -> None:
    left, right = Road("arc", 50.0, radius_m=40.0), Road("arc", 50.0, radius_m=-40.0)
    assert left.centerline(30.0)[1] > 0 > right.centerline(30.0)[1]
    assert left.centerline(30.0)[2] == pytest.approx(30.0 / 40.0)
    assert left.to_world(0.0, 1.0) == pytest.approx((0.0, 1.0))  # offset > 0 is to the left


def test_curvature_is_that_of_the_line_at_the_offset() -> None:
    left, right = Road("arc", 50.0, radius_m=40.0), Road("arc", 50.0, radius_m=-40.0)
    assert STRAIGHT.curvature(1.5) == 0.0
    assert left.curvature(0.0) == pytest.approx(1 / 40.0)
    assert left.curvature(2.0) == pytest.approx(1 / 38.0)  # inside a left bend: tighter
    assert right.curvature(2.0) == pytest.approx(-1 / 42.0)  # outside a right bend: wider
    # As the line's own geometry says: its heading turns by the curvature per metre along it.
    s, offset = np.array([10.0, 10.5]), np.array([2.0, 2.0])
    x, y = left.to_world(s, offset)
    turned = float(np.arctan2(np.diff(y), np.diff(x))[0]) - float(left.centerline(10.0)[2])
    assert 2 * turned / math.hypot(float(np.diff(x)[0]), float(np.diff(y)[0])) == pytest.approx(1 / 38.0, rel=1e-3)


def test_road_rejects_a_missing_radius() -> None:
    with pytest.raises(ValueError, match="radius_m"):
        Road("arc", 50.0)


def test_hazard_contains_with_margin_and_yaw() -> None:
    hazard = Hazard("pothole", 10.0, 2.0, semi_x=1.0, semi_y=0.5, yaw=math.pi / 2, depth_m=0.1)
    # Yawed by 90°, its long axis runs along world y.
    assert hazard.contains(10.0, 2.9).item() and not hazard.contains(10.9, 2.0).item()
    assert hazard.contains(10.6, 2.0, margin=0.2).item() and not hazard.contains(10.8, 2.0, margin=0.2).item()
    np.testing.assert_allclose(
        hazard.depth_at(np.array([10.0, 10.0, 20.0]), np.array([2.0, 2.5, 2.0])), [0.1, 0.075, 0.0]
    )


def test_projection_agrees_with_the_core_camera(renderer: Renderer) -> None:
    marker = Hazard("puddle", 9.0, 0.7, semi_x=0.08, semi_y=0.08)
    frame = renderer.render(World(STRAIGHT, (marker,)), Appearance(), 1.0, -0.3, 0.05, lean=0.1)
    rows, cols = np.nonzero(frame.instances == 1)
    u, v = _project(frame, [[marker.x, marker.y, 0.0]])[0]
    assert abs(cols.mean() - u) < 1.0 and abs(rows.mean() - v) < 1.0


def test_depth_is_metric_on_the_ground_and_in_a_pothole(renderer: Renderer) -> None:
    pothole = Hazard("pothole", 8.0, 0.0, semi_x=0.8, semi_y=0.6, depth_m=0.1)
    frame = renderer.render(World(STRAIGHT, (pothole,)), Appearance(), 0.0, 0.0, 0.0)
    rotation, center = frame.extrinsics.rotation, frame.extrinsics.camera_center
    v, u = np.mgrid[0:360, 0:640]
    rays = np.stack(((u - INTRINSICS.cx) / INTRINSICS.fx, (v - INTRINSICS.cy) / INTRINSICS.fy, np.ones(u.shape)), -1)
    rays = rays @ rotation
    ground = (frame.depth > 0) & (frame.instances == 0)
    analytic = -center[2] / rays[..., 2]
    np.testing.assert_allclose(frame.depth[ground], analytic[ground], rtol=1e-4)
    assert (frame.depth[:100] == 0).all()  # sky
    inside = frame.instances == 1
    points = center + frame.depth[inside][:, None] * rays[inside]
    np.testing.assert_allclose(-points[:, 2], pothole.depth_at(points[:, 0], points[:, 1]), atol=1e-4)
    assert (-points[:, 2]).max() > 0.08


def test_a_world_point_keeps_its_look_as_the_bike_moves(renderer: Renderer) -> None:
    world = World(STRAIGHT)
    point = [[5.025, -0.475, 0.0]]
    values = []
    for x, y in ((0.0, 0.0), (0.5, 0.3)):
        frame = renderer.render(world, Appearance(shadow_cover=0.3, shadow_strength=0.4), x, y, 0.0)
        u, v = np.round(_project(frame, point)[0]).astype(int)
        values.append(frame.image[v, u].astype(int))
    assert np.abs(values[0] - values[1]).max() <= 3


def test_cones_stand_in_front_of_the_road(renderer: Renderer) -> None:
    cone = Hazard("cone", 7.0, -0.5, semi_x=0.15, semi_y=0.15, height_m=0.5)
    frame = renderer.render(World(STRAIGHT, (cone,)), Appearance(), 0.0, 0.0, 0.0)
    tip, base = _project(frame, [[7.0, -0.5, 0.45], [7.0, -0.5, 0.05]])
    assert frame.instances[round(tip[1]), round(tip[0])] == 1 and frame.instances[round(base[1]), round(base[0])] == 1
    assert any(cue.kind == "traffic cone" for cue in find_cues(frame.image))


def test_hazards_behind_the_bike_leave_the_frame_as_without_them(renderer: Renderer) -> None:
    """The renderer skips hazards wholly behind the camera; what it draws must not change for it."""
    passed = (
        Hazard("cone", 7.0, -0.5, semi_x=0.15, semi_y=0.15, height_m=0.5),
        Hazard("pothole", 6.0, 0.3, semi_x=1.2, semi_y=0.8, depth_m=0.1),
    )
    ahead = Hazard("pothole", 20.0, 0.0, semi_x=1.2, semi_y=0.8, depth_m=0.1)
    seen = renderer.render(World(STRAIGHT, (*passed, ahead)), Appearance(), 12.0, 0.0, 0.0)
    plain = renderer.render(World(STRAIGHT, (ahead,)), Appearance(), 12.0, 0.0, 0.0)
    assert np.array_equal(seen.image, plain.image) and np.array_equal(seen.depth, plain.depth)
    assert set(np.unique(seen.instances)) == {0, 3}


def test_scenario_round_trips_through_its_schema(tmp_path: Path) -> None:
    scenario = load_scenario(PAPER_1)
    path = tmp_path / "copy.json"
    path.write_text(scenario.model_dump_json())
    assert load_scenario(path) == scenario
    assert scenario.trial(3) == scenario.trial(3) and scenario.trial(3) != scenario.trial(4)


@pytest.mark.parametrize(
    ("change", "field"),
    [
        (lambda data: data.update(colour="red"), "colour"),
        (lambda data: data["road"].pop("kind"), "road.kind"),
        (lambda data: data["ego"].update(speed_mps="fast"), "ego.speed_mps"),
        (lambda data: data["hazards"][0].update(wobble=1), "hazards.0.wobble"),
        (lambda data: data["goal"].update(s_m=data["ego"].get("s_m", 0.0)), "goal.s_m"),
    ],
)
def test_bad_scenario_files_name_the_file_and_field(tmp_path: Path, change, field: str) -> None:
    data = json.loads(PAPER_1.read_text())
    change(data)
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(data))
    with pytest.raises(ScenarioError, match=rf"bad\.json: .*{field}"):
        load_scenario(path)


def test_unreadable_and_non_json_files(tmp_path: Path) -> None:
    path = tmp_path / "broken.json"
    path.write_text("{not json")
    with pytest.raises(ScenarioError, match=r"broken\.json: not valid JSON"):
        load_scenario(path)
    with pytest.raises(ScenarioError, match=r"missing\.json: cannot read"):
        load_scenario(tmp_path / "missing.json")


def test_seven_scenarios_ship() -> None:
    assert len(SCENARIOS) == 7


@pytest.mark.parametrize("path", SCENARIOS, ids=lambda path: path.stem)
def test_shipped_scenarios_load_with_hazards_on_the_road(path: Path) -> None:
    scenario = load_scenario(path)
    assert isinstance(scenario, Scenario) and scenario.name == path.stem
    trial = scenario.trial(0)
    road = trial.world.road
    for hazard in trial.world.hazards:
        s, offset = road.to_road(hazard.x, hazard.y)
        assert 0 < s < road.length_m and road.right_edge_m < offset < road.left_edge_m
    goal_s, goal_offset = road.to_road(*trial.goal)
    assert 70 <= goal_s <= 80 and abs(goal_offset) < road.lane_width_m / 2


def test_find_cues_sees_the_paper_pothole_from_ten_metres() -> None:
    trial = load_scenario(PAPER_1).trial(0)
    pothole = trial.world.hazards[0]
    frame = Renderer(trial.intrinsics, trial.mount).render(
        trial.world, trial.appearance, pothole.x - 10.0, 0.0, 0.0, rng=np.random.default_rng(0), jpeg=True
    )
    seen = frame.instances == 1
    assert any(cue.kind == "pothole" and (cue.mask & seen).any() for cue in find_cues(frame.image))


def _full_size_coarse_gradient(lightness: np.ndarray, sigma: float) -> np.ndarray:
    coarse = cv2.GaussianBlur(lightness.astype(np.float32), (0, 0), sigma)
    return cv2.magnitude(cv2.Sobel(coarse, cv2.CV_32F, 1, 0), cv2.Sobel(coarse, cv2.CV_32F, 0, 1))


def test_the_half_size_coarse_gradient_finds_the_cues_the_full_size_one_does(monkeypatch: pytest.MonkeyPatch) -> None:
    """The texture rule's edge test uses a gradient blurred by half its window, computed at half size to save
    time: on frames of every scenario, near and far from their hazards, every cue must be the one a full-size
    gradient gives."""
    frames = []
    for path in SCENARIOS:
        trial = load_scenario(path).trial(1)
        renderer = Renderer(trial.intrinsics, trial.mount)
        x, y, yaw = trial.start[:3]
        for ahead in (0.0, 12.0):
            pose = (x + ahead * math.cos(yaw), y + ahead * math.sin(yaw), yaw)
            frame = renderer.render(trial.world, trial.appearance, *pose, rng=np.random.default_rng(1), jpeg=True)
            frames.append(frame.image)
    found = [find_cues(image, cone_min_pixels=12, potholes=False) + find_cues(image) for image in frames]
    monkeypatch.setattr(cues, "_coarse_gradient", _full_size_coarse_gradient)
    expected = [find_cues(image, cone_min_pixels=12, potholes=False) + find_cues(image) for image in frames]
    assert sum(map(len, expected)) > 2 * len(frames)  # hazards and paint are seen, not just an empty road
    for ours, theirs in zip(found, expected):
        assert [cue.kind for cue in ours] == [cue.kind for cue in theirs]
        assert all(np.array_equal(a.mask, b.mask) and a.strength == b.strength for a, b in zip(ours, theirs))


def test_a_camera_that_sees_no_ground_renders_sky() -> None:
    skyward = Renderer(INTRINSICS, CameraMount(height=1.2, pitch=-math.radians(60.0)))
    frame = skyward.render(World(STRAIGHT, ()), Appearance(), 0.0, 0.0, 0.0)
    assert not frame.depth.any() and not frame.instances.any()
    assert frame.off_road is not None and not frame.off_road.any()
    blue_over_red = frame.image[..., 0].astype(int) - frame.image[..., 2]
    assert (blue_over_red >= 0).all() and blue_over_red[0].mean() > blue_over_red[-1].mean()  # bluer upwards
