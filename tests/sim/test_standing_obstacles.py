"""A traffic cone seen by the simulator's camera is placed on the ground from depth, where the cone stands."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from clients.sim.render import Renderer
from clients.sim.scenario import load_scenario
from service.core.fusion import FusionWeights
from service.engine import DeviceEngine, LabelledRisk, RiskmapJob
from service.settings import Settings

SCENARIO = Path(__file__).parents[2] / "clients" / "sim" / "scenarios" / "paper-3-large-pothole-with-cone.json"


@pytest.mark.parametrize(
    ("ahead_m", "asked", "label"),
    [
        (8.0, ("traffic cone", "pothole"), "traffic cone"),
        (30.0, ("traffic cone", "pothole"), "traffic cone"),
        (14.0, ("pothole",), "obstacle"),
        (30.0, ("pothole",), "obstacle"),
    ],
)
def test_a_cone_becomes_an_obstacle_at_its_place_on_the_ground(ahead_m: float, asked: tuple[str, ...], label: str):
    """Asked for, the segmenter names the cone (30 m off, through its far window); not asked for, depth alone finds
    it standing, as an unnamed obstacle."""
    trial = load_scenario(SCENARIO).trial(0)
    cone = next(hazard for hazard in trial.world.hazards if hazard.kind == "cone")
    pothole = next(hazard for hazard in trial.world.hazards if hazard.kind == "pothole")
    frame = Renderer(trial.intrinsics, trial.mount).render(
        trial.world, trial.appearance, cone.x - ahead_m, 0.0, 0.0, 0.0, np.random.default_rng(0), jpeg=True
    )
    job = RiskmapJob(
        frame.image,
        [LabelledRisk(name, 0.6) for name in asked],
        FusionWeights(),
        frame.depth,
        frame.intrinsics,
    )
    outcome = DeviceEngine("cpu", Settings()).riskmap([job])[0]
    (standing,) = outcome.obstacles  # the cone, and not the pothole, which lies below the road
    assert standing.label == label
    x, y, radius = standing.in_world(frame.extrinsics)
    assert math.hypot(x - cone.x, y - cone.y) < 0.25
    assert cone.semi_x * 0.5 < radius < 0.6
    assert math.hypot(x - pothole.x, y - pothole.y) > 5.0


def test_flat_road_and_hazards_below_it_stand_nothing_up():
    from service.core.road_plane import road_geometry
    from service.core.standing import standing_obstacles

    trial = load_scenario(SCENARIO).trial(0)
    pothole = next(hazard for hazard in trial.world.hazards if hazard.kind == "pothole")
    frame = Renderer(trial.intrinsics, trial.mount).render(
        trial.world, trial.appearance, pothole.x - 6.0, 0.0, 0.0, 0.1, np.random.default_rng(0)
    )  # past the cone, leaning: the pothole's bowl and the tilted road are all the depth shows
    geometry = road_geometry(frame.depth, frame.intrinsics)
    assert geometry is not None and standing_obstacles(geometry, []) == []
