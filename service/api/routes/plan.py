"""POST /plan."""

from __future__ import annotations

import time
from dataclasses import asdict

from fastapi import APIRouter
from fastapi.responses import Response

from service.api.deps import DeadlineDep, ServicesDep, require_content_type
from service.api.errors import COMMON_ERRORS, ApiError, error_responses
from service.api.schemas import (
    CorridorPoint,
    CorridorUsed,
    PlanBody,
    PlanCost,
    PlanResponse,
    SightLimitUsed,
    TrajectoryPoint,
    json_response,
)
from service.core.camera import Extrinsics, Intrinsics
from service.core.planner import BikeState, Obstacle, PlanResult
from service.serving.plan import RiskMapNotFoundError, plan, planner_config

router = APIRouter(tags=["plan"])


@router.post(
    "/plan",
    operation_id="plan",
    summary="The recommended (a, δ̇): risk-aware DWA with a riskmap_id, plain DWA without",
    response_model=PlanResponse,
    responses=error_responses(400, 404, *COMMON_ERRORS),
    dependencies=[require_content_type("application/json")],
)
async def post_plan(body: PlanBody, services: ServicesDep, deadline: DeadlineDep) -> Response:
    started = time.perf_counter()
    overrides = body.planner.model_dump(exclude_none=True, exclude={"weights"}) if body.planner else {}
    weights = body.planner.weights.model_dump(exclude_none=True) if body.planner and body.planner.weights else {}
    try:
        result = await plan(
            services,
            BikeState(**body.state.model_dump()),
            (body.goal.x, body.goal.y),
            Intrinsics(**body.intrinsics.model_dump()),
            Extrinsics(body.extrinsics),
            body.riskmap_id,
            [Obstacle(**o.model_dump()) for o in body.obstacles],
            planner_config(overrides, weights),
            deadline,
            None if body.route is None else [(point.x, point.y) for point in body.route],
            body.stream_id,
        )
    except RiskMapNotFoundError:
        raise ApiError(
            404,
            "riskmap_not_found",
            f"risk map {body.riskmap_id!r} not found: it may have expired (risk maps live ARAS_RISKMAP_TTL_S = "
            f"{services.settings.riskmap_ttl_s:g} s); post the frame to /riskmap again",
            "riskmap_id",
        ) from None
    latency_ms = (time.perf_counter() - started) * 1e3
    return json_response(
        plan_response(result, body.riskmap_id, body.trajectory, latency_ms, body.stream_id is not None)
    )


def plan_response(
    result: PlanResult, riskmap_id: str | None, trajectory: bool, latency_ms: float, streamed: bool = False
) -> PlanResponse:
    """``trajectory`` False leaves the trajectory and the corridor's points out; ``streamed``: the request named a
    stream, which keeps the corridor."""
    points = [TrajectoryPoint(x=p.x, y=p.y, yaw=p.yaw, v=p.v, steer=p.steer, lean=p.lean) for p in result.trajectory]
    corridor = None
    if result.corridor is not None:
        line = result.corridor.corridor.points.tolist() if trajectory else []
        corridor = CorridorUsed(
            points=[CorridorPoint(x=x, y=y) for x, y in line],
            cost=result.corridor.corridor.cost,
            committed=streamed,
            reason=result.corridor.reason,
        )
    return PlanResponse(
        a=result.accel,
        delta_dot=result.steer_rate,
        cost=PlanCost(**result.cost),
        terms=PlanCost(total=result.cost["total"], **result.terms),
        trajectory=points if trajectory else [],  # false: nothing to encode
        feasible=result.feasible,
        feasible_rollouts=result.feasible_rollouts,
        rollouts=result.rollouts,
        message=result.message,
        riskmap_id=riskmap_id,
        corridor=corridor,
        sight_limit=None if result.sight is None else SightLimitUsed(**asdict(result.sight)),
        latency_ms=latency_ms,
    )
