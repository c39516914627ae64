"""Where the road ends: the renderer's ground truth, and the embedded classical road-surface rule scored on it."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from clients.sim.perception import NEAR_ROWS, approach_frames, score_road
from clients.sim.render import Frame, Renderer
from clients.sim.scenario import load_scenario
from clients.sim.world import VERTICAL_KINDS
from service.backends.road_surface import off_road_mask
from service.core.camera import project_points

SCENARIOS = Path(__file__).parents[2] / "clients" / "sim" / "scenarios"


def _frame(scenario: str, trial_index: int, ahead_m: float, offset_m: float | None, lean: float = 0.0):
    """A JPEG frame of a scenario's trial, ``ahead_m`` down the road from its start at road offset ``offset_m``
    (the start's when None)."""
    path = SCENARIOS / f"{scenario}.json"
    trial = load_scenario(path).trial(trial_index)
    road = trial.world.road
    s, offset = road.to_road(trial.start[0], trial.start[1])
    s = float(s) + ahead_m
    x, y = road.to_world(s, float(offset) if offset_m is None else offset_m)
    renderer = Renderer(trial.intrinsics, trial.mount)
    rng = np.random.default_rng(trial_index)
    yaw = float(road.centerline(s)[2])
    return renderer.render(trial.world, trial.appearance, float(x), float(y), yaw, lean, rng, True), road


def _project(frame: Frame, x: float, y: float) -> tuple[int, int]:
    uv = project_points(
        torch.tensor([[x, y, 0.0]], dtype=torch.float64),
        frame.intrinsics.tensor(dtype=torch.float64),
        frame.extrinsics.tensor(dtype=torch.float64),
    ).uv[0]
    return round(float(uv[0])), round(float(uv[1]))


def test_the_renderer_marks_the_ground_beyond_the_asphalts_edge_as_off_road() -> None:
    frame, road = _frame("paper-1-small-pothole-in-lane", 0, 0.0, None)
    assert frame.off_road is not None
    s, _ = road.to_road(frame.extrinsics.camera_center[0], frame.extrinsics.camera_center[1])
    edges = ((road.right_edge_m + 0.1, False), (road.right_edge_m - 0.1, True), (road.left_edge_m + 0.3, True))
    for offset, off in edges:
        u, v = _project(frame, *(float(c) for c in road.to_world(float(s) + 10.0, offset)))
        assert bool(frame.off_road[v, u]) is off
    assert not frame.off_road[frame.depth == 0].any()  # the sky is not ground


@pytest.mark.parametrize(
    ("scenario", "trial_index", "ahead_m", "edge_gap_m"),
    [
        ("paper-1-small-pothole-in-lane", 0, 0.0, None),  # the start line, in lane
        ("paper-1-small-pothole-in-lane", 1, 15.0, 0.9),  # 0.9 m from the right edge, JPEG at 65 %
        ("paper-3-large-pothole-with-cone", 2, 20.0, None),  # the pothole and the cone ahead
        ("gravel-on-curve", 1, 30.0, 0.9),  # in the bend, gravel ahead, JPEG at 62 %
        ("paper-2-large-pothole-road-centre", 3, 40.0, -0.5),  # on the shoulder, half a metre off the asphalt
    ],
)
def test_the_off_road_mask_follows_the_asphalts_edges(
    scenario: str, trial_index: int, ahead_m: float, edge_gap_m: float | None
) -> None:
    frame, road = _frame(scenario, trial_index, ahead_m, None)
    if edge_gap_m is not None:
        frame, road = _frame(scenario, trial_index, ahead_m, road.right_edge_m + edge_gap_m)
    found = off_road_mask(frame.image)
    assert found is not None and frame.off_road is not None
    near = np.zeros(found.shape, dtype=bool)
    near[round((1 - NEAR_ROWS) * found.shape[0]) :] = True
    ground = near & (frame.depth > 0) & (frame.instances == 0)
    truth_off, truth_on = ground & frame.off_road, ground & ~frame.off_road
    assert truth_off.sum() > 1000  # a shoulder is in view
    assert (found & truth_on).sum() / truth_on.sum() < 0.02  # asphalt is hardly ever taken for the verge
    assert (found & truth_off).sum() / truth_off.sum() > 0.95  # and the verge near the bike is found


@pytest.mark.parametrize("scenario", ["water-filled-pothole-beside-puddle", "paper-3-large-pothole-with-cone"])
def test_the_hazards_in_the_road_stay_road(scenario: str) -> None:
    """A puddle's sky-blue reflection and a pothole's dark bowl are road (they are costed as hazards); a cone on the
    edge line may not be, and need not."""
    loaded = load_scenario(SCENARIOS / f"{scenario}.json")
    surface = [i + 1 for i, hazard in enumerate(loaded.trial(0).world.hazards) if hazard.kind not in VERTICAL_KINDS]
    for _, frame in approach_frames(loaded, 0, (12.0, 6.0), kinds={"pothole", "puddle"}):
        found = off_road_mask(frame.image)
        assert found is not None and frame.off_road is not None
        hazards = np.isin(frame.instances, surface) & ~frame.off_road
        assert hazards.sum() > 200 and (found & hazards).sum() / hazards.sum() < 0.02


def test_no_road_ahead_marks_nothing() -> None:
    grass = np.zeros((360, 640, 3), np.uint8)
    grass[...] = (55, 112, 66)
    assert off_road_mask(grass) is None


def test_a_leaned_camera_still_finds_the_near_verge() -> None:
    frame, _ = _frame("puddle-in-bend-leaned", 0, 20.0, None, lean=math.radians(20.0))
    found = off_road_mask(frame.image)
    assert found is not None and frame.off_road is not None
    ground = (frame.depth > 0) & (frame.instances == 0)
    bottom = np.zeros(found.shape, dtype=bool)
    bottom[-100:] = True
    truth_on = bottom & ground & ~frame.off_road
    assert (found & truth_on).sum() / truth_on.sum() < 0.02


def test_the_road_score_counts_the_near_ground_only() -> None:
    frame, _ = _frame("paper-1-small-pothole-in-lane", 1, 15.0, None)
    assert frame.off_road is not None
    perfect, blind = score_road(frame, frame.off_road), score_road(frame, None)
    assert perfect is not None and blind is not None
    assert perfect.asphalt_marked == 0 and perfect.verge_found == perfect.verge > 1000
    assert blind.verge_found == 0 and blind.asphalt == perfect.asphalt
    near = round((1 - NEAR_ROWS) * frame.off_road.shape[0])
    assert perfect.verge == int((frame.off_road[near:] & (frame.instances[near:] == 0)).sum())
