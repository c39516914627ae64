"""The rider dashboard (clients/dashboard/) at /dashboard/, the default camera it assumes for an uploaded frame,
and the feed a closed loop publishes to it (``aras sim --publish``). The page itself uses only the public API."""

from __future__ import annotations

import math
from importlib.resources import files
from typing import Annotated

from fastapi import APIRouter, FastAPI, Query, Request
from fastapi.responses import RedirectResponse, Response
from pydantic import FiniteFloat

from service.api.dashboard_schemas import DefaultCamera, FeedAck, FeedEntry, FeedLatest, FeedPost, MountOut
from service.api.deps import require_content_type
from service.api.errors import error_responses
from service.api.schemas import Intrinsics, json_response
from service.core.camera import CameraMount, extrinsics_from_mount
from service.core.camera import Intrinsics as CameraIntrinsics
from service.serving.feed import DashboardFeed

router = APIRouter(tags=["dashboard"])

DEFAULT_FOV_DEG = 70.0
"""The simulator's camera, and a common dash-camera field of view."""
PAGES = {
    "index.html": "text/html; charset=utf-8",
    "app.js": "text/javascript; charset=utf-8",
    "style.css": "text/css; charset=utf-8",
}
PAGE_PATHS = frozenset({"/dashboard", "/dashboard/", *(f"/dashboard/{name}" for name in PAGES)})
"""The page and its files, served without a key: they hold no data, and the page asks for the key itself."""
FEED_ROUTE = ("POST", "/dashboard/feed")
"""Publishing to the feed, which takes a feed key (ARAS_FEED_KEYS): what is posted is what the rider sees next."""
Side = Annotated[int, Query(ge=1, le=16384, description="Pixels.")]


def install(app: FastAPI) -> None:
    """Serve the dashboard from ``app``, with a feed of its own."""
    app.state.dashboard_feed = DashboardFeed[FeedPost]()
    app.include_router(router)


def _feed(request: Request) -> DashboardFeed[FeedPost]:
    return request.app.state.dashboard_feed


def _page(name: str) -> Response:
    # Read on each request: a few kB, and an edited page shows on reload without a restart.
    body = files("clients.dashboard").joinpath(name).read_bytes()
    return Response(body, media_type=PAGES[name], headers={"Cache-Control": "no-cache"})


@router.get("/dashboard", include_in_schema=False)
async def dashboard_root() -> RedirectResponse:
    return RedirectResponse("dashboard/")  # relative, so it works behind a path prefix too


@router.get("/dashboard/", include_in_schema=False)
async def dashboard_index() -> Response:
    return _page("index.html")


@router.get("/dashboard/app.js", include_in_schema=False)
async def dashboard_script() -> Response:
    return _page("app.js")


@router.get("/dashboard/style.css", include_in_schema=False)
async def dashboard_style() -> Response:
    return _page("style.css")


@router.get(
    "/dashboard/camera",
    operation_id="dashboard_camera",
    summary="The default camera for a frame of this size: 70° horizontal field of view, the default mount",
    response_model=DefaultCamera,
    responses=error_responses(422),
)
async def default_camera(
    width: Side,
    height: Side,
    lean: Annotated[FiniteFloat, Query(ge=-1.5, le=1.5, description="rad, > 0 leaning left")] = 0.0,
) -> Response:
    intrinsics = CameraIntrinsics.from_fov(width, height, math.radians(DEFAULT_FOV_DEG))
    mount = CameraMount()
    extrinsics = extrinsics_from_mount(mount, 0.0, 0.0, 0.0, lean)
    camera = DefaultCamera(
        width=width,
        height=height,
        horizontal_fov_deg=DEFAULT_FOV_DEG,
        mount=MountOut(height_m=mount.height, pitch_rad=mount.pitch),
        intrinsics=Intrinsics(fx=intrinsics.fx, fy=intrinsics.fy, cx=intrinsics.cx, cy=intrinsics.cy),
        extrinsics=extrinsics.matrix.tolist(),
    )
    return json_response(camera)


@router.post(
    FEED_ROUTE[1],
    operation_id="dashboard_feed_publish",
    summary="Publish a closed-loop step for the dashboard to show (only the latest is kept)",
    response_model=FeedAck,
    responses=error_responses(400, 413, 415, 422),
    dependencies=[require_content_type("application/json")],
)
async def publish(post: FeedPost, request: Request) -> Response:
    return json_response(FeedAck(seq=_feed(request).publish(post)))


@router.get(
    "/dashboard/feed/latest",
    operation_id="dashboard_feed_latest",
    summary="The latest published closed-loop step, if any",
    response_model=FeedLatest,
)
async def latest(request: Request) -> Response:
    feed = _feed(request)
    entry = None if feed.latest is None else FeedEntry(**dict(feed.latest.post), seq=feed.latest.seq)
    return json_response(FeedLatest(published=feed.published, entry=entry))
