"""GET /livez, /readyz and /metrics."""

from __future__ import annotations

from fastapi import APIRouter
from fastapi.responses import Response
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest

from service.api.deps import ServicesDep
from service.api.errors import ApiError, error_responses
from service.api.schemas import Live, Ready

router = APIRouter(tags=["health"])

PUBLIC_PATHS = frozenset({"/livez", "/readyz"})
"""Open even when keys are set: orchestrators probe them without a key."""
METRICS_PATH = "/metrics"


@router.get("/livez", operation_id="livez", summary="The process is up", response_model=Live)
async def livez() -> Live:
    return Live(status="ok")


@router.get(
    "/readyz",
    operation_id="readyz",
    summary="Workers loaded and alive, cache reachable",
    response_model=Ready,
    responses=error_responses(503),
)
async def readyz(services: ServicesDep) -> Ready:
    status = services.pool.status()
    cache_ok = await services.store.ping()
    if not services.pool.ready or not cache_ok:
        reasons = [] if services.pool.ready else [f"{status['alive']} of {len(status['workers'])} workers alive"]
        reasons += [] if cache_ok else [f"cache store: {services.store.describe()}"]
        raise ApiError(503, "not_ready", "not ready: " + "; ".join(reasons), None, {"Retry-After": "1"})
    return Ready(
        status="ready",
        workers=status["workers"],
        alive=status["alive"],
        queue_depth=status["queue_depth"],
        cache=services.store.describe(),  # after the ping, so an outage it just noticed is reported
    )


@router.get(
    METRICS_PATH,
    operation_id="metrics",
    summary="Prometheus metrics",
    response_class=Response,
    responses={200: {"content": {"text/plain": {"schema": {"type": "string"}}}}},
)
async def metrics(services: ServicesDep) -> Response:
    return Response(generate_latest(services.metrics.registry), media_type=CONTENT_TYPE_LATEST)
