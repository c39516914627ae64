"""Layout types, read from a scenario's nominal layout: the categories the benchmark reports success by."""

from __future__ import annotations

from pathlib import Path

from clients.sim.layouts import layout_types
from clients.sim.scenario import Scenario, load_scenario

SCENARIOS = Path(__file__).parents[2] / "clients" / "sim" / "scenarios"


def test_the_shipped_scenarios_are_typed_by_their_hazards_and_road() -> None:
    assert layout_types(load_scenario(SCENARIOS / "gravel-on-curve.json")) == ("one hazard", "bend")
    assert layout_types(load_scenario(SCENARIOS / "paper-3-large-pothole-with-cone.json")) == ("several hazards",)
    # Centred on the lane line, not past it: the way round may still use the other lane.
    assert layout_types(load_scenario(SCENARIOS / "paper-2-large-pothole-road-centre.json")) == ("one hazard",)


def test_cones_in_the_other_lane_beside_a_pothole_in_ours() -> None:
    base = load_scenario(SCENARIOS / "paper-1-small-pothole-in-lane.json").model_dump()
    pothole = base["hazards"][0]
    cone = {"kind": "cone", "offset_m": 3.5, "semi_x_m": 0.15, "semi_y_m": 0.15, "height_m": 0.6}
    hazards = [pothole, {**cone, "s_m": pothole["s_m"] + 5}, {**cone, "s_m": pothole["s_m"] + 8}]
    scenario = Scenario.model_validate({**base, "hazards": hazards})
    assert layout_types(scenario) == ("several hazards", "other lane", "cones in a line")
