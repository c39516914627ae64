"""/plan: the request turned into the core's PlanRequest, its risk map fetched by id, planned in a batch; the
corridor it follows kept for its stream."""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import replace

import numpy as np

from service.core.camera import Extrinsics, Intrinsics
from service.core.planner import BikeState, Obstacle, PlannerConfig, PlanRequest, PlanResult
from service.serving.context import Deadline, Services


class RiskMapNotFoundError(LookupError):
    pass


DEFAULT_CONFIG = PlannerConfig()
CORRIDOR_TTL_S = 5.0
"""How long a stream's corridor is kept without a plan that follows it: a stream silent for longer starts afresh."""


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
    route: Sequence[tuple[float, float]] | None = None,
    stream_id: str | None = None,
) -> PlanResult:
    """``stream_id``: the stream whose corridor (in the store, ``corridor:<stream_id>``) the plan keeps to, and which
    keeps the corridor it follows for the stream's next request."""
    risk_map = memory = None
    committed = None
    row_scale = 1.0
    obstacles = tuple(obstacles)
    if riskmap_id is not None:
        stored = await services.riskmaps.get(riskmap_id)
        if stored is None:
            raise RiskMapNotFoundError(riskmap_id)
        risk_map, row_scale = stored.cost, stored.row_scale
        memory = None if stored.memory is None else stored.memory.grid
        # Standing hazards the map's frame saw, placed in the world through that frame's camera (the one given).
        obstacles += tuple(Obstacle(*standing.in_world(extrinsics)) for standing in stored.obstacles)
        if stream_id is not None and services.settings.corridor:  # off, no plan reads or keeps a corridor
            committed = _committed(await services.store.get(_corridor_key(stream_id)))
    request = PlanRequest(
        state,
        goal[0],
        goal[1],
        intrinsics,
        extrinsics,
        risk_map,
        obstacles,
        config,
        memory=memory,
        route=route,
        committed=committed,
        row_scale=row_scale,
    )
    result = await services.pool.submit("plan", request, deadline.remaining())
    if stream_id is not None and result.corridor is not None:
        points = np.round(result.corridor.corridor.points, 3).tolist()
        await services.store.set(_corridor_key(stream_id), json.dumps(points).encode(), CORRIDOR_TTL_S)
    return result


def _committed(record: bytes | None) -> np.ndarray | None:
    """The kept centreline, (P, 2); None where there is none or the record does not read as one (another version
    of the service wrote it): the stream then starts afresh."""
    if record is None:
        return None
    try:
        points = np.asarray(json.loads(record), dtype=np.float64).reshape(-1, 2)
    except (ValueError, TypeError):
        return None
    return points if len(points) >= 2 and np.isfinite(points).all() else None


def _corridor_key(stream_id: str) -> str:
    return "corridor:" + stream_id
