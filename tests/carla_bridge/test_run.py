"""``run_carla`` drives the simulator's closed loop through a fake stage and a stub service, and reports as
``aras sim`` does (so ``print_summary`` and ``write_results`` take its report)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from clients.carla_bridge.frames import UePose
from clients.carla_bridge.props import PropChoice
from clients.carla_bridge.run import run_carla
from clients.sim.evaluate import write_results
from clients.sim.latency import LatencyMode
from clients.sim.loop import LoopSettings
from clients.sim.run import print_summary
from clients.sim.scenario import load_scenario
from service.core.camera import extrinsics_from_mount
from tests.carla_bridge.fakes import FakeStage
from tests.stub_service import StubRequest, StubService

SCENARIO_PATH = Path(__file__).parents[2] / "clients" / "sim" / "scenarios" / "paper-3-large-pothole-with-cone.json"
SIM_REPORT_KEYS = {
    "scenario", "path", "method", "seed", "success_rate", "exposure_distance_m", "clearance_m", "goal_rate",
    "mean_time_to_goal_s", "max_lean_deg", "control_hz", "trials", "trials_detail", "paths",
}  # fmt: skip


def test_a_short_carla_run_goes_through_the_service_and_reports_like_aras_sim(tmp_path: Path, capsys):
    maps = 0

    def service(request: StubRequest) -> tuple[int, object]:
        nonlocal maps
        if request.path == "/riskmap":
            maps += 1
            return 200, {"riskmap_id": f"map-{maps}"}
        return 200, {"a": 0.5, "delta_dot": 0.05}

    scenario = load_scenario(SCENARIO_PATH)
    stage = FakeStage(UePose(10.0, 20.0, 0.3, yaw=45.0))
    props = PropChoice(pothole="static.prop.mypothole")
    with StubService(service) as stub:
        settings = LoopSettings(max_time_s=0.5, latency=LatencyMode.parse("fixed:10"))
        report = run_carla(scenario, SCENARIO_PATH, "full", 2, stage, stub.url, props, settings)
    requests = stub.requests
    assert set(report) >= SIM_REPORT_KEYS and report["trials"] == 2 and report["method"] == "full"
    anchor = {"x": 10.0, "y": 20.0, "z": 0.3, "pitch": 0.0, "yaw": 45.0, "roll": 0.0}
    assert report["carla"] == {"anchor": anchor, "unshown_hazards": []}
    assert [len(path["x"]) for path in report["paths"]] == [10, 10]
    assert stage.clears == 2 and [blueprint for blueprint, _ in stage.spawned][:2] == [
        "static.prop.mypothole",
        "static.prop.constructioncone",
    ]
    # Every /plan carries the camera CARLA reported for the map's frame: the simulator's camera at that state.
    trial = scenario.trial(0)
    plans = [r.json() for r in requests if r.path == "/plan"]
    riskmaps = [r for r in requests if r.path == "/riskmap"]
    assert len(plans) == len(riskmaps) == 20
    first = plans[0]
    state = first["state"]
    expected = extrinsics_from_mount(trial.mount, state["x"], state["y"], state["yaw"], state["lean"])
    np.testing.assert_allclose(first["extrinsics"], expected.matrix, atol=1e-9)
    assert first["riskmap_id"] == "map-1" and b'name="depth"' in riskmaps[0].body

    print_summary(report, as_json=False)
    assert "paper-3-large-pothole-with-cone · full" in capsys.readouterr().out
    written = write_results({"entries": [report]}, tmp_path)
    assert json.loads(written[0].read_text())["entries"][0]["carla"]["unshown_hazards"] == []
    assert written[1].read_bytes().startswith(b"\x89PNG")
