"""The trajectory figure: the road on metre axes, hazards drawn and named where trial 0 has them, one colour per
method on its paths."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from clients.sim import figures
from clients.sim.figures import HAZARD_COLOURS, LATERAL_STRETCH, LEFT, METHOD_COLOURS, TOP, trajectory_figure
from clients.sim.scenario import SCENARIO_DIR, load_scenario

SCALE = 12


@pytest.mark.parametrize(("span", "ticks", "step"), [(100.0, 8, 20.0), (60.0, 8, 10.0), (9.0, 6, 2.0), (3.0, 6, 0.5)])
def test_ticks_fall_on_round_metres(span: float, ticks: int, step: float):
    assert figures._tick_step(span, ticks) == step


def test_the_figure_draws_the_road_the_hazards_and_each_methods_path_in_metres(tmp_path: Path):
    scenario = load_scenario(SCENARIO_DIR / "paper-3-large-pothole-with-cone.json")
    road = scenario.trial(0).world.road
    lateral_top = road.left_edge_m + road.shoulder_m
    s = np.linspace(0.0, 80.0, 50)
    entries = [
        {"method": method, "paths": [{"x": s.tolist(), "y": np.full_like(s, offset).tolist()}]}
        for method, offset in (("dwa", 3.0), ("full", 4.0))  # straight road: world y is the offset
    ]
    image = cv2.imread(str(trajectory_figure(scenario, entries, tmp_path / "figure.png", SCALE)))

    def at(s_m: float, offset_m: float) -> tuple[int, int, int]:
        x = LEFT + round(s_m * SCALE)
        y = TOP + round((lateral_top - offset_m) * SCALE * LATERAL_STRETCH)
        return tuple(int(v) for v in image[y, x])

    assert image.shape[1] == LEFT + round(road.length_m * SCALE) + figures.RIGHT
    pothole = next(h for h in scenario.trial(0).world.hazards if h.kind == "pothole")
    assert at(pothole.x, pothole.y) == HAZARD_COLOURS["pothole"]
    assert at(40.0, 3.0) == METHOD_COLOURS["dwa"] and at(40.0, 4.0) == METHOD_COLOURS["full"]
    assert at(90.0, 3.0) != METHOD_COLOURS["dwa"]  # the path ends at 80 m
