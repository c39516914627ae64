"""Motorcycle dynamics: the paper's kinematic bicycle, all rollouts at once, plus the lean it implies.

State ``[x, y, θ, v, δ]`` (rear-wheel reference point), controls ``(a, δ̇)`` held over the horizon::

    ẋ = v cos θ,  ẏ = v sin θ,  θ̇ = v tan δ / L,  v̇ = a,  and δ̇ as commanded.

The paper leaves lean out of the planner; we do not. A steady turn needs the lean
``φ = atan(v² tan δ / (g L))``; rollouts that ask for more lean, or a faster change of lean, than the bike and
rider allow are infeasible, and the steering window shrinks with speed (|κ| ≤ g tan φ_max / v²).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import torch

from service.core.errors import InputError, require_finite_fields

GRAVITY = 9.81


@dataclass(frozen=True)
class BikeParams:
    """A Kawasaki Ninja 400-class bike and a road rider.

    Sources: Kawasaki's Ninja 400 specifications (wheelbase 1,370 mm, overall width 710 mm, steering angle
    35° each way); the motorcycle-dynamics literature for lean (street tyres and ground clearance allow
    ≈ 45–50°; Cossalter, *Motorcycle Dynamics*) and for braking (riders in emergency-braking studies reach
    0.5–0.8 g; we take 0.6 g); acceleration 3 m/s² is brisk road riding, well inside the bike's ability.
    """

    wheelbase: float = 1.37
    width: float = 0.8
    """Body plus rider's knees and bars, metres: what must stay clear of a hazard."""
    length: float = 2.0
    """Overall length (the Ninja 400's is 1,990 mm): the footprint that must stay clear, with ``width``."""
    rear_overhang: float = 0.5
    """How far the footprint reaches behind the rear-wheel reference point (tail and rear tyre)."""
    max_steer: float = math.radians(35.0)
    max_steer_rate: float = 0.5
    """rad/s of kinematic steering angle."""
    max_accel: float = 3.0
    max_brake: float = 0.6 * GRAVITY
    """m/s², a positive deceleration."""
    max_lean: float = math.radians(45.0)
    max_lean_rate: float = math.radians(40.0)
    """rad/s: brisk but ordinary counter-steering; racers roll faster."""

    def __post_init__(self) -> None:
        require_finite_fields(self, "bike")
        for item in fields(self):
            if getattr(self, item.name) <= 0:
                raise InputError(f"bike.{item.name}", "must be > 0")
        if self.max_lean >= math.pi / 2:
            raise InputError("bike.max_lean", "must be below 90 degrees")
        if self.rear_overhang >= self.length:
            raise InputError("bike.rear_overhang", "must be shorter than the bike's length")

    def steer_limit(self, speed: torch.Tensor) -> torch.Tensor:
        """The largest |δ| at ``speed``: the mechanical lock, or the lean limit on curvature, whichever binds."""
        return torch.atan(self.tan_steer_limit(speed * speed))

    def tan_steer_limit(self, speed_sq: torch.Tensor) -> torch.Tensor:
        """``tan`` of ``steer_limit`` from the squared speed (|κ| = |tan δ| / L ≤ g tan φ_max / v²)."""
        lean_bound = self.wheelbase * GRAVITY * math.tan(self.max_lean) / speed_sq.clamp_min(1e-6)
        return lean_bound.clamp_(max=math.tan(self.max_steer))

    def lean(self, speed: torch.Tensor, steer: torch.Tensor) -> torch.Tensor:
        """Steady-turn lean, > 0 when leaning left (δ > 0 turns left)."""
        return torch.atan(speed * speed * torch.tan(steer) / (GRAVITY * self.wheelbase))

    def steer_rate_limit(self, speed: torch.Tensor) -> torch.Tensor:
        """The largest |δ̇| at ``speed``: the rider's steering rate, or what keeps the lean rate in bounds
        (dφ/dδ = v²/(g L) near upright, where the lean is most sensitive to steering)."""
        sensitivity = (speed * speed / (GRAVITY * self.wheelbase)).clamp_min(1e-6)
        return (self.max_lean_rate / sensitivity).clamp(max=self.max_steer_rate)


@dataclass(frozen=True)
class Poses:
    """World poses ``(B, S, R)``: where the body is, and which way it points."""

    x: torch.Tensor
    y: torch.Tensor
    yaw: torch.Tensor


@dataclass(frozen=True)
class Rollouts:
    """Trajectories ``(B, S, R)`` at the S steps after the start (time-major: reductions over time are cheap);
    ``max_abs_lean`` and ``feasible`` are ``(B, R)``."""

    x: torch.Tensor
    y: torch.Tensor
    yaw: torch.Tensor
    speed: torch.Tensor
    tan_steer: torch.Tensor
    tan_lean: torch.Tensor
    """Steering and lean as their tangents: the critics need neither angle at every step, and an arctangent over
    every waypoint of 10,000 rollouts was a fifth of a plan's time; ``steer`` and ``lean`` convert."""
    max_abs_lean: torch.Tensor
    feasible: torch.Tensor

    @property
    def steer(self) -> torch.Tensor:
        return torch.atan(self.tan_steer)

    @property
    def lean(self) -> torch.Tensor:
        return torch.atan(self.tan_lean)

    def with_stopping_tail(self, bike: BikeParams, points: int) -> Poses:
        """The waypoints, then ``points`` poses ``(B, points, R)`` spread evenly over each rollout's stopping tail:
        from its end, braking at the bike's limit while holding its last steering angle (an arc of that curvature)
        until it stops. A rollout whose end leaves no room to stop before a hazard touches it there."""
        speed = self.speed[:, -1:]
        stop = speed * speed / (2.0 * bike.max_brake)
        fractions = torch.arange(1, points + 1, dtype=speed.dtype, device=speed.device).view(1, -1, 1) / points
        reach = stop * fractions  # (B, points, R) arc length from the end
        turn = reach * self.tan_steer[:, -1:] / bike.wheelbase
        chord = reach * torch.sinc(turn / (2.0 * math.pi))  # reach · sin(turn/2) / (turn/2)
        heading = self.yaw[:, -1:] + 0.5 * turn
        return Poses(
            torch.cat((self.x, torch.addcmul(self.x[:, -1:], chord, torch.cos(heading))), dim=1),
            torch.cat((self.y, torch.addcmul(self.y[:, -1:], chord, torch.sin(heading))), dim=1),
            torch.cat((self.yaw, self.yaw[:, -1:] + turn), dim=1),
        )

    def path(self, rows: torch.Tensor, columns: torch.Tensor) -> torch.Tensor:
        """``(len(rows), 6, S)``: x, y, yaw, speed, steer and lean of rollout ``columns[i]`` of request ``rows[i]``."""
        picked = [values[rows, :, columns] for values in (self.x, self.y, self.yaw, self.speed)]
        picked += [torch.atan(tangent[rows, :, columns]) for tangent in (self.tan_steer, self.tan_lean)]
        return torch.stack(picked, dim=1)


def steering_time(times: torch.Tensor, pulse_s: float | None) -> torch.Tensor:
    """How long the steering rate has acted by each time: all of it (a ramp) without a pulse; with one, the
    rate acts for ``pulse_s`` and is then reversed for as long, so the steering angle returns to where it
    started (a swerve: roll in, roll out) and the heading it gained is kept."""
    if pulse_s is None:
        return times
    return torch.minimum(times, (2.0 * pulse_s - times).clamp_min(0.0))


def simulate(
    bike: BikeParams,
    start: torch.Tensor,
    accel: torch.Tensor,
    steer_rate: torch.Tensor,
    dt: float,
    steps: int,
    start_lean: torch.Tensor | None = None,
    steer_pulse_s: float | None = None,
) -> Rollouts:
    """Integrate controls from ``start (B, 5)`` = ``[x, y, θ, v, δ]`` for every control ``(B, R)``.

    Speed is linear in time under constant acceleration. Steering follows ``steering_time``: linear, or a
    pulse of ``steer_pulse_s`` each way, until it reaches the speed's steering window, where it saturates (the
    rider holds the lean), so every step is computed at once.
    Heading and position are running sums: forward Euler in θ, mid-point heading for position, which keeps a
    constant-steer rollout on its circle to second order. Speed never goes below zero. ``start_lean (B,)``,
    when given, is the measured lean the first step's lean rate is counted from; otherwise the steady-turn
    lean of the start state as it is (before its steering is clamped into the window).
    """
    dtype, device = accel.dtype, accel.device
    times = (torch.arange(0, steps + 1, dtype=dtype, device=device) * dt).unsqueeze(-1)  # t_0 .. t_S
    x0, y0, yaw0, v0, steer0 = (start[:, i, None, None] for i in range(5))
    speed = torch.addcmul(v0, accel.unsqueeze(1), times).clamp_min_(0.0)  # (B, S + 1, R)
    speed_sq = speed * speed
    # The steering window, clamped in the tan domain (tan is monotone within the mechanical lock, well inside
    # ±90°): |tan δ| ≤ g L tan φ_max / v².
    tan_limit = bike.tan_steer_limit(speed_sq)
    steer_times = steering_time(times, steer_pulse_s)
    steer = torch.addcmul(steer0, steer_rate.unsqueeze(1), steer_times).clamp_(-bike.max_steer, bike.max_steer)
    tan_steer = torch.tan(steer)
    tan_steer = torch.maximum(torch.minimum(tan_steer, tan_limit), tan_limit.neg_())
    yaw_step = speed[:, :-1] * tan_steer[:, :-1] * (dt / bike.wheelbase)
    running_sum = torch.tril(torch.ones((steps, steps), dtype=dtype, device=device))  # a matmul beats cumsum
    yaw = (running_sum @ yaw_step).add_(yaw0)  # at t_1 .. t_S
    heading = yaw - 0.5 * yaw_step  # mid-point of each step
    step_length = speed[:, :-1] * dt
    x = (running_sum @ (step_length * torch.cos(heading))).add_(x0)
    y = (running_sum @ (step_length * torch.sin(heading))).add_(y0)
    tan_lean = speed_sq.mul_(tan_steer).mul_(1.0 / (GRAVITY * bike.wheelbase))
    # The lean rate is counted from the bike's actual lean, even where its steering lies outside the window.
    first_lean = bike.lean(v0[:, 0], steer0[:, 0]) if start_lean is None else start_lean[:, None]
    tan_lean[:, 0] = torch.tan(first_lean)
    max_abs_lean = torch.atan(tan_lean[:, 1:].abs().amax(dim=1))  # the arctangent is monotone
    feasible = (max_abs_lean <= bike.max_lean + 1e-5) & _lean_rate_within(tan_lean, (bike.max_lean_rate + 1e-5) * dt)
    return Rollouts(
        x=x,
        y=y,
        yaw=yaw,
        speed=speed[:, 1:],
        tan_steer=tan_steer[:, 1:],
        tan_lean=tan_lean[:, 1:],
        max_abs_lean=max_abs_lean,
        feasible=feasible,
    )


def _lean_rate_within(tan_lean: torch.Tensor, step_limit: float) -> torch.Tensor:
    """``(B, R)`` whether the lean changes by at most ``step_limit`` rad from each step to the next, from the leans'
    tangents ``(B, S + 1, R)`` without an arctangent: for leans a = atan(p), b = atan(q) within ±90°,
    |a − b| ≤ θ < 90° ⇔ 1 + pq > 0 and |p − q| ≤ tan θ · (1 + pq) (the tangent of a difference). The second
    inequality alone implies the first: where 1 + pq ≤ 0 its right side is ≤ 0 and its left side > 0."""
    if step_limit >= math.pi / 2:
        return torch.ones_like(tan_lean[:, 0], dtype=torch.bool)
    after, before = tan_lean[:, 1:], tan_lean[:, :-1]
    bound = torch.mul(after, before).add_(1.0).mul_(math.tan(step_limit))
    return ((after - before).abs_() <= bound).all(dim=1)
