"""Models of the dashboard's endpoints: the default camera, and the feed a closed loop publishes for people to
watch. Posts are strict like every request (service/api/schemas.py) and bounded field by field, so one stored
entry stays small whatever the body limit is."""

from __future__ import annotations

from typing import Annotated

from pydantic import Field, FiniteFloat

from service.api.schemas import HazardIn, Intrinsics, ResponseModel, Row, State, StrictModel

MAX_FEED_HAZARDS = 32
MAX_TRAJECTORY_POINTS = 512
MAX_FRAME_BASE64 = 2_000_000
"""About 1.5 MB of JPEG: a 640×360 frame is some 40 kB."""

Matrix4 = Annotated[list[Row], Field(min_length=4, max_length=4)]


class MountOut(ResponseModel):
    height_m: float
    pitch_rad: float


class DefaultCamera(ResponseModel):
    """The camera the dashboard assumes for an uploaded frame that comes without one."""

    width: int
    height: int
    horizontal_fov_deg: float
    mount: MountOut
    intrinsics: Intrinsics
    extrinsics: list[list[float]] = Field(description="T_cw of the bike at the world origin, facing +x.")


class FeedPoint(StrictModel):
    x: FiniteFloat
    y: FiniteFloat


class FeedPlan(StrictModel):
    """The part of a /plan answer the dashboard shows."""

    a: FiniteFloat
    delta_dot: FiniteFloat
    trajectory: list[FeedPoint] = Field(max_length=MAX_TRAJECTORY_POINTS, description="World x, y, metres.")
    feasible: bool
    message: str = Field("", max_length=500)


class FeedFactors(StrictModel):
    """One hazard's factor breakdown as /riskmap answers it."""

    label: str = Field(min_length=1, max_length=80)
    total: FiniteFloat
    vlm_score: FiniteFloat
    area_score: FiniteFloat
    confidence_score: FiniteFloat
    depth_m: FiniteFloat | None = None


class FeedReason(StrictModel):
    """The reasoning /riskmap used: its model, whether cached or degraded, and the reasoner's words."""

    model: str | None = Field(None, max_length=200)
    cached: bool
    degraded: bool
    hazards: list[HazardIn] = Field(default_factory=list, max_length=MAX_FEED_HAZARDS)


class FeedRoad(StrictModel):
    """What the risk map marked off the road surface (the /riskmap answer's ``road``)."""

    source: str = Field(min_length=1, max_length=64)
    seen: bool
    off_road_ratio: FiniteFloat = Field(ge=0.0, le=1.0)
    off_road_cost: FiniteFloat = Field(ge=0.0)


class FeedPost(StrictModel):
    """One control step of a closed loop, as a publisher posts it (``aras sim --publish``)."""

    run: str = Field(min_length=1, max_length=120, description="Which trial this step belongs to.")
    step: int = Field(ge=0, le=10**9)
    state: State
    intrinsics: Intrinsics
    extrinsics: Matrix4 = Field(description="T_cw of the frame shown: the one the risk map was made from.")
    riskmap_id: str | None = Field(
        None, min_length=1, max_length=64, description="The map the plan used; its heat view is the frame shown."
    )
    frame_jpeg: str | None = Field(
        None,
        max_length=MAX_FRAME_BASE64,
        pattern=r"^[A-Za-z0-9+/]*={0,2}$",
        description="Base64 JPEG of the frame, for a step without a risk map (plain DWA).",
    )
    plan: FeedPlan
    hazards: list[FeedFactors] = Field(default_factory=list, max_length=MAX_FEED_HAZARDS)
    reason: FeedReason | None = None
    road: FeedRoad | None = Field(None, description="None without a risk map, or with the road surface not looked for.")


class FeedEntry(FeedPost):
    seq: int = Field(description="1 for the first post this process received, then counting up.")


class FeedAck(ResponseModel):
    seq: int


class FeedLatest(ResponseModel):
    published: int = Field(description="Posts received since the process started.")
    entry: FeedEntry | None = Field(description="The latest post; null before the first.")
