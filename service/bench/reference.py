"""The planner's cost written the straightforward way: one rollout at a time, one step at a time, in Python.

It is what a PythonRobotics-style DWA does, with the same dynamics, projection, width-aware bilinear sampling
and critics as ``service.core.planner``. The benchmark times it against the vectorized planner, and the tests
check that both give the same costs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from service.core.camera import NEAR_PLANE_M
from service.core.dynamics import GRAVITY, BikeParams, steering_time
from service.core.planner import STOP_TAIL_POINTS, PlanRequest, planned_body_points


@dataclass(frozen=True)
class ReferenceScore:
    total: float
    terms: dict[str, float]
    feasible: bool


def _bilinear(cost: np.ndarray, u: float, v: float) -> float:
    """Bilinear sample at pixel ``(u, v)`` with zeros outside the image (grid_sample's zero padding)."""
    height, width = cost.shape
    u0, v0 = math.floor(u), math.floor(v)
    fu, fv = u - u0, v - v0
    total = 0.0
    for du, dv, weight in ((0, 0, (1 - fu) * (1 - fv)), (1, 0, fu * (1 - fv)), (0, 1, (1 - fu) * fv), (1, 1, fu * fv)):
        col, row = u0 + du, v0 + dv
        if 0 <= col < width and 0 <= row < height:
            total += weight * float(cost[row, col])
    return total


def _project(K: np.ndarray, T_cw: np.ndarray, x: float, y: float) -> tuple[float, float] | None:
    cam_x, cam_y, cam_z = T_cw[:3, 0] * x + T_cw[:3, 1] * y + T_cw[:3, 3]
    if cam_z <= NEAR_PLANE_M:
        return None
    return K[0, 0] * cam_x / cam_z + K[0, 2], K[1, 1] * cam_y / cam_z + K[1, 2]


def reference_score(
    bike: BikeParams, request: PlanRequest, accel: float, steer_rate: float, desired_speed: float | None = None
) -> ReferenceScore:
    """Simulate and score one rollout of constant ``(accel, steer_rate)``; ``desired_speed``: the v_max the planner
    holds the request to (``planner.held_speed``), where it is not the request's own."""
    config, state = request.config, request.state
    v_max = config.desired_speed if desired_speed is None else desired_speed
    K, T_cw = request.intrinsics.matrix(), np.asarray(request.extrinsics.matrix)
    cost_map = None if request.risk_map is None else request.risk_map.detach().cpu().numpy()
    lean_gain = 1.0 / (GRAVITY * bike.wheelbase)
    body = planned_body_points(bike, config)

    def speed_and_tan(k: int) -> tuple[float, float]:
        t = k * config.dt
        speed = max(0.0, state.v + accel * t)
        limit = min(
            math.atan(bike.wheelbase * GRAVITY * math.tan(bike.max_lean) / max(speed * speed, 1e-6)), bike.max_steer
        )
        acting = float(steering_time(torch.tensor(t, dtype=torch.float64), config.steer_pulse_s or None))
        steer = min(max(state.steer + steer_rate * acting, -limit), limit)
        return speed, math.tan(steer)

    def body_risk(x: float, y: float, yaw: float) -> float:
        c, s = math.cos(yaw), math.sin(yaw)
        pixels = [(_project(K, T_cw, x + a * c - o * s, y + a * s + o * c), weight) for a, o, weight in body]
        # A point behind the near plane samples nothing.
        return max(0.0 if p is None else weight * _bilinear(cost_map, *p) for p, weight in pixels)

    x, y, yaw = state.x, state.y, state.yaw
    speed, tan_steer = speed_and_tan(0)
    lean = state.lean if state.lean is not None else math.atan(state.v**2 * math.tan(state.steer) * lean_gain)
    max_abs_lean = max_lean_rate = risk_sum = risk_peak = 0.0
    closest = math.inf
    for k in range(config.steps):
        yaw_step = speed * tan_steer * config.dt / bike.wheelbase
        x += speed * config.dt * math.cos(yaw + yaw_step / 2)
        y += speed * config.dt * math.sin(yaw + yaw_step / 2)
        yaw += yaw_step
        speed, tan_steer = speed_and_tan(k + 1)
        next_lean = math.atan(speed * speed * tan_steer * lean_gain)
        max_lean_rate = max(max_lean_rate, abs(next_lean - lean) / config.dt)
        max_abs_lean = max(max_abs_lean, abs(next_lean))
        lean = next_lean
        if cost_map is not None:
            risk = body_risk(x, y, yaw)
            risk_sum += risk
            risk_peak = max(risk_peak, risk)
        for obstacle in request.obstacles:
            gap = math.hypot(x - obstacle.x, y - obstacle.y) - obstacle.radius - bike.width / 2
            closest = min(closest, gap)
    if cost_map is not None:
        # The stopping tail: braking at the limit from the end while holding the steering, an arc of its curvature.
        curvature, stop = tan_steer / bike.wheelbase, speed * speed / (2.0 * bike.max_brake)
        for k in range(1, STOP_TAIL_POINTS + 1):
            reach = stop * k / STOP_TAIL_POINTS
            turn = curvature * reach
            chord = reach if turn == 0.0 else reach * math.sin(turn / 2) / (turn / 2)
            tail_x, tail_y = x + chord * math.cos(yaw + turn / 2), y + chord * math.sin(yaw + turn / 2)
            risk_peak = max(risk_peak, body_risk(tail_x, tail_y, yaw + turn))

    terms = {
        "goal": math.hypot(x - request.goal_x, y - request.goal_y),
        "speed": v_max - speed,
        "risk": risk_sum / config.steps,
        "lean": max_abs_lean / bike.max_lean,
        "obstacle": 0.0 if math.isinf(closest) else max(0.0, 1.0 - max(closest, 0.0) / config.obstacle_influence_m),
        "continuity": 0.0
        if state.steer_rate is None
        else abs(steer_rate - state.steer_rate) / float(bike.steer_rate_limit(torch.tensor(state.v))),
        "peak_risk": risk_peak,
    }
    weights = config.weights
    total = sum(getattr(weights, name) * value for name, value in terms.items())
    feasible = max_abs_lean <= bike.max_lean + 1e-5 and max_lean_rate <= bike.max_lean_rate + 1e-5 and closest >= 0.0
    return ReferenceScore(total=total, terms=terms, feasible=feasible)
