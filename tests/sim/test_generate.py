"""Procedural scenarios: deterministic, covering every hazard kind, and passable by a geometric check."""

from __future__ import annotations

import json
from collections import Counter

import numpy as np
import pytest

from clients.sim.generate import (
    CELL_M,
    CORRIDOR_MARGIN_M,
    HELD_OUT_SEEDS,
    RESOLUTIONS,
    TUNING_SEED_LIMIT,
    corridor,
    generate_scenario,
    generate_scenarios,
)
from clients.sim.scenario import Scenario, load_scenario
from clients.sim.world import truth_label
from service.cli import main
from service.core.dynamics import BikeParams

SEEDS = 16


@pytest.fixture(scope="module")
def generated() -> list[Scenario]:
    return generate_scenarios(SEEDS, 500)


def test_the_same_seed_gives_the_same_scenario_whatever_the_count(generated: list[Scenario]):
    again = generate_scenarios(3, 503)
    assert [s.model_dump() for s in again] == [s.model_dump() for s in generated[3:6]]
    assert generate_scenario(504) == generated[4]
    assert generated[0] != generated[1]


def test_every_generated_scenario_has_a_corridor_on_the_asphalt_clear_of_every_hazard(generated: list[Scenario]):
    half = BikeParams().width / 2 + CORRIDOR_MARGIN_M
    for scenario in generated:
        way = corridor(scenario)
        assert way is not None, scenario.name
        assert way.s_m[0] == pytest.approx(scenario.ego.s_m) and way.s_m[-1] >= scenario.goal.s_m - 0.5
        world = scenario.trial(0).world
        road = world.road
        assert (way.offset_m >= road.right_edge_m + half - 1e-9).all()
        assert (way.offset_m <= road.left_edge_m - half + 1e-9).all()
        x, y = road.to_world(way.s_m, way.offset_m)
        for hazard in world.hazards:
            bx, by = hazard.boundary(256)
            gap = np.hypot(x[:, None] - bx[None, :], y[:, None] - by[None, :]).min()
            assert gap >= half - CELL_M, (scenario.name, hazard)


def test_the_generator_covers_every_kind_place_road_and_camera(generated: list[Scenario]):
    hazards = [hazard for scenario in generated for hazard in scenario.trial(0).world.hazards]
    labels = Counter(truth_label(hazard) for hazard in hazards)
    assert set(labels) == {"pothole", "water-filled pothole", "puddle", "gravel", "traffic cone", "roadwork sign"}
    assert any(hazard.outline for hazard in hazards)
    roads = {(s.road.kind, (s.road.radius_m or 0) > 0) for s in generated}
    assert roads == {("straight", False), ("arc", True), ("arc", False)}
    for scenario in generated:
        assert 1 <= len(scenario.hazards) <= 4 and 5.0 <= scenario.ego.speed_mps <= 20.0
        camera = scenario.camera
        assert (camera.width, camera.height) in RESOLUTIONS and 60 <= camera.fov_deg <= 100
        assert 0.9 <= camera.height_m <= 1.4 and 2 <= camera.pitch_deg <= 10
        if scenario.road.radius_m is not None:
            assert 40.0 <= abs(scenario.road.radius_m) <= 250.0
    marks = Counter(mark.kind for scenario in generated for mark in scenario.distractors)
    assert len(marks) >= 6 and marks["shadow"] > 0


def test_the_held_out_seeds_lie_above_the_tuning_range():
    assert min(HELD_OUT_SEEDS) >= TUNING_SEED_LIMIT and len(HELD_OUT_SEEDS) == 200


def _with_hazards(scenario: Scenario, hazards: list[dict[str, object]]) -> Scenario:
    data = scenario.model_dump()
    data["hazards"] = hazards
    data["road"] = {"kind": "straight", "length_m": 100.0}
    data["ego"]["speed_mps"] = 8.0
    data["goal"]["s_m"] = 80.0
    return Scenario.model_validate(data)


def test_a_layout_without_a_way_through_is_rejected(generated: list[Scenario]):
    base = generated[0]
    trench = {"kind": "pothole", "s_m": 40.0, "offset_m": 1.75, "semi_x_m": 0.5, "semi_y_m": 3.6, "depth_m": 0.04}
    assert corridor(_with_hazards(base, [trench])) is None
    # 1.0 m left each side of the road: less than the bike's 0.8 m plus 2 x 0.3 m.
    narrow = {**trench, "semi_y_m": 2.5}
    assert corridor(_with_hazards(base, [narrow])) is None
    # A pothole over the whole of the bike's lane: the other lane is a way round at 40 m, but at 15 m it is too
    # close to reach at 8 m/s within the bike's lean rate (a 2.2 m move takes about 21 m).
    lane = {"kind": "pothole", "s_m": 40.0, "offset_m": -0.5, "semi_x_m": 0.5, "semi_y_m": 1.9, "depth_m": 0.04}
    way = corridor(_with_hazards(base, [lane]))
    assert way is not None and way.offset_m[np.searchsorted(way.s_m, 40.0)] > 1.4
    assert corridor(_with_hazards(base, [{**lane, "s_m": 15.0}])) is None


def test_aras_scenarios_generate_writes_files_that_load_back(tmp_path, capsys):
    assert main(["scenarios", "generate", "--count", "2", "--seed", "77", "--out", str(tmp_path)]) == 0
    assert "wrote 2 scenarios" in capsys.readouterr().out
    for seed in (77, 78):
        path = tmp_path / f"generated-{seed}.json"
        assert load_scenario(path) == generate_scenario(seed)
        assert json.loads(path.read_text())["seed"] == seed
