"""Request and response models of the HTTP contract (docs/DESIGN.md §4). Requests are strict: a JSON ``false`` is not
the number 0, numbers must be finite, and unknown fields are refused so that typos never pass silently."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Annotated, Literal

from fastapi.responses import Response
from pydantic import BaseModel, ConfigDict, Field, FiniteFloat, create_model

from service.backends.base import ReasonedHazard
from service.core.critics import DEFAULT_CRITICS
from service.core.planner import MAX_ROUTE_POINTS, PLANNER_BOUNDS

MAX_OBSTACLES = 64
STREAM_ID_PATTERN = r"^[A-Za-z0-9._:-]+$"
STREAM_ID_MAX_LENGTH = 64


class StrictModel(BaseModel):
    model_config = ConfigDict(strict=True, extra="forbid")


class ResponseModel(BaseModel):
    model_config = ConfigDict(extra="forbid")


# ---- shared -----------------------------------------------------------------------------------------------------


class Intrinsics(StrictModel):
    fx: FiniteFloat = Field(gt=0.0, description="Focal length in pixels.")
    fy: FiniteFloat = Field(gt=0.0)
    cx: FiniteFloat
    cy: FiniteFloat


class HazardIn(StrictModel):
    """A hazard as a reasoner named it: what /reason answers, and what /riskmap accepts to skip the reasoner."""

    label: str = Field(min_length=1, max_length=80)
    risk: FiniteFloat = Field(ge=0.0, le=1.0, description="Contextual risk c_vlm in [0, 1].")
    reasoning: str = Field("", max_length=4000)
    id: int | None = Field(
        None, ge=1, le=65535, description="/riskmap with segments: the label id of this hazard's pixels there."
    )
    confidence: FiniteFloat | None = Field(
        None, ge=0.0, le=1.0, description="/riskmap with segments: the detection confidence p_i (default 1)."
    )


class Hazard(ResponseModel):
    label: str
    risk: float
    reasoning: str

    @classmethod
    def listed(cls, hazards: Sequence[ReasonedHazard]) -> list[Hazard]:
        return [cls(label=h.label, risk=h.risk, reasoning=h.reasoning) for h in hazards]


# ---- /reason ----------------------------------------------------------------------------------------------------


class ReasonResponse(ResponseModel):
    scene_key: str
    cached: bool
    model: str
    prompt_version: str
    degraded: bool
    degraded_reason: str | None
    hazards: list[Hazard]
    summary: str
    latency_ms: float


# ---- /riskmap ---------------------------------------------------------------------------------------------------


class BoundingBox(ResponseModel):
    u_min: int
    v_min: int
    u_max: int
    v_max: int


class HazardFactors(ResponseModel):
    """One segmented hazard's cost: C = α_vlm·vlm_score + α_area·area_score + α_conf·confidence_score +
    α_depth·depth_score, clipped to [0, max_cost]."""

    label: str
    vlm_score: float
    area_ratio: float
    area_score: float
    confidence_score: float
    depth_m: float | None = Field(description="Depth below the fitted road plane; null when unknown.")
    depth_status: str
    depth_score: float
    total: float
    pixels: int
    bbox: BoundingBox | None


class ReasonUsed(ResponseModel):
    source: Literal["reasoner", "stream", "vocabulary", "request", "none"]
    """``reasoner``: this scene's answer (cached, or back within ARAS_REASON_WAIT_MS); ``stream``: the stream's
    latest answer, while this scene's is pending; ``vocabulary``: no answer yet (or the reasoner failed), the known
    hazards without a contextual term; ``request``: the hazards field; ``none``: mode no-vlm, no reasoning."""
    model: str | None
    scene_key: str | None
    cached: bool
    degraded: bool
    age_ms: float | None = Field(description="How old the answer used is, from when the reasoner gave it.")
    pending: bool = Field(description="A reasoner call for this scene is in flight; this map did not wait for it.")
    weight: float = Field(
        description="The share of the contextual term the map used: 1 up to ARAS_REASON_FRESH_S of age, then halving "
        "every ARAS_REASON_HALF_LIFE_S, 0 past ARAS_REASON_MAX_AGE_S, without an answer or in mode no-vlm."
    )
    hazards: list[Hazard]
    unlocalized: list[str]
    """Labels the segmenter found no region for: they are not on the map."""


class StandingFootprint(ResponseModel):
    """A hazard that stands above the road (a cone, a sign), located from depth. /plan with this riskmap_id
    treats it as an obstacle."""

    label: str
    x: float = Field(description="camera frame, metres: x right, y down, z forward; on the road plane")
    y: float
    z: float
    radius: float = Field(description="metres")


class RoadSurfaceUsed(ResponseModel):
    """Where the map says the road ends (ARAS_ROAD_SURFACE): every pixel marked off the road surface costs at least
    ``off_road_cost``."""

    source: str = Field(description="How the road was found: classical-cv (a colour rule, not a learned model).")
    seen: bool = Field(description="Whether a road was seen just ahead of the bike; if not, nothing is marked.")
    off_road_ratio: float = Field(description="Share of the frame's pixels marked off the road surface.")
    off_road_cost: float


class MemoryUsed(ResponseModel):
    """The stream's hazard memory this map was fused into (service/core/hazard_memory.py); /plan with this
    riskmap_id reads it beside the frame's map, so hazards that left the view are still planned around."""

    stream_id: str
    frames: int = Field(description="Frames fused into it, this one included.")
    origin_x: float = Field(description="World x of the grid's first cell, metres.")
    origin_y: float
    resolution_m: float
    size_m: float = Field(description="The grid's side: it is centred on the camera and axis-aligned in the world.")


class RiskmapResponse(ResponseModel):
    riskmap_id: str
    width: int
    height: int
    max_cost: float
    png: str | None = Field(
        description="Base64 16-bit grayscale PNG; cost = value / 65535 · max_cost. null where the request said "
        "png=false."
    )
    mode: Literal["full", "no-vlm"]
    segmenter: str
    hazards: list[HazardFactors]
    obstacles: list[StandingFootprint]
    road: RoadSurfaceUsed | None = Field(description="null when ARAS_ROAD_SURFACE=none: the road is not looked for.")
    reason: ReasonUsed
    memory: MemoryUsed | None = Field(description="null without stream_id and extrinsics: no memory is kept.")
    latency_ms: float


# ---- /plan ------------------------------------------------------------------------------------------------------


class State(StrictModel):
    x: FiniteFloat
    y: FiniteFloat
    yaw: FiniteFloat = Field(description="rad, counter-clockwise from world x")
    v: FiniteFloat = Field(ge=0.0, description="m/s")
    steer: FiniteFloat = Field(gt=-1.5707963, lt=1.5707963, description="rad, > 0 turns left")
    lean: FiniteFloat | None = Field(None, description="measured lean, rad, > 0 leaning left")
    steer_rate: FiniteFloat | None = Field(
        None,
        ge=-10.0,
        le=10.0,
        description="rad/s being applied now (the last recommendation); when given, reversing it costs",
    )


class Goal(StrictModel):
    x: FiniteFloat
    y: FiniteFloat


class Obstacle(StrictModel):
    x: FiniteFloat
    y: FiniteFloat
    radius: FiniteFloat = Field(gt=0.0)


class RoutePoint(StrictModel):
    x: FiniteFloat
    y: FiniteFloat


def _within(name: str):
    bound = PLANNER_BOUNDS[name]
    return Field(None, ge=bound.low, le=bound.high)


# One field per registered critic (service/core/critics.py), named and defaulted there.
Weights = create_model(
    "Weights",
    __base__=StrictModel,
    **{
        critic.name: (
            FiniteFloat | None,
            Field(None, ge=0.0, le=1e4, description=f"β_{critic.name}; default {critic.default_weight:g}"),
        )
        for critic in DEFAULT_CRITICS
    },
)


class PlannerOverrides(StrictModel):
    """Per-request planner settings, each within the bounds shown; absent fields keep the defaults."""

    horizon_s: FiniteFloat | None = _within("horizon_s")
    dt: FiniteFloat | None = _within("dt")
    accel_samples: int | None = _within("accel_samples")
    steer_rate_samples: int | None = _within("steer_rate_samples")
    random_samples: int | None = _within("random_samples")
    lateral_samples: int | None = _within("lateral_samples")
    longitudinal_samples: int | None = _within("longitudinal_samples")
    margin_m: FiniteFloat | None = _within("margin_m")
    steer_pulse_s: FiniteFloat | None = _within("steer_pulse_s")
    desired_speed: FiniteFloat | None = _within("desired_speed")
    obstacle_influence_m: FiniteFloat | None = _within("obstacle_influence_m")
    seed: int | None = _within("seed")
    sight_speed: bool | None = Field(
        None,
        description="With a riskmap_id, hold the speed to the one from which the bike stops within the range the map "
        "resolves (sight_limit in the answer); default true. Plain DWA is never held.",
    )
    weights: Weights | None = None


Row = Annotated[list[FiniteFloat], Field(min_length=4, max_length=4)]


class PlanBody(StrictModel):
    state: State
    goal: Goal
    intrinsics: Intrinsics
    extrinsics: Annotated[list[Row], Field(min_length=4, max_length=4)] = Field(
        description="T_cw, the 4×4 world→camera rigid transform, row-major."
    )
    riskmap_id: str | None = Field(None, min_length=1, max_length=64, description="Absent: the plain DWA baseline.")
    obstacles: list[Obstacle] = Field(default_factory=list, max_length=MAX_OBSTACLES)
    planner: PlannerOverrides | None = None
    trajectory: bool = Field(
        True,
        description="false: the answer's trajectory and corridor points are [] (most of its JSON), for a client that "
        "acts on (a, δ̇) only.",
    )
    route: list[RoutePoint] | None = Field(
        None,
        min_length=2,
        max_length=MAX_ROUTE_POINTS,
        description="World points in order, from about the bike on: the road's centre line or the rider's intended "
        "line ahead (a navigation unit's route). With a riskmap_id, the corridor search measures its lateral offsets "
        "from this line, so the corridor bends with the road; absent, from the straight line from the bike to the "
        "goal. The corridor's horizon ends where the line does.",
    )
    stream_id: str | None = Field(
        None,
        min_length=1,
        max_length=STREAM_ID_MAX_LENGTH,
        pattern=STREAM_ID_PATTERN,
        description="One bike's stream of plans (as /riskmap's): the corridor chosen is kept for the stream's next "
        "request, which follows it unless a clearly cheaper one appears or it becomes infeasible.",
    )


class TrajectoryPoint(ResponseModel):
    x: float
    y: float
    yaw: float
    v: float
    steer: float
    lean: float


class CorridorPoint(ResponseModel):
    x: float
    y: float


class CorridorUsed(ResponseModel):
    """The way through that the plan follows (service/core/corridor.py)."""

    points: list[CorridorPoint] = Field(
        description="Its centreline in the world, 1 m apart along the reference line from the bike's station to the "
        "horizon; [] where the request said trajectory=false."
    )
    cost: float = Field(
        description="Risk under the footprint along it plus its prices for leaving the line and swerving."
    )
    committed: bool = Field(description="Kept for the request's stream_id: its next request compares with it.")
    reason: Literal["none", "kept", "new", "old infeasible"] = Field(
        description="none: the stream had no corridor (or no stream_id was given); kept: the stream's corridor, no "
        "clearly cheaper one found; new: a clearly cheaper one replaces it; old infeasible: the stream's ran into a "
        "standing obstacle, lay behind the bike, or touched a hazard where a clear way was found."
    )


PlanCost = create_model(
    "PlanCost", __base__=ResponseModel, total=(float, ...), **{critic.name: (float, ...) for critic in DEFAULT_CRITICS}
)
"""``total`` and one field per registered critic."""


class SightLimitUsed(ResponseModel):
    """How far ahead the map resolves a hazard 1 m long, and the speed from which the bike stops within that
    (service/core/sight.py)."""

    range_m: float
    speed: float = Field(description="m/s.")
    limits: bool = Field(description="Whether it is below the desired speed, so that the plan holds the bike to it.")


class PlanResponse(ResponseModel):
    a: float = Field(description="Recommended acceleration, m/s².")
    delta_dot: float = Field(description="Recommended steering rate, rad/s (> 0 steers left).")
    cost: PlanCost
    """Each critic's weighted contribution; they add up to total."""
    terms: PlanCost
    """Each critic's unweighted value (terms.total repeats cost.total)."""
    trajectory: list[TrajectoryPoint]
    feasible: bool
    feasible_rollouts: int
    rollouts: int
    message: str
    riskmap_id: str | None
    corridor: CorridorUsed | None = Field(
        None,
        description="null without a riskmap_id (plain DWA) or where standing obstacles close every way (the goal then "
        "pulls, as in plain DWA).",
    )
    sight_limit: SightLimitUsed | None = Field(
        None, description="null without a riskmap_id (plain DWA) or with planner.sight_speed false."
    )
    latency_ms: float


# ---- health -----------------------------------------------------------------------------------------------------


class Live(ResponseModel):
    status: Literal["ok"]


class Ready(ResponseModel):
    status: Literal["ready", "not-ready"]
    workers: list[dict[str, object]]
    alive: int
    queue_depth: int
    cache: str


def json_response(model: BaseModel) -> Response:
    """The model serialized once. Returning the model itself would make FastAPI validate it again against the
    route's response_model, which stays declared for the OpenAPI document."""
    return Response(model.model_dump_json(), media_type="application/json")
