"""A short closed loop against a real local service: render → /riskmap → /plan → rider → bike, to the goal."""

from __future__ import annotations

import json
import math
import os
import signal
import uuid
from dataclasses import replace
from pathlib import Path

import cv2
import httpx
import numpy as np
import pytest

from clients.credentials import Credentials
from clients.sim.bike import BikeState
from clients.sim.evaluate import run_eval, table, write_results
from clients.sim.latency import LatencyMode
from clients.sim.loop import (
    ROUTE_AHEAD_M,
    ROUTE_BEHIND_M,
    ROUTE_MIN_LOOKAHEAD_M,
    ClosedLoop,
    LoopSettings,
    Route,
    SimEnvironment,
    StepView,
    plan_body,
    trial_rng,
)
from clients.sim.rider import Rider
from clients.sim.run import drive_cells, drive_trials, run_sim, service_url, service_urls
from clients.sim.scenario import load_scenario
from clients.sim.slots import Progress, SlotDiedError, SlotProcesses, TrialFailedError, job_slots, progress_line
from clients.sim.world import Road
from service.core.dynamics import GRAVITY
from tests.stub_service import StubRequest, StubService

SCENARIOS = Path(__file__).parents[2] / "clients" / "sim" / "scenarios"


def _paper_1_shortened(tmp_path_factory: pytest.TempPathFactory, name: str, goal_s_m: float) -> Path:
    """Paper scenario 1 with its pothole 15 m ahead and its goal at ``goal_s_m``."""
    scenario = json.loads((SCENARIOS / "paper-1-small-pothole-in-lane.json").read_text())
    scenario["name"] = name
    scenario["goal"]["s_m"] = goal_s_m
    scenario["hazards"][0]["s_m"] = 15.0
    path = tmp_path_factory.mktemp("scenarios") / f"{name}.json"
    path.write_text(json.dumps(scenario))
    return path


@pytest.fixture(scope="module")
def short_scenario(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Paper scenario 1 cut short: the pothole 15 m ahead, the goal at 25 m."""
    return _paper_1_shortened(tmp_path_factory, "short-paper-1", 25.0)


@pytest.fixture(scope="module")
def room_after_the_pothole(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The pothole 15 m ahead and the goal 30 m beyond it: room to swerve round it and come back to the goal's
    line (10 m beyond it is too little at 8 m/s once the swerve clears the margin too)."""
    return _paper_1_shortened(tmp_path_factory, "room-after-the-pothole", 45.0)


@pytest.mark.parametrize("method", ["dwa", "full"])
def test_a_short_closed_loop_reaches_its_goal(short_scenario: Path, method: str):
    # A fixed 50 ms a request: the result must not depend on how busy the machine is (measured is the default).
    settings = LoopSettings(max_time_s=8.0, latency=LatencyMode.parse("fixed:50"))
    report = run_sim(short_scenario, method, trials=1, settings=settings)
    assert report["trials"] == 1 and report["method"] == method
    assert report["goal_rate"] == 1.0
    (trial,) = report["trials_detail"]
    assert trial["goal_reached"] and 2.0 < trial["time_to_goal_s"] < 6.0
    assert 0.0 <= trial["exposure_distance_m"] < 3.0  # it rode past the pothole
    assert trial["control_hz"] > 0 and trial["max_lean_deg"] < 45.0


def test_a_trial_on_a_bend_starts_in_the_turn_the_road_asks_for():
    """Upright on a bend, the bike ran wide before it had leaned in (1.5 m out in the puddle-in-bend's first
    20 m, whatever the method); it starts leaned into the bend now, and upright on a straight road."""
    scenario = load_scenario(SCENARIOS / "puddle-in-bend-leaned.json")
    bend = scenario.trial(0)
    start = SimEnvironment(bend, trial_rng(scenario, 0)).state()
    road, speed = bend.world.road, bend.start[3]
    radius = road.radius_m - float(road.offset(start.x, start.y))
    assert start.lean == pytest.approx(math.atan(speed**2 / (GRAVITY * radius)), rel=1e-3)  # about 10° left
    assert start.lean > 0.15 and start.steer > 0
    straight = load_scenario(SCENARIOS / "paper-1-small-pothole-in-lane.json")
    upright = SimEnvironment(straight.trial(0), trial_rng(straight, 0)).state()
    assert (upright.lean, upright.steer) == (0.0, 0.0)


def test_on_a_bend_plan_is_given_the_route_a_horizon_ahead_and_on_a_straight_road_the_goal():
    bend = Road("arc", 90.0, radius_m=60.0)
    goal = tuple(float(v) for v in bend.to_world(75.0, 0.5))
    at = tuple(float(v) for v in bend.to_world(20.0, -1.0))
    state = BikeState(x=at[0], y=at[1], yaw=0.0, v=10.0, steer=0.0, lean=0.0)
    x, y = Route(bend, goal).steering_goal(state, 3.0)
    s, offset = bend.to_road(x, y)
    assert (float(s), float(offset)) == pytest.approx((20.0 + 30.0, 0.5))  # 3 s at 10 m/s, on the goal's line
    slow = replace(state, v=1.0)
    assert float(bend.to_road(*Route(bend, goal).steering_goal(slow, 3.0))[0]) == pytest.approx(
        20.0 + ROUTE_MIN_LOOKAHEAD_M
    )
    near = tuple(float(v) for v in bend.to_world(60.0, 0.0))
    assert (
        Route(bend, goal).steering_goal(replace(state, x=near[0], y=near[1]), 3.0) == goal
    )  # the goal is within reach
    straight = Road("straight", 100.0)
    assert Route(straight, (75.0, 0.0)).steering_goal(BikeState(5.0, 0.0, 0.0, 10.0, 0.0, 0.0), 3.0) == (75.0, 0.0)


def test_plan_is_given_the_goals_line_ahead_as_its_route_and_the_trial_as_its_stream():
    bend = Road("arc", 120.0, radius_m=60.0)
    goal = tuple(float(v) for v in bend.to_world(110.0, 0.5))
    at = tuple(float(v) for v in bend.to_world(20.0, -1.0))
    state = BikeState(x=at[0], y=at[1], yaw=0.0, v=10.0, steer=0.0, lean=0.0)
    route = Route(bend, goal).ahead(state)
    s, offset = bend.to_road(*np.array(route).T)
    assert s[0] == pytest.approx(20.0 - ROUTE_BEHIND_M) and s[-1] == pytest.approx(20.0 + ROUTE_AHEAD_M)
    assert np.allclose(offset, 0.5) and np.all(np.diff(s) > 0)  # the goal's line, round the bend
    near_goal = tuple(float(v) for v in bend.to_world(100.0, 0.5))
    near_end = Route(bend, goal).ahead(replace(state, x=near_goal[0], y=near_goal[1]))
    assert float(bend.to_road(*near_end[-1])[0]) == pytest.approx(110.0, abs=2.0)  # not past the goal
    scenario = load_scenario(SCENARIOS / "paper-1-small-pothole-in-lane.json")
    camera = SimEnvironment(scenario.trial(0), trial_rng(scenario, 0)).camera()
    body = plan_body(state, goal, camera, "map", 10.0, None, route, "sim run/3")
    assert body["route"][0] == {"x": route[0][0], "y": route[0][1]} and body["stream_id"] == "sim_run_3"


def test_plain_dwa_keeps_to_its_lane_through_a_bend():
    """Aimed at the trial's goal round the bend, it cut across the inside, 5 m left of its lane's centre and off
    the asphalt; steering for the route's point ahead, it follows its lane (plain DWA draws no frames: quick)."""
    path = SCENARIOS / "puddle-in-bend-leaned.json"
    report = run_sim(path, "dwa", trials=1)
    (trial,) = report["trials_detail"]
    assert trial["goal_reached"] and trial["off_road_m"] == 0.0
    (route,) = report["paths"]
    _, offset = load_scenario(path).trial(0).world.road.to_road(np.array(route["x"]), np.array(route["y"]))
    assert float(np.abs(offset).max()) < 0.5  # its start is drawn up to 0.2 m off the lane's centre


class _PromptRider(Rider):
    """The same rider, but the loop must wait for each plan before advancing the bike."""

    @property
    def lags(self) -> bool:
        return False


def test_advancing_the_bike_while_the_service_plans_changes_no_result(short_scenario: Path):
    """With a reaction delay, the loop renders the next frame during /riskmap and /plan; the trial must be the
    one the plain sequential loop drives."""
    scenario = load_scenario(short_scenario)
    paths = []
    settings = LoopSettings(max_time_s=4.0, latency=LatencyMode("none"))
    with service_url(None) as base, ClosedLoop(base, settings) as loop:
        for rider_type in (Rider, _PromptRider):
            rng = trial_rng(scenario, 0)
            # A stream of its own each: the service keeps a stream's corridor between its plans.
            stream = f"overlap-{rider_type.__name__}"
            outcome = loop.drive(SimEnvironment(scenario.trial(0), rng), "full", rider_type(rng=rng), stream)
            paths.append((outcome.record.x, outcome.record.y, outcome.record.lean))
    assert Rider().lags and not Rider(reaction_delay_s=0.0).lags
    assert paths[0] == paths[1] and len(paths[0][0]) > 40


@pytest.mark.parametrize("latency", ["none", "fixed:30"])
def test_plain_dwa_draws_no_frames_and_rides_as_when_they_are_drawn_for_an_observer(
    short_scenario: Path, monkeypatch: pytest.MonkeyPatch, latency: str
):
    """Plain DWA uses no image, so none is drawn unless an observer shows it; the camera's noise has its own
    stream, so the trial is the same either way (latency charged at a fixed round trip or not)."""
    scenario = load_scenario(short_scenario)
    drawn: list[int] = []
    observe = SimEnvironment.observe
    monkeypatch.setattr(SimEnvironment, "observe", lambda self: drawn.append(1) or observe(self))
    paths, counts = [], []
    with service_url(None) as base:
        for on_step in (None, lambda view: None):
            drawn.clear()
            settings = LoopSettings(max_time_s=3.0, latency=LatencyMode.parse(latency))
            with ClosedLoop(base, settings, on_step=on_step) as loop:
                outcome = loop.run(scenario, 0, "dwa")
            paths.append((outcome.record.x, outcome.record.y, outcome.record.lean))
            counts.append(len(drawn))
    # Waiting, every state's frame, the first one's too; charged, one a cycle (a 30 ms plan: every tick).
    assert counts[0] == 0 and counts[1] == len(paths[1][0]) + (1 if latency == "none" else 0)
    assert paths[0] == paths[1] and len(paths[0][0]) == 60


def test_eval_writes_a_table_i_shaped_table_results_and_figures(short_scenario: Path, tmp_path: Path):
    report = run_eval([short_scenario], ["dwa", "full"], trials=1, settings=LoopSettings(max_time_s=8.0))
    assert [(e["scenario"], e["method"]) for e in report["entries"]] == [
        ("short-paper-1", "dwa"),
        ("short-paper-1", "full"),
    ]
    text = table(report)
    assert text.count("success_rate") == 2 and text.count("exposure_distance_m") == 2
    assert text.startswith("depth sensor: ideal;")
    written = write_results(report, tmp_path)
    assert json.loads(written[0].read_text())["entries"][1]["method"] == "full"
    figure = cv2.imread(str(written[1]))
    assert figure is not None and figure.shape[1] > figure.shape[0]  # the road runs left to right


def test_aras_eval_evaluates_the_scenario_files_it_is_given(short_scenario: Path, tmp_path: Path, capsys):
    from service.cli import main

    command = ["eval", "--scenarios", str(short_scenario), "--trials", "1", "--jobs", "1", "--out", str(tmp_path)]
    assert main([*command, "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert [(e["scenario"], e["method"], e["trials"]) for e in report["entries"]] == [
        ("short-paper-1", method, 1) for method in ("dwa", "no-vlm", "full")
    ]
    assert {path.name for path in tmp_path.iterdir()} == {
        "results.json",
        "trajectories-short-paper-1.png",
        "triptych-short-paper-1.png",
    }


def test_the_demo_prints_a_table_i_row_per_method_and_writes_its_figures(short_scenario: Path, tmp_path: Path, capsys):
    from clients.sim.demo import run_demo

    assert run_demo(tmp_path, trials=1, scenario=short_scenario) == 0
    out = capsys.readouterr().out
    assert "not a VLM" in out
    for method in ("dwa", "no-vlm", "full"):
        assert f"short-paper-1 · {method}: success" in out
    assert (tmp_path / "trajectories-short-paper-1.png").exists()
    assert (tmp_path / "triptych-short-paper-1.png").exists()


def test_progress_says_how_long_the_rest_would_take_at_the_pace_so_far(capsys: pytest.CaptureFixture[str]):
    bar = "[" + "#" * 6 + "." * 18 + "]"
    assert progress_line("aras eval", 3, 12, 90.0) == f"aras eval: {bar} trial 3/12, 1:30 so far, about 4:30 to go"
    assert progress_line("x", 12, 12, 3601.0).endswith("60:01 so far, about 0:00 to go")
    progress = Progress("sim", 3)
    for done in (1, 2, 3):
        progress.advance(done)
    progress.close()
    lines = capsys.readouterr().err.split("\r")
    assert lines[-1].startswith(f"sim: [{'#' * 24}] trial 3/3, 0:00 so far") and lines[-1].endswith("\n")


def _stub_service(request: StubRequest) -> tuple[int, object]:
    """A service that makes no maps but answers like one: a fresh riskmap id, a steady plan."""
    if request.path == "/riskmap":
        return 200, {"riskmap_id": uuid.uuid4().hex}
    return 200, {"a": 0.2, "delta_dot": 0.01}


def test_cells_driven_from_one_queue_come_back_each_in_its_own_trials(short_scenario: Path):
    """The eval's (scenario, method) cells share one queue of trials; each cell's outcomes must be its own
    trials, in order, as driven one by one."""
    first = load_scenario(short_scenario)
    second = first.model_copy(update={"name": "short-again", "seed": first.seed + 1})
    cells = [(first, "dwa", 2), (second, "full", 1), (first, "no-vlm", 1)]
    settings = LoopSettings(max_time_s=0.5, latency=LatencyMode.parse("fixed:20"))
    with StubService(_stub_service) as stub:
        queued = drive_cells([stub.url], cells, jobs=2, settings=settings)
        with ClosedLoop(stub.url, settings) as loop:
            one_by_one = [
                [loop.run(scenario, index, method) for index in range(count)] for scenario, method, count in cells
            ]
    assert [len(outcomes) for outcomes in queued] == [2, 1, 1]
    paths = [[(outcome.record.x, outcome.record.y) for outcome in outcomes] for outcomes in queued]
    assert paths == [[(outcome.record.x, outcome.record.y) for outcome in outcomes] for outcomes in one_by_one]
    assert paths[0][0] != paths[0][1] != paths[1][0]  # the trials differ, so a mix-up would show


def _stub_service_with_details(request: StubRequest) -> tuple[int, object]:
    """``_stub_service`` with what the dashboard's feed shows of a map and a plan."""
    status, answer = _stub_service(request)
    if request.path == "/riskmap":
        reason = {"model": None, "cached": False, "degraded": False, "hazards": []}
        return status, answer | {"hazards": [], "reason": reason, "road": None}
    return status, answer | {"trajectory": [], "feasible": True, "message": "stub"}


def test_slot_processes_publish_every_step_to_the_feed(short_scenario: Path):
    """Every plan is published; at a fixed 20 ms a request (the map channel free again before the next tick) a
    plan is made every step."""
    settings = LoopSettings(max_time_s=0.5, latency=LatencyMode.parse("fixed:20"))
    with StubService(_stub_service_with_details) as stub:
        (outcomes,) = drive_cells([stub.url], [(load_scenario(short_scenario), "full", 2)], 2, settings, publish=True)
    feed = [request for request in stub.requests if request.path == "/dashboard/feed"]
    assert len(feed) == sum(outcome.record.steps for outcome in outcomes) > 0
    assert {post.json()["run"] for post in feed} == {"sim-short-paper-1-0", "sim-short-paper-1-1"}


def test_slot_processes_send_the_api_key_and_publish_with_the_feed_key(short_scenario: Path):
    settings = LoopSettings(max_time_s=0.5, credentials=Credentials("the-api-key", "the-feed-key"))
    with StubService(_stub_service_with_details) as stub:
        drive_cells([stub.url], [(load_scenario(short_scenario), "full", 2)], 2, settings, publish=True)
    sent = {(request.path, request.authorization) for request in stub.requests}
    assert sent == {
        ("/riskmap", "Bearer the-api-key"),
        ("/plan", "Bearer the-api-key"),
        ("/dashboard/feed", "Bearer the-feed-key"),
    }


def test_a_service_started_for_a_run_takes_the_runs_keys_only(monkeypatch: pytest.MonkeyPatch):
    monkeypatch.setenv("ARAS_API_KEYS", "exported-in-the-shell")  # not inherited by the service started
    keys = Credentials("started-api-key", "started-feed-key")
    with service_urls([], credentials=keys) as (base,):
        assert httpx.get(base + "/plan").status_code == 401
        assert httpx.get(base + "/metrics", headers=keys.headers()).status_code == 200
        for other in (keys.feed_headers(), {"Authorization": "Bearer exported-in-the-shell"}):
            assert httpx.get(base + "/metrics", headers=other).status_code == 401


def test_a_trial_failing_in_a_slot_process_fails_the_run_saying_why(short_scenario: Path):
    def refuse_plans(request: StubRequest) -> tuple[int, object]:
        if request.path == "/plan":
            return 503, {"error": {"code": "worker_unavailable", "message": "no worker", "field": None}}
        return _stub_service(request)

    with StubService(refuse_plans) as stub, pytest.raises(TrialFailedError) as raised:
        drive_cells([stub.url], [(load_scenario(short_scenario), "full", 3)], jobs=2)
    assert "short-paper-1 trial" in str(raised.value) and "POST /plan answered 503" in str(raised.value)
    with pytest.raises(ValueError, match="jobs"), job_slots([stub.url], jobs=0):
        pass


class _BikeThatFails(SimEnvironment):
    """The simulator's bike, but its second step raises: while the service works on that step's requests."""

    def __init__(self, trial, rng) -> None:
        super().__init__(trial, rng)
        self.steps = 0

    def step(self, accel: float, steer_rate: float, dt: float):
        self.steps += 1
        if self.steps == 2:
            raise RuntimeError("the truth bike failed")
        return super().step(accel, steer_rate, dt)


def test_a_trial_that_fails_mid_step_leaves_the_loop_able_to_drive_the_next(short_scenario: Path):
    scenario = load_scenario(short_scenario)
    rng = trial_rng(scenario, 0)
    with StubService(_stub_service) as stub, ClosedLoop(stub.url, LoopSettings(max_time_s=0.5)) as loop:
        with pytest.raises(RuntimeError, match="the truth bike failed"):
            loop.drive(_BikeThatFails(scenario.trial(0), rng), "full", Rider(rng=rng), "failing")
        outcome = loop.run(scenario, 0, "full")
    assert outcome.record.steps == 10


def test_a_slot_process_that_dies_fails_the_run_instead_of_hanging(short_scenario: Path):
    """A slot killed mid-trial (as the OOM killer would) never answers; the run must say so, not wait forever."""
    slots: list[SlotProcesses] = []

    def kill_the_slots(request: StubRequest) -> tuple[int, object]:
        for pid in slots[0].pids:
            os.kill(pid, signal.SIGKILL)
        return _stub_service(request)

    with StubService(kill_the_slots) as stub:
        slots.append(SlotProcesses([stub.url], 2, LoopSettings(max_time_s=0.5), publish=False))
        try:
            with pytest.raises(SlotDiedError, match="exit code -9"):
                slots[0].drive([(load_scenario(short_scenario), 0, "dwa")])
        finally:
            slots[0].close(at_once=True)


def test_each_job_slot_keeps_to_one_replica(room_after_the_pothole: Path):
    """Two replicas started for the run, two jobs: every replica plans the trials of its slot on the maps it made
    (a risk map id is unknown to the other replica), and both are used."""
    from service.bench.served import metric_value

    with service_urls([], replicas=2) as bases:
        assert len(set(bases)) == 2
        outcomes = drive_trials(
            bases,
            load_scenario(room_after_the_pothole),
            "full",
            4,
            jobs=2,
            settings=LoopSettings(max_time_s=12.0, latency=LatencyMode.parse("fixed:20")),
        )
        plans = []
        for base in bases:
            with httpx.Client(base_url=base) as client:
                plans.append(metric_value(client, "aras_requests_total", route="/plan", method="POST", status="200"))
    assert all(outcome.metrics.goal_reached for outcome in outcomes)
    assert all(count > 0 for count in plans), plans


@pytest.mark.parametrize("pipeline", [True, False])
def test_a_pipelined_loop_plans_on_the_previous_frames_map(short_scenario: Path, pipeline: bool):
    """Latency not charged and pipelined, /riskmap of a frame is made while /plan plans on the map before it; only
    the first plan waits for its own frame's map. Sequential, every plan has its own frame's map."""
    views: list[StepView] = []
    scenario = load_scenario(short_scenario)
    settings = LoopSettings(max_time_s=1.0, pipeline=pipeline, latency=LatencyMode("none"))
    with service_url(None) as base, ClosedLoop(base, settings, on_step=views.append) as loop:
        loop.run(scenario, 0, "full")
    ids = [view.plan_request["riskmap_id"] for view in views]
    assert len(ids) == 20 and all(
        view.riskmap is not None and view.riskmap["riskmap_id"] == i for view, i in zip(views, ids)
    )
    fresh = [ids[k] != ids[k - 1] for k in range(1, len(ids))]
    assert fresh == ([False] + [True] * 18 if pipeline else [True] * 19)
    assert views[1].frame is views[0].frame if pipeline else views[1].frame is not views[0].frame


class _RailBike(SimEnvironment):
    """A bike on rails: it rides straight down the road whatever it is told, its goal 3 m to the side."""

    def __init__(self, trial, rng) -> None:
        super().__init__(trial, rng)
        self.goal = (self._state.x + 12.0, self._state.y + 3.0)

    def step(self, accel: float, steer_rate: float, dt: float):
        self._state = replace(self._state, x=self._state.x + self._state.v * dt)
        return self._state


def test_a_bike_that_misses_its_goal_ends_the_trial_where_it_passes_it(short_scenario: Path):
    scenario = load_scenario(short_scenario)
    rng = trial_rng(scenario, 0)
    with service_url(None) as base, ClosedLoop(base, LoopSettings(max_time_s=8.0)) as loop:
        outcome = loop.drive(_RailBike(scenario.trial(0), rng), "dwa", Rider(rng=rng), "rails")
    record = outcome.record
    start_x, speed = record.x[0] - record.v[0] * 0.05, record.v[0]
    assert not outcome.metrics.goal_reached and outcome.metrics.time_to_goal_s is None
    assert record.x[-1] >= start_x + 12.0 > record.x[-2]  # it stopped at the goal's line, not at the time limit
    assert record.t[-1] < 12.0 / speed + 0.1


class _RecordingBike(SimEnvironment):
    """The simulator's bike, recording the commands the rider applied at each tick."""

    def __init__(self, trial, rng) -> None:
        super().__init__(trial, rng)
        self.applied: list[float] = []

    def step(self, accel: float, steer_rate: float, dt: float):
        self.applied.append(accel)
        return super().step(accel, steer_rate, dt)


@pytest.mark.parametrize(
    ("latency", "pipeline", "cycles", "first_acting_tick"),
    [
        ("none", True, 20, 6),  # the world waits: the first plan acts after the rider's 0.3 s only
        ("fixed:120", True, 7, 11),  # map 0.12 s + plan 0.12 s → 0.25 s, + 0.3 s; a cycle every 3 ticks
        ("fixed:120", False, 4, 11),  # sequential: a cycle every 0.25 s
    ],
)
def test_a_charged_loop_acts_when_the_answers_would_have_arrived(
    short_scenario: Path, latency: str, pipeline: bool, cycles: int, first_acting_tick: int
):
    """With latency charged the world does not wait: the rider follows the previous recommendation until the
    new one arrives, and the client starts its next cycle only when it is free again."""

    def service(request: StubRequest) -> tuple[int, object]:
        if request.path == "/riskmap":
            return 200, {"riskmap_id": "map"}
        return 200, {"a": 0.5, "delta_dot": 0.0}

    scenario = load_scenario(short_scenario)
    rng = trial_rng(scenario, 0)
    bike = _RecordingBike(scenario.trial(0), rng)
    settings = LoopSettings(max_time_s=1.0, pipeline=pipeline, latency=LatencyMode.parse(latency))
    with StubService(service) as stub, ClosedLoop(stub.url, settings) as loop:
        outcome = loop.drive(bike, "full", Rider(tracking_noise=0.0, rng=rng), "charged")
        maps = [r for r in stub.requests if r.path == "/riskmap"]
        plans = [r for r in stub.requests if r.path == "/plan"]
    assert len(maps) == len(plans) == cycles
    assert bike.applied.index(0.5) == first_acting_tick and set(bike.applied[:first_acting_tick]) == {0.0}
    if latency != "none":
        assert outcome.latency.action_ms == pytest.approx([250.0] * cycles)
        ages = outcome.latency.map_age_ms
        # The first map is held from the tick after it came back (0.15 s); the next replaces it 0.15 s later
        # pipelined, 0.25 s later sequential.
        assert ages[:3] == pytest.approx([150.0, 200.0, 250.0]) and len(ages) == 17
        assert max(ages) == pytest.approx(250.0 if pipeline else 350.0)
