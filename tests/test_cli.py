import json
import os

import pytest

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


def test_tour_exercises_the_three_endpoints_and_only_the_risk_maps_avoid_the_pothole(capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(["tour"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["service"]["reasoner"] == "heuristic-cv"
    assert report["reason"]["cached_first_then_second"] == [False, True]
    assert [h["label"] for h in report["reason"]["hazards"]] == ["pothole"]
    (pothole,) = report["riskmap"]["hazards"]
    assert pothole["depth_status"] == "ok" and abs(pothole["depth_m"] - 0.08) < 0.01
    assert report["riskmap"]["no_vlm_totals"][0] < pothole["total"]
    assert (tmp_path / report["riskmap"]["heat_view"]).read_bytes().startswith(b"\x89PNG")
    plans = report["plans"]
    assert plans["dwa"]["body_touches_pothole"]
    assert not plans["full"]["body_touches_pothole"] and not plans["no-vlm"]["body_touches_pothole"]


def test_bench_step_prints_every_stages_median(capsys):
    assert main(["bench", "step", "--frames", "1"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["frames"] == 3
    stages = report["median_ms"]
    assert {"render", "decode_depth", "riskmap_engine", "road_plane", "relief", "encode_cost_png"} <= set(stages)
    assert all(value > 0 for value in stages.values())


def test_bench_loop_prints_the_cpu_of_each_side_per_step(capsys):
    assert main(["bench", "loop", "--trials", "1", "--jobs", "1", "--riskmap-every", "4"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["trials"] == 1 and report["riskmap_every"] == 4 and report["steps"] > 100
    assert report["replicas"] == 1  # one per job by default
    assert report["service_cpu_ms_per_step"] > 0 and report["client_cpu_ms_per_step"] > 0
    assert 0 < report["cores_busy"] <= (os.cpu_count() or 1)


def test_replicas_are_refused_beside_a_given_service():
    scenario = "clients/sim/scenarios/paper-1-small-pothole-in-lane.json"
    given = ["--url", "http://127.0.0.1:9", "--replicas", "2"]
    for command in (["sim", "--scenario", scenario, *given], ["eval", *given]):
        with pytest.raises(SystemExit, match=r"--replicas .* cannot be given with --url"):
            main(command)


def test_eval_drives_a_job_per_core_by_default_but_sim_one_trial_at_a_time():
    from service.cli import _parser

    assert _parser().parse_args(["eval"]).jobs == min(os.cpu_count() or 1, 4)
    assert _parser().parse_args(["sim", "--scenario", "any.json"]).jobs == 1
