"""Answers over real HTTP on the paths a healthy service rarely takes: an unexpected exception, a backend that
fails, a worker that cannot come back, a plan with no feasible rollout, and the standing obstacles a risk map
found reaching /plan."""

from __future__ import annotations

import json
import logging
import math
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

import cv2
import httpx
import numpy as np
import pytest

from clients.sim.render import Renderer
from clients.sim.scenario import SCENARIO_DIR, load_scenario
from service.api.errors import ErrorBody
from service.app import create_app
from service.engine import DeviceEngine
from service.imaging import encode_depth_png
from service.logs import JsonFormatter
from service.pool import WorkerFatal
from service.server import serving_in_thread
from service.settings import Settings
from tests.service.conftest import LiveServer, Sample

Handlers = dict[str, Callable[[list[Any]], list[Any]]]


def _plan_body(sample: Sample, **extra: object) -> dict[str, object]:
    return {
        "state": {"x": 0.0, "y": 0.0, "yaw": 0.0, "v": 8.0, "steer": 0.0},
        "goal": {"x": 40.0, "y": 0.0},
        "intrinsics": sample.intrinsics,
        "extrinsics": sample.extrinsics,
        **extra,
    }


@contextmanager
def _service(
    monkeypatch: pytest.MonkeyPatch, handlers: Callable[[Handlers, int], Handlers] | None = None
) -> Iterator[tuple[httpx.Client, Any]]:
    """A one-worker service whose engine's handlers ``handlers(real, load_count)`` replaces (the count is 1 for
    the first load, 2 for the first restart...)."""
    loads = 0

    class Engine(DeviceEngine):
        def handlers(self) -> Handlers:
            nonlocal loads
            loads += 1
            real = super().handlers()
            return real if handlers is None else handlers(real, loads)

    monkeypatch.setattr("service.app.DeviceEngine", Engine)
    app = create_app(Settings(devices="cpu"))
    with serving_in_thread(app) as url, httpx.Client(base_url=url, timeout=30.0) as client:
        yield client, app


class _JsonLines(logging.Handler):
    """The log lines as the service writes them, formatted when emitted (the request id is set only then)."""

    def __init__(self) -> None:
        super().__init__(logging.ERROR)
        self.setFormatter(JsonFormatter())
        self.lines: list[dict[str, Any]] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.lines.append(json.loads(self.format(record)))


def test_an_unexpected_exception_is_a_500_with_the_error_body_and_the_request_id(monkeypatch: pytest.MonkeyPatch):
    logged = _JsonLines()
    logging.getLogger("aras.access").addHandler(logged)
    try:
        with _service(monkeypatch) as (client, app):

            async def broken() -> None:
                raise RuntimeError("a bug")

            app.add_api_route("/broken", broken)
            answer = client.get("/broken", headers={"X-Request-ID": "bike-42"})
            made_up = client.get("/broken")  # the same keep-alive connection: a 500 does not drop it
            assert client.get("/livez").status_code == 200
    finally:
        logging.getLogger("aras.access").removeHandler(logged)
    assert answer.status_code == 500
    error = ErrorBody.model_validate(answer.json()).error
    assert error.code == "internal_error" and "X-Request-ID" in error.message and "a bug" not in error.message
    assert answer.headers["x-request-id"] == "bike-42"
    assert made_up.status_code == 500 and len(made_up.headers["x-request-id"]) == 32  # one made for it
    errors = [line for line in logged.lines if line["message"] == "unexpected error"]
    assert [line["request_id"] for line in errors] == ["bike-42", made_up.headers["x-request-id"]]
    assert all("RuntimeError: a bug" in line["exception"] for line in errors)


def test_a_failing_backend_is_a_503_with_retry_after(monkeypatch: pytest.MonkeyPatch, sample: Sample):
    def failing_plan(real: Handlers, _: int) -> Handlers:
        def plan(requests: list[Any]) -> list[Any]:
            raise RuntimeError("the model server fell over")

        return {**real, "plan": plan}

    with _service(monkeypatch, failing_plan) as (client, _):
        answer = client.post("/plan", json=_plan_body(sample))
        ready = client.get("/readyz")
    assert answer.status_code == 503 and answer.headers["retry-after"] == "1"
    error = ErrorBody.model_validate(answer.json()).error
    assert error.code == "backend_error" and error.message == "the plan backend failed (RuntimeError)"
    assert ready.status_code == 200  # a failing call is not a dead worker


def test_a_worker_whose_restart_fails_to_load_leaves_readyz_at_503(monkeypatch: pytest.MonkeyPatch, sample: Sample):
    restart_tried = threading.Event()

    def fatal_then_unloadable(real: Handlers, loads: int) -> Handlers:
        if loads > 1:
            restart_tried.set()
            raise OSError("the device is gone")

        def plan(requests: list[Any]) -> list[Any]:
            raise WorkerFatal("device lost")

        return {**real, "plan": plan}

    with _service(monkeypatch, fatal_then_unloadable) as (client, _):
        assert client.get("/readyz").status_code == 200
        died = client.post("/plan", json=_plan_body(sample))
        assert restart_tried.wait(timeout=30)
        ready = client.get("/readyz")
        after = client.post("/plan", json=_plan_body(sample))
    assert died.status_code == 503 and ErrorBody.model_validate(died.json()).error.code == "worker_unavailable"
    assert ready.status_code == 503 and ErrorBody.model_validate(ready.json()).error.code == "not_ready"
    assert after.status_code == 503 and "no worker is alive" in after.json()["error"]["message"]


def test_a_plan_with_no_feasible_rollout_says_so(live_server: LiveServer, sample: Sample):
    # An obstacle the bike already stands in: every rollout touches it.
    body = _plan_body(sample, obstacles=[{"x": 2.0, "y": 0.0, "radius": 4.0}])
    answer = live_server.client.post("/plan", json=body)
    assert answer.status_code == 200
    plan = answer.json()
    assert plan["feasible"] is False and plan["feasible_rollouts"] == 0 and plan["rollouts"] > 0
    assert plan["message"] == "no feasible rollout: braking straight"
    assert plan["a"] < 0 and plan["delta_dot"] == 0.0


def test_standing_obstacles_of_a_risk_map_reach_plan(live_server: LiveServer):
    trial = load_scenario(SCENARIO_DIR / "paper-3-large-pothole-with-cone.json").trial(0)
    cone = next(hazard for hazard in trial.world.hazards if hazard.kind == "cone")
    start_x = cone.x - 14.0
    frame = Renderer(trial.intrinsics, trial.mount).render(
        trial.world, trial.appearance, start_x, cone.y, 0.0, 0.0, np.random.default_rng(0), jpeg=True
    )
    k = frame.intrinsics
    riskmap = live_server.client.post(
        "/riskmap",
        files={
            "image": ("frame.jpg", cv2.imencode(".jpg", frame.image)[1].tobytes(), "image/jpeg"),
            "depth": ("depth.png", encode_depth_png(frame.depth), "image/png"),
        },
        data={"speed": "8", "fx": repr(k.fx), "fy": repr(k.fy), "cx": repr(k.cx), "cy": repr(k.cy), "png": "false"},
    )
    assert riskmap.status_code == 200, riskmap.text
    assert riskmap.json()["obstacles"], "the cone stands above the road"
    camera = {
        "intrinsics": {"fx": k.fx, "fy": k.fy, "cx": k.cx, "cy": k.cy},
        "extrinsics": frame.extrinsics.matrix.tolist(),
    }
    state = {"x": start_x, "y": cone.y, "yaw": 0.0, "v": 8.0, "steer": 0.0}
    goal = {"x": start_x + 40.0, "y": cone.y}
    with_map = live_server.client.post(
        "/plan", json={"state": state, "goal": goal, **camera, "riskmap_id": riskmap.json()["riskmap_id"]}
    ).json()
    without = live_server.client.post("/plan", json={"state": state, "goal": goal, **camera}).json()
    # Straight at the cone: only the map's obstacle makes the obstacle critic bind, and the plan keeps clear of it.
    assert without["terms"]["obstacle"] == 0.0
    assert with_map["terms"]["obstacle"] > 0.0 and with_map["feasible"]
    closest = min(math.hypot(p["x"] - cone.x, p["y"] - cone.y) for p in with_map["trajectory"])
    assert closest > max(cone.semi_x, cone.semi_y)
