"""Failure attribution on hand-made trial records, and the oracle against the full method in the closed loop."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from clients.sim.attribution import Sighting, ahead_m, attribute, map_coverage, summarize
from clients.sim.generate import generate_scenario
from clients.sim.latency import LatencyMode
from clients.sim.layouts import layout_types
from clients.sim.loop import LoopSettings
from clients.sim.run import run_sim
from clients.sim.world import Hazard, Road
from service.cli import main
from service.core.dynamics import BikeParams

BIKE = BikeParams()
ROAD = Road("straight", 100.0)
POTHOLE = Hazard("pothole", 40.0, 0.0, 0.5, 0.4, depth_m=0.06)
CONE = Hazard("cone", 60.0, 2.0, 0.15, 0.15, height_m=0.5)
SCENARIOS = Path(__file__).parents[2] / "clients" / "sim" / "scenarios"


def _seen_at(x: float, t: float, pothole: bool, cone: bool = False, speed: float = 10.0) -> Sighting:
    return Sighting(t=t, x=x, y=0.0, speed=speed, visible=(True, True), mapped=(pothole, cone))


def _attribute(sightings: list[Sighting], contact: float | None, uses_map: bool = True):
    return attribute(ROAD, (POTHOLE, CONE), sightings, (contact, None), uses_map, BIKE)


def test_a_hazard_never_mapped_before_contact_is_a_perception_miss():
    never = _attribute([_seen_at(10.0, 1.0, False), _seen_at(20.0, 2.0, False)], contact=3.6)
    assert (never.cause, never.hazard) == ("perception-miss", 0)
    assert never.first_mapped_m == (None, None)
    after = _attribute([_seen_at(10.0, 1.0, False), _seen_at(37.0, 3.7, True)], contact=3.6)
    assert after.cause == "perception-miss"  # mapped, but only once it was touched


def test_a_hazard_first_mapped_within_a_second_of_travel_is_late():
    # At 32 m the bike's front (1.5 m ahead of it) is 40 - 32 - 1.5 - 0.5 = 6 m from the pothole: 0.6 s at 10 m/s.
    late = _attribute([_seen_at(20.0, 2.0, False), _seen_at(32.0, 3.2, True)], contact=3.6)
    assert late.cause == "late" and late.first_mapped_m[0] == pytest.approx(6.0)
    # The same distance at 5 m/s is 1.2 s: in time, so the miss was the planner's.
    slow = _attribute([_seen_at(32.0, 3.2, True, speed=5.0)], contact=4.5)
    assert slow.cause == "planning"


def test_a_hazard_on_the_map_in_time_and_touched_all_the_same_is_planning():
    planning = _attribute([_seen_at(10.0, 1.0, True, cone=True)], contact=3.6)
    assert planning.cause == "planning" and planning.first_mapped_m == pytest.approx((28.0, 48.35))


def test_a_hazard_no_frame_showed_in_ground_truth_is_unknown():
    unseen = Sighting(t=1.0, x=10.0, y=0.0, speed=10.0, visible=(False, False), mapped=(False, False))
    assert _attribute([unseen], contact=3.6).cause == "unknown"


def test_plain_dwa_fails_for_no_map_and_a_clean_trial_has_no_cause():
    assert _attribute([], contact=3.6, uses_map=False).cause == "no-map"
    clean = _attribute([_seen_at(10.0, 1.0, True)], contact=None)
    assert (clean.cause, clean.hazard) == (None, None)
    summary = summarize([clean, _attribute([], contact=3.6)], [(POTHOLE, CONE), (POTHOLE, CONE)])
    assert summary["failure_causes"] == {"perception-miss": 0, "late": 0, "planning": 0, "no-map": 0, "unknown": 1}
    assert summary["detection_range_m"] == {"pothole": 28.0, "traffic cone": None}
    assert summary["mapped_rate"] == {"pothole": 0.5, "traffic cone": 0.0}


def test_map_coverage_counts_a_hazard_mapped_when_a_quarter_of_its_pixels_cost_something():
    instances = np.zeros((10, 20), np.int16)
    instances[:, :10] = 1  # 100 pixels
    instances[0, 10:15] = 2  # 5 pixels: too few to count as seen
    cost = np.zeros((10, 20), np.uint16)
    cost[:3, :10] = 100  # 30 % of hazard 1
    assert map_coverage(cost, instances, 3) == ((True, False, False), (True, False, False))
    cost[:2, :10] = 0  # 10 %
    assert map_coverage(cost, instances, 3)[1] == (False, False, False)


def test_ahead_is_measured_along_a_bend_from_the_bikes_front_to_the_hazards_reach():
    bend = Road("arc", 120.0, radius_m=80.0)
    x, y = bend.to_world(50.0, 0.0)
    hazard = Hazard("puddle", float(x), float(y), 1.0, 0.5)
    bx, by = bend.to_world(20.0, 0.0)
    assert ahead_m(bend, hazard, float(bx), float(by), BIKE) == pytest.approx(30.0 - 1.5 - 1.0, abs=1e-6)


def test_the_oracle_sees_the_puddle_in_a_bend_no_later_than_the_full_method_and_passes_it():
    """Our puddle in a bend: given the renderer's masks through ``segments``, the full method's fusion and planner
    keep clear of it, and no perception maps it sooner (the learned segmenter's far window now maps it as early, at
    the same frame). Latency is charged at a fixed 20 ms a request, so the result does not depend on how busy the
    machine is."""
    scenario = SCENARIOS / "puddle-in-bend-leaned.json"
    settings = LoopSettings(latency=LatencyMode.parse("fixed:20"))
    oracle = run_sim(scenario, "oracle", trials=2, settings=settings)
    full = run_sim(scenario, "full", trials=2, settings=settings)
    assert oracle["success_rate"] == 1.0 and oracle["failure_causes"] == dict.fromkeys(oracle["failure_causes"], 0)
    assert oracle["detection_range_m"]["puddle"] >= full["detection_range_m"]["puddle"]


def test_aras_eval_benchmark_runs_the_held_out_scenarios_and_prints_one_table(tmp_path, capsys):
    command = ["eval", "--benchmark", "--count", "1", "--jobs", "1", "--latency", "fixed:20", "--out", str(tmp_path)]
    assert main(command) == 0
    out = capsys.readouterr().out
    assert "held-out seeds 10000-10000 (1 scenarios), 1 trial(s) each, depth sensor: ideal" in out
    for method in ("dwa", "no-vlm", "full", "oracle"):
        assert f"\n{method} " in out
    report = json.loads((tmp_path / "benchmark-ideal.json").read_text())
    assert set(report["methods"]) == {"dwa", "no-vlm", "full", "oracle"}
    for summary in report["methods"].values():
        assert summary["trials"] == 1
        assert sum(summary["failure_causes"].values()) == 1 - summary["success_rate"]
        assert summary["latency"]["charged"] and summary["latency"]["mode"] == "fixed:20"
    assert report["methods"]["dwa"]["failure_causes"]["perception-miss"] == 0
    # Every trial's record, and success by the scenario's layout types, agree with the method's figures.
    layouts = list(layout_types(generate_scenario(10000)))
    assert [(t["seed"], t["method"], t["layouts"]) for t in report["trials"]] == [
        (10000, method, layouts) for method in ("dwa", "no-vlm", "full", "oracle")
    ]
    for trial in report["trials"]:
        summary = report["methods"][trial["method"]]
        assert trial["success"] == summary["success_rate"]
        assert summary["by_layout"] == {layout: {"trials": 1, "success_rate": trial["success"]} for layout in layouts}
    assert "success by layout type" in out and f"\n{layouts[0]} (n=1)" in out
