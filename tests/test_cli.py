import json

from service.cli import main


def test_bench_planner_prints_the_documented_json(capsys):
    assert main(["bench", "planner", "--json", "--repeats", "1"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert [case["rollouts"] for case in report["cases"]] == [441, 2000, 10000]
    for case in report["cases"]:
        assert case["steps"] == 30 and case["median_ms"] > 0
        assert case["us_per_rollout"] == case["median_ms"] * 1e3 / case["rollouts"]
    assert report["reference"]["rollouts"] == 441 and report["reference"]["median_ms"] > 0
    assert report["speedup_vs_reference"] > 1.0
    assert report["fusion"]["hazards"] == 8 and report["device"] == "cpu"


def test_demo_avoids_the_pothole_only_with_a_risk_map(capsys):
    assert main(["demo"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert abs(report["measured_depth_m"] - 0.08) < 0.02
    assert report["contextual_risk"]["source"].startswith("scenario")
    plans = report["plans"]
    assert plans["dwa"]["closest_to_pothole_m"] < 0.6  # through the pothole
    assert plans["full"]["closest_to_pothole_m"] > 1.0 and plans["no-vlm"]["closest_to_pothole_m"] > 1.0
    assert plans["full"]["max_cost"] > plans["no-vlm"]["max_cost"]
