"""The closed loop, over HTTP only: render → /riskmap → /plan → rider → truth bike, step after step.

Nothing here reads the simulator's ground truth for the methods: the service gets what a real bike has — the
rendered image, its depth, the camera, and the bike's own state. Ground truth (the hazards) is used only by the
metrics, after the run.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Literal

import httpx
import numpy as np

from clients.sim.bike import BikeState, TruthBike
from clients.sim.metrics import TrialMetrics, TrialRecord, trial_metrics
from clients.sim.render import Frame, Renderer
from clients.sim.rider import Rider
from clients.sim.scenario import Scenario, Trial
from service.core.dynamics import BikeParams
from service.imaging import encode_depth_png, encode_jpeg

Method = Literal["dwa", "no-vlm", "full"]
METHODS: tuple[Method, ...] = ("dwa", "no-vlm", "full")


@dataclass(frozen=True)
class LoopSettings:
    dt_s: float = 0.05
    """The control step: 20 Hz, what the closed loop must sustain to drive a real bike."""
    riskmap_every: int = 1
    """A new risk map every k control steps; /plan runs every step on the latest one."""
    scene_s: float = 2.0
    """The client's notion of a scene: /reason is asked once per scene (the service caches it)."""
    max_time_s: float = 20.0
    desired_speed_mps: float | None = None
    """The planner's v_max; None keeps the trial's start speed as the speed the rider wants."""


@dataclass(frozen=True)
class TrialOutcome:
    metrics: TrialMetrics
    record: TrialRecord


def _number(value: float) -> str:
    """A form field's text for a number (numpy scalars print as ``np.float64(...)`` otherwise)."""
    return repr(float(value))


def _camera_fields(frame: Frame) -> dict[str, str]:
    k = frame.intrinsics
    return {"fx": _number(k.fx), "fy": _number(k.fy), "cx": _number(k.cx), "cy": _number(k.cy)}


class ClosedLoop:
    """Drives one trial of a scenario with one method against the service at ``client``'s base URL."""

    def __init__(self, client: httpx.Client, settings: LoopSettings = LoopSettings()) -> None:
        self.client = client
        self.settings = settings

    def _riskmap(self, frame: Frame, state: BikeState, method: Method, jpeg_quality: int, scene_id: str) -> str:
        files = {
            "image": ("frame.jpg", encode_jpeg(frame.image, jpeg_quality), "image/jpeg"),
            "depth": ("depth.png", encode_depth_png(frame.depth), "image/png"),
        }
        data = {
            "speed": _number(max(state.v, 0.0)),
            "lean": _number(state.lean),
            "scene_id": scene_id,
            "mode": "no-vlm" if method == "no-vlm" else "full",
            **_camera_fields(frame),
        }
        response = self.client.post("/riskmap", files=files, data=data)
        response.raise_for_status()
        return response.json()["riskmap_id"]

    def _plan(
        self, state: BikeState, goal: tuple[float, float], frame: Frame, riskmap_id: str | None, desired_speed: float
    ) -> tuple[float, float]:
        k = frame.intrinsics
        body = {
            "state": {name: float(getattr(state, name)) for name in ("x", "y", "yaw", "steer", "lean")}
            | {"v": max(float(state.v), 0.0)},
            "goal": {"x": float(goal[0]), "y": float(goal[1])},
            "intrinsics": {"fx": k.fx, "fy": k.fy, "cx": k.cx, "cy": k.cy},
            "extrinsics": np.asarray(frame.extrinsics.matrix).tolist(),
            "planner": {"desired_speed": float(desired_speed)},
        }
        if riskmap_id is not None:
            body["riskmap_id"] = riskmap_id
        response = self.client.post("/plan", json=body)
        response.raise_for_status()
        answer = response.json()
        return answer["a"], answer["delta_dot"]

    def run(self, scenario: Scenario, trial_index: int, method: Method, run_id: str = "sim") -> TrialOutcome:
        trial: Trial = scenario.trial(trial_index)
        settings = self.settings
        rng = np.random.default_rng([scenario.seed, trial_index, 1])
        params = BikeParams()
        bike = TruthBike(params, rng=rng)
        rider = Rider(rng=rng)
        renderer = Renderer(trial.intrinsics, trial.mount)
        x, y, yaw, speed = trial.start
        state = BikeState(x=x, y=y, yaw=yaw, v=speed, steer=0.0, lean=0.0)
        desired = settings.desired_speed_mps or max(speed, 1.0)
        rows: list[tuple[float, ...]] = []
        riskmap_id: str | None = None
        map_frame: Frame | None = None
        steps = math.ceil(settings.max_time_s / settings.dt_s)
        started = time.perf_counter()
        for step in range(steps):
            t = step * settings.dt_s
            frame = renderer.render(trial.world, trial.appearance, state.x, state.y, state.yaw, state.lean, rng)
            if method != "dwa" and step % settings.riskmap_every == 0:
                scene_id = f"{run_id}-{scenario.name}-{trial_index}-{int(t // settings.scene_s)}"
                riskmap_id = self._riskmap(frame, state, method, trial.appearance.jpeg_quality, scene_id)
                map_frame = frame
            # /plan samples the map in the camera of the frame the map was made from.
            accel, steer_rate = self._plan(state, trial.goal, map_frame or frame, riskmap_id, desired)
            rider.recommend(t, accel, steer_rate)
            applied_accel, applied_rate = rider.apply(t)
            previous_yaw = state.yaw
            state = bike.step(state, applied_accel, applied_rate, settings.dt_s)
            yaw_rate = (state.yaw - previous_yaw) / settings.dt_s
            rows.append(
                (t + settings.dt_s, state.x, state.y, state.yaw, state.v, state.lean, state.steer, state.v * yaw_rate)
            )
            if math.hypot(state.x - trial.goal[0], state.y - trial.goal[1]) <= 2.0:
                break
        wall = time.perf_counter() - started
        columns = list(zip(*rows))
        record = TrialRecord(
            t=list(columns[0]),
            x=list(columns[1]),
            y=list(columns[2]),
            yaw=list(columns[3]),
            v=list(columns[4]),
            lean=list(columns[5]),
            steer=list(columns[6]),
            lateral_accel=list(columns[7]),
            goal=trial.goal,
            hazards=trial.world.hazards,
            wall_time_s=wall,
            steps=len(rows),
        )
        return TrialOutcome(trial_metrics(record, params), record)
