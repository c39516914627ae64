"""/plan: the request turned into the core's PlanRequest, its risk map fetched by id, planned in a batch."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace

from service.core.camera import Extrinsics, Intrinsics
from service.core.planner import BikeState, Obstacle, PlannerConfig, PlanRequest, PlanResult
from service.serving.context import Deadline, Services


class RiskMapNotFoundError(LookupError):
    pass


DEFAULT_CONFIG = PlannerConfig()


def planner_config(overrides: dict[str, object], weights: dict[str, float]) -> PlannerConfig:
    """The defaults with a request's overrides applied; the core checks the bounds and names the field. Most
    requests override nothing: they share the defaults, checked once (it is frozen)."""
    if not overrides and not weights:
        return DEFAULT_CONFIG
    return replace(DEFAULT_CONFIG, **overrides, weights=replace(DEFAULT_CONFIG.weights, **weights))


async def plan(
    services: Services,
    state: BikeState,
    goal: tuple[float, float],
    intrinsics: Intrinsics,
    extrinsics: Extrinsics,
    riskmap_id: str | None,
    obstacles: Sequence[Obstacle],
    config: PlannerConfig,
    deadline: Deadline,
) -> PlanResult:
    risk_map = memory = None
    obstacles = tuple(obstacles)
    if riskmap_id is not None:
        stored = await services.riskmaps.get(riskmap_id)
        if stored is None:
            raise RiskMapNotFoundError(riskmap_id)
        risk_map = stored.cost
        memory = None if stored.memory is None else stored.memory.grid
        # Standing hazards the map's frame saw, placed in the world through that frame's camera (the one given).
        obstacles += tuple(Obstacle(*standing.in_world(extrinsics)) for standing in stored.obstacles)
    request = PlanRequest(state, goal[0], goal[1], intrinsics, extrinsics, risk_map, obstacles, config, memory)
    return await services.pool.submit("plan", request, deadline.remaining())
