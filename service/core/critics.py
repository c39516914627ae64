"""The planner's cost terms: one small critic each, composed with a weight by the planner (as Nav2 MPPI does).

Every critic scores all rollouts at once and returns ``ψ (B, R)``; some also rule rollouts infeasible.
The paper's three are goal, speed and risk; lean, obstacles (the plain DWA baseline uses them), continuity and
the peak risk are ours, and so is the corridor: where a request follows one (``service/core/corridor.py``), the
corridor critic keeps the rollouts on its centreline and the goal critic pulls along it; without a risk map there
is no corridor, and plain DWA is the paper's.

A critic carries its name and its default weight β, and ``DEFAULT_CRITICS`` is the one registry: the planner's
``CostWeights``, the request's ``planner.weights`` and the answer's ``cost`` and ``terms`` are all derived from it.
Adding a critic is a class here and its entry in ``DEFAULT_CRITICS`` (then regenerate the OpenAPI document).
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields, make_dataclass
from functools import cached_property
from typing import Protocol

import torch

from service.core.dynamics import BikeParams, Rollouts
from service.core.errors import InputError, require_finite_fields


@dataclass(frozen=True)
class RolloutBatch:
    """What the critics see: B requests × S steps × R rollouts."""

    rollouts: Rollouts
    bike: BikeParams
    goal: torch.Tensor
    """(B, 2) world x, y the goal critic pulls to: the request's goal, or a point of the corridor it follows."""
    desired_speed: torch.Tensor
    """(B, 1): the paper's v_max, the speed the rider would like to hold."""
    waypoint_risk: torch.Tensor | None
    """(B, S, R) risk under the body at each waypoint, or None without a risk map (plain DWA)."""
    obstacles: torch.Tensor
    """(B, O, 3) circles ``x, y, radius``; padding rows have radius 0 and ``obstacle_valid`` False."""
    obstacle_valid: torch.Tensor
    """(B, O)."""
    obstacle_influence_m: torch.Tensor
    """(B, 1): clearance beyond which an obstacle costs nothing."""
    steer_rate: torch.Tensor
    """(B, R) each rollout's steering rate."""
    current_steer_rate: torch.Tensor
    """(B, 1) the steering rate the rider is applying now; NaN where the request does not say."""
    steer_rate_limit: torch.Tensor
    """(B, 1) the largest steering rate at the start speed."""
    corridor: torch.Tensor | None = None
    """(B, P, 2) world x, y of each request's corridor centreline (shorter ones repeat their last point), or None
    where no request of the batch follows one."""
    follows_corridor: torch.Tensor | None = None
    """(B, 1) whether the request follows its corridor (the others' rows of ``corridor`` are padding)."""
    tail_risk: torch.Tensor | None = None
    """(B, K, R) risk under the body along each rollout's stopping tail (``Rollouts.with_stopping_tail``), or None
    without a risk map: in the peak, not in the paper's mean over the horizon."""

    @cached_property
    def peak_risk(self) -> torch.Tensor | None:
        """(B, R) the highest risk under the body along each rollout and its stopping tail, or None without a risk
        map; computed once, for the peak-risk critic and the planner's braking message."""
        if self.waypoint_risk is None:
            return None
        peak = self.waypoint_risk.amax(dim=1)
        return peak if self.tail_risk is None else torch.maximum(peak, self.tail_risk.amax(dim=1))


@dataclass(frozen=True)
class Score:
    cost: torch.Tensor
    """ψ for every rollout, (B, R)."""
    feasible: torch.Tensor | None = None
    """(B, R) where the critic rules rollouts out; None when it never does."""


class Critic(Protocol):
    name: str
    """Its key in ``planner.weights``, ``cost`` and ``terms``."""
    default_weight: float
    """β when the request does not set it."""

    def evaluate(self, batch: RolloutBatch) -> Score: ...


class GoalCritic:
    """ψ_goal: Euclidean distance from the rollout's final position to the goal (m); for a request that follows a
    corridor, to the corridor's point as far ahead as the rollouts reach (a pure-pursuit carrot: one farther on
    would pull the rollouts across a bend's inside, off the corridor).

    Either way it is what makes riding on worth more than stopping: a rollout that brakes to a stop ends tens of
    metres short of it. (Zeroed where a corridor was followed, only the speed critic's few units stood against a
    peak risk's, and the bike crawled to a stop before hazards it had a way round.)"""

    name = "goal"
    default_weight = 1.0

    def evaluate(self, batch: RolloutBatch) -> Score:
        dx = batch.rollouts.x[:, -1] - batch.goal[:, 0:1]
        dy = batch.rollouts.y[:, -1] - batch.goal[:, 1:2]
        return Score(torch.hypot(dx, dy))


class SpeedCritic:
    """ψ_speed: ``v_max − v_T``, the shortfall of the final speed (m/s)."""

    name = "speed"
    default_weight = 0.5

    def evaluate(self, batch: RolloutBatch) -> Score:
        return Score(batch.desired_speed - batch.rollouts.speed[:, -1])


class RiskCritic:
    """ψ_risk: mean risk under the body along the rollout, in [0, C_max]; zero with no risk map."""

    name = "risk"
    # Goal distance is in metres and risk in cost units, so risk weighs more: a hazard crossed by a few
    # of 30 waypoints must outweigh the few centimetres of goal distance a swerve costs.
    default_weight = 20.0

    def evaluate(self, batch: RolloutBatch) -> Score:
        if batch.waypoint_risk is None:
            return Score(torch.zeros_like(batch.rollouts.x[:, -1]))
        return Score(batch.waypoint_risk.mean(dim=1))


class PeakRiskCritic:
    """ψ_peak_risk: the highest risk under the body (and its margin) anywhere along the rollout, in [0, C_max];
    zero with no risk map.

    The paper's ψ_risk is a mean over the horizon, so a rollout that clips a hazard's edge for 2 of its 30
    waypoints costs a fifteenth of one that rides through it, about what a swerve costs in lean and continuity:
    the planner clipped edges. Success is never touching, however briefly, and the peak says that. It also makes
    braking the answer where every way touches: a rollout that stops short touches nothing.

    The peak also counts each rollout's stopping tail: where the bike would go after the horizon if it braked at its
    limit from there. Without it a receding horizon puts a hazard off: a rollout that brakes just enough to end its
    3 s short of a hazard it could no longer stop before looked clear, and the next plan, a step nearer, did the
    same, so the bike neither braked nor swerved (tuning seed 9007: it alternated between the two every few steps
    and rode into a puddle it had mapped 30 m ahead)."""

    name = "peak_risk"
    # A stop within the horizon costs the speed critic's shortfall and the goal distance it gives up: about 20 at
    # 10 m/s, 28 at 14 m/s, so it wins over touching a hazard that costs more than 1.3 or 1.9 (the paper
    # scenarios' fused potholes cost 0.7-2.6); slowing less costs less. Tuning seeds 200-239, oracle perception:
    # 27 of 40 passed without the critic, 31 at β 5, 37 at 15, 37 at 40.
    default_weight = 15.0

    def evaluate(self, batch: RolloutBatch) -> Score:
        peak = batch.peak_risk
        return Score(torch.zeros_like(batch.rollouts.x[:, -1]) if peak is None else peak)


class LeanCritic:
    """ψ_lean: the largest lean along the rollout as a fraction of the limit, in [0, 1] where feasible.

    Rollouts that need more lean, or a faster change of lean, than the bike allows are infeasible.
    """

    name = "lean"
    default_weight = 0.5

    def evaluate(self, batch: RolloutBatch) -> Score:
        return Score(batch.rollouts.max_abs_lean / batch.bike.max_lean, batch.rollouts.feasible)


class ObstacleCritic:
    """ψ_obstacle: ``1 − clearance / influence`` at the closest approach, in [0, 1]; touching is infeasible.

    Clearance is from the body's edge (half the bike's width from its centre line) to the circle's rim.
    """

    name = "obstacle"
    default_weight = 10.0

    def evaluate(self, batch: RolloutBatch) -> Score:
        rollouts = batch.rollouts
        if batch.obstacles.shape[1] == 0:
            return Score(torch.zeros_like(rollouts.x[:, -1]))
        # One obstacle at a time: memory stays one (B, S, R) tensor however many obstacles a request has.
        clearance = torch.full_like(rollouts.x[:, 0], float("inf"))
        for index in range(batch.obstacles.shape[1]):
            obstacle = batch.obstacles[:, index, None, None, :]  # (B, 1, 1, 3)
            gap = torch.hypot(rollouts.x - obstacle[..., 0], rollouts.y - obstacle[..., 1]).amin(dim=1)
            gap = gap - obstacle[:, 0, :, 2] - batch.bike.width / 2
            valid = batch.obstacle_valid[:, index, None]  # padding rows of shorter requests never bind
            clearance = torch.where(valid, torch.minimum(clearance, gap), clearance)
        cost = (1.0 - clearance.clamp_min(0.0) / batch.obstacle_influence_m).clamp_min(0.0)
        return Score(cost, clearance >= 0.0)


class ContinuityCritic:
    """ψ_continuity: how far a rollout's steering rate is from the one being applied, as a fraction of the
    window (0..2); zero where the request does not give the current rate.

    The planner is asked again every control step. When two ways round a hazard cost nearly the same, the
    cheaper one can change from one step to the next, and a rider shown "left" then "right" 50 ms apart, who
    acts 0.3 s late, does neither. A small price on reversing keeps the choice once made unless the other
    becomes clearly better."""

    name = "continuity"
    default_weight = 1.0

    def evaluate(self, batch: RolloutBatch) -> Score:
        change = (batch.steer_rate - batch.current_steer_rate).abs() / batch.steer_rate_limit.clamp_min(1e-6)
        return Score(torch.nan_to_num(change, nan=0.0))


class CorridorCritic:
    """ψ_corridor: the mean distance of the rollout's waypoints from the corridor's centreline (m); zero for a
    request that follows none.

    It keeps the rollouts on the way the search chose past the hazards, over a longer horizon than theirs; the goal
    critic, pulling to a point of the corridor ahead, keeps them moving along it."""

    name = "corridor"
    # Heavier than the goal's pull (one distance at the end): this is a mean over every waypoint, and a rollout
    # that cuts a corner of the corridor by a metre for a third of its length costs only a third of a metre.
    # 4 rather than 2 on the tuning seeds 100-129 (oracle perception): the bike lagged the corridor by most of a
    # metre in a swerve at 2; 26 of 30 passed at 4, 25 at 2.
    default_weight = 4.0

    def evaluate(self, batch: RolloutBatch) -> Score:
        rollouts = batch.rollouts
        if batch.corridor is None or batch.follows_corridor is None:
            return Score(torch.zeros_like(rollouts.x[:, -1]))
        # One segment at a time: memory stays one (B, S, R) tensor however long the centreline.
        nearest = torch.full_like(rollouts.x, float("inf"))
        for index in range(batch.corridor.shape[1] - 1):
            start = batch.corridor[:, index, None, None, :]  # (B, 1, 1, 2)
            along = batch.corridor[:, index + 1, None, None, :] - start
            dx, dy = rollouts.x - start[..., 0], rollouts.y - start[..., 1]
            length_sq = (along[..., 0] ** 2 + along[..., 1] ** 2).clamp_min(1e-12)
            t = ((dx * along[..., 0] + dy * along[..., 1]) / length_sq).clamp_(0.0, 1.0)
            gap = (dx - t * along[..., 0]) ** 2 + (dy - t * along[..., 1]) ** 2
            nearest = torch.minimum(nearest, gap)
        distance = nearest.sqrt_().mean(dim=1)
        return Score(distance.masked_fill(~batch.follows_corridor, 0.0))


DEFAULT_CRITICS: tuple[Critic, ...] = (
    GoalCritic(),
    SpeedCritic(),
    RiskCritic(),
    LeanCritic(),
    ObstacleCritic(),
    ContinuityCritic(),
    CorridorCritic(),
    PeakRiskCritic(),
)


def _check_weights(weights: object) -> None:
    require_finite_fields(weights, "planner.weights")
    for item in fields(weights):  # type: ignore[arg-type]
        if getattr(weights, item.name) < 0:
            raise InputError(f"planner.weights.{item.name}", "must be >= 0")


CostWeights = make_dataclass(
    "CostWeights",
    [(critic.name, float, field(default=critic.default_weight)) for critic in DEFAULT_CRITICS],
    frozen=True,
    namespace={"__post_init__": _check_weights, "__module__": __name__, "__doc__": "β of each registered critic."},
)
"""A frozen dataclass with one float field per critic of ``DEFAULT_CRITICS``, defaulting to its weight."""
