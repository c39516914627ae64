"""The simulator's truth bike: a kinematic bicycle that is deliberately not the planner's.

The planner (``service.core.dynamics``) turns at ``tan δ / L`` the instant it steers. A real bike must first
roll into the turn, so here the lean follows the steady-turn lean ``atan(v² tan δ / (g L))`` with a first-order
lag and the path's curvature follows the *actual* lean, ``κ = g tan φ / v²``. The planner is therefore
evaluated against a plant whose turns lag its model, plus clipped commands and process noise.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from service.core.dynamics import GRAVITY, BikeParams

SUBSTEP_S = 0.01
"""Internal integration step: well below the 0.25 s lean lag, so the midpoint scheme is accurate to < 1 mm."""


@dataclass
class BikeState:
    """Rear-wheel reference point (m), yaw (rad, CCW), speed (m/s), steering δ (rad, > 0 left), lean φ (rad, > 0
    left)."""

    x: float
    y: float
    yaw: float
    v: float
    steer: float
    lean: float


@dataclass(frozen=True)
class ProcessNoise:
    """Standard deviations of the disturbances the model leaves out (road grade, bumps, gusts, tyre slip).

    Each is drawn once per control step and held over it, so its effect does not depend on the substep size.
    """

    accel_mps2: float = 0.05
    yaw_rate_radps: float = 0.005
    lateral_slip_mps: float = 0.02

    def __post_init__(self) -> None:
        if min(self.accel_mps2, self.yaw_rate_radps, self.lateral_slip_mps) < 0:
            raise ValueError("process noise standard deviations must be >= 0")


class TruthBike:
    """Integrates the truth model one control step at a time; deterministic given ``rng``."""

    def __init__(
        self,
        params: BikeParams = BikeParams(),
        lean_time_constant_s: float = 0.25,
        noise: ProcessNoise = ProcessNoise(),
        rng: np.random.Generator | None = None,
    ) -> None:
        """``rng`` None: a generator seeded 0, so an unseeded run is still reproducible."""
        if lean_time_constant_s <= 0:
            raise ValueError("lean_time_constant_s must be > 0")
        self.params = params
        self.lean_time_constant_s = lean_time_constant_s
        self.noise = noise
        self.rng = rng if rng is not None else np.random.default_rng(0)

    def curvature(self, v: float, lean: float) -> float:
        """Path curvature the lean sustains, ``g tan φ / v²``, capped at the steering lock's ``tan δ_max / L``
        (at walking pace a leftover lean cannot make the bike turn tighter than its fork allows)."""
        lock = math.tan(self.params.max_steer) / self.params.wheelbase
        if v <= 0:
            return math.copysign(lock, lean) if lean else 0.0
        return max(-lock, min(lock, GRAVITY * math.tan(lean) / (v * v)))

    def steady_turn(self, v: float, curvature: float) -> tuple[float, float]:
        """The steering and lean ``(δ, φ)`` of a bike holding a turn of ``curvature`` (1/m, > 0 left) at speed
        ``v``: the fork's ``atan(κ L)``, and the lean that steering settles to (each within its limit)."""
        p = self.params
        steer = max(-p.max_steer, min(p.max_steer, math.atan(curvature * p.wheelbase)))
        return steer, self._settled_lean(v, steer)

    def _settled_lean(self, v: float, steer: float) -> float:
        """The lean the lag approaches at speed ``v`` and steering ``steer``: ``atan(v² tan δ / (g L))``, within
        the lean limit."""
        p = self.params
        target = math.atan(v * v * math.tan(steer) / (GRAVITY * p.wheelbase))
        return max(-p.max_lean, min(p.max_lean, target))  # past it tyres or pegs give out: it runs wide

    def lateral_accel(self, state: BikeState) -> float:
        """Centripetal acceleration ``v² κ`` (m/s², > 0 to the left), without the noise terms."""
        return state.v * state.v * self.curvature(state.v, state.lean)

    def step(self, state: BikeState, accel_cmd: float, steer_rate_cmd: float, dt: float) -> BikeState:
        """Advance ``dt`` seconds under the commands, clipped to the bike's limits (the rider cannot brake harder
        than 0.6 g, accelerate harder than the engine, or steer faster than ``max_steer_rate``)."""
        p = self.params
        accel = float(np.clip(accel_cmd, -p.max_brake, p.max_accel))
        steer_rate = float(np.clip(steer_rate_cmd, -p.max_steer_rate, p.max_steer_rate))
        accel_noise, yaw_rate_noise, slip = self.rng.standard_normal(3) * (
            self.noise.accel_mps2,
            self.noise.yaw_rate_radps,
            self.noise.lateral_slip_mps,
        )
        substeps = max(1, math.ceil(dt / SUBSTEP_S - 1e-9))
        h = dt / substeps
        lean_blend = 1.0 - math.exp(-h / self.lean_time_constant_s)  # exact for the linear lag over one substep
        x, y, yaw, v, steer, lean = state.x, state.y, state.yaw, state.v, state.steer, state.lean
        for _ in range(substeps):
            # Semi-implicit: speed, steering and lean first, then the pose with their new values (midpoint
            # heading and speed), which keeps a settled turn on its circle to second order.
            moving = v > 0 or accel > 0  # a standing bike is not pushed about by the disturbances
            v_new = max(0.0, v + (accel + (accel_noise if moving else 0.0)) * h)  # brakes stop it, never reverse
            steer = max(-p.max_steer, min(p.max_steer, steer + steer_rate * h))
            lean += (self._settled_lean(v_new, steer) - lean) * lean_blend
            yaw_rate = v_new * self.curvature(v_new, lean) + (yaw_rate_noise if moving else 0.0)
            heading = yaw + 0.5 * yaw_rate * h
            speed = 0.5 * (v + v_new)
            side = slip if moving else 0.0
            x += (speed * math.cos(heading) - side * math.sin(heading)) * h
            y += (speed * math.sin(heading) + side * math.cos(heading)) * h
            yaw += yaw_rate * h
            v = v_new
        return BikeState(x=x, y=y, yaw=yaw, v=v, steer=steer, lean=lean)
