"""POST /riskmap and GET /riskmap/{riskmap_id}.png."""

from __future__ import annotations

import base64
import json
import time
from dataclasses import asdict
from typing import Annotated, Literal

import cv2
import numpy as np
from fastapi import APIRouter, File, Form, Path, Request, UploadFile
from fastapi.responses import Response
from pydantic import FiniteFloat, TypeAdapter, ValidationError

from service.api.deps import DeadlineDep, ServicesDep, check_form_fields, require_content_type
from service.api.errors import COMMON_ERRORS, ApiError, error_responses
from service.api.routes.reason import ImageFile, Lean, SceneId, Speed
from service.api.schemas import (
    STREAM_ID_MAX_LENGTH,
    STREAM_ID_PATTERN,
    BoundingBox,
    Hazard,
    HazardFactors,
    HazardIn,
    MemoryUsed,
    ReasonUsed,
    RiskmapResponse,
    RoadSurfaceUsed,
    StandingFootprint,
    json_response,
)
from service.backends import road_surface
from service.backends.base import ReasonedHazard, Segment
from service.core.camera import Extrinsics, Intrinsics
from service.core.hazard_memory import MEMORY_HALF_SIZE_M
from service.imaging import (
    DEPTH_ENCODING,
    SEGMENTS_ENCODING,
    decode_depth,
    decode_image,
    decode_segments,
    encode_png16,
    heat_overlay,
)
from service.serving.riskmap import RiskmapAnswer, RiskmapInput, build_riskmap

router = APIRouter(tags=["riskmap"])

FIELDS = frozenset(
    {
        "image",
        "speed",
        "lean",
        "scene_id",
        "stream_id",
        "depth",
        "fx",
        "fy",
        "cx",
        "cy",
        "hazards",
        "mode",
        "png",
        "segments",
        "extrinsics",
    }
)
MAX_HAZARDS = 32
_HAZARDS = TypeAdapter(list[HazardIn])

DepthFile = Annotated[
    UploadFile | None,
    File(description=f"Metric depth of the frame: {DEPTH_ENCODING}. Needs fx, fy, cx, cy."),
]
SegmentsFile = Annotated[
    UploadFile | None,
    File(
        description=f"Bring-your-own segmentation: {SEGMENTS_ENCODING}. Each hazard then carries its id (and "
        "optionally its confidence); the service's segmenter is skipped, and the map fuses these masks."
    ),
]
Focal = Annotated[FiniteFloat | None, Form(gt=0.0, description="Intrinsics in pixels; all four or none.")]
Principal = Annotated[FiniteFloat | None, Form(description="Intrinsics in pixels; all four or none.")]
HazardsField = Annotated[
    str | None,
    Form(
        description="JSON list of hazards as /reason answers them ([{label, risk, reasoning}]): skips the reasoner. "
        "With segments, each also has its label id there and optionally its confidence: [{label, risk, id, "
        "confidence?}]."
    ),
]
ModeField = Annotated[Literal["full", "no-vlm"], Form(description="no-vlm: the paper's ablation, α_vlm = 0.")]
PngField = Annotated[
    bool,
    Form(
        description="false: the JSON answer's png is null. For a client that uses the map only by its riskmap_id "
        "(as /plan does): the service then does not encode it."
    ),
]

StreamId = Annotated[
    str | None,
    Form(
        min_length=1,
        max_length=STREAM_ID_MAX_LENGTH,
        pattern=STREAM_ID_PATTERN,
        description="One camera's stream (a bike): while a new scene's reasoning is pending, the stream's latest "
        "stands in for it.",
    ),
]

ExtrinsicsField = Annotated[
    str | None,
    Form(
        max_length=2048,
        description="The frame's camera pose: T_cw, the 4×4 world→camera rigid transform as /plan takes it, a JSON "
        "list of rows. With stream_id and the intrinsics, the map is fused into the stream's hazard memory on the "
        "ground, which /plan with this riskmap_id reads where the frame has no view.",
    ),
]

PNG_RESPONSE = {"content": {"image/png": {"schema": {"type": "string", "format": "binary"}}}}


def _parse_hazards(text: str | None) -> list[HazardIn] | None:
    if text is None:
        return None
    try:
        hazards = _HAZARDS.validate_json(text, strict=True)
    except ValidationError as error:
        first = error.errors()[0]
        location = ".".join(str(part) for part in first["loc"])
        raise ApiError(
            422, "invalid_hazards", f"hazards{'[' + location + ']' if location else ''}: {first['msg']}", "hazards"
        ) from None
    if len(hazards) > MAX_HAZARDS:
        raise ApiError(422, "too_many_hazards", f"at most {MAX_HAZARDS} hazards", "hazards")
    return hazards


def _reasoned(hazards: list[HazardIn] | None, with_segments: bool) -> list[ReasonedHazard] | None:
    if hazards is None:
        return None
    if not with_segments:
        tagged = next((index for index, h in enumerate(hazards) if h.id is not None or h.confidence is not None), None)
        if tagged is not None:
            message = f"hazards[{tagged}]: id and confidence name pixels of a segments upload, and none was sent"
            raise ApiError(422, "invalid_hazards", message, "hazards")
    return [ReasonedHazard(h.label, h.risk, h.reasoning) for h in hazards]


def _segments(labels: np.ndarray, hazards: list[HazardIn] | None, frame_shape: tuple[int, ...]) -> list[Segment]:
    """One segment per hazard, its mask the pixels of its id; every id in the label image must be named."""
    if hazards is None:
        message = "segments need the hazards field, naming each label id: [{label, risk, id, confidence?}]"
        raise ApiError(422, "missing_hazards", message, "hazards")
    if labels.shape != frame_shape[:2]:
        message = f"segments is {labels.shape[1]}x{labels.shape[0]} but the image is {frame_shape[1]}x{frame_shape[0]}"
        raise ApiError(400, "bad_segments", message, "segments")
    ids: dict[int, HazardIn] = {}
    for index, hazard in enumerate(hazards):
        if hazard.id is None:
            raise ApiError(
                422, "invalid_hazards", f"hazards[{index}]: with segments, every hazard needs an id", "hazards"
            )
        if hazard.id in ids:
            raise ApiError(422, "invalid_hazards", f"hazards[{index}]: id {hazard.id} is given twice", "hazards")
        ids[hazard.id] = hazard
    present = np.flatnonzero(np.bincount(labels.ravel(), minlength=1))
    unknown = [int(i) for i in present if i != 0 and int(i) not in ids]
    if unknown:
        message = f"segments has label id(s) {unknown[:8]} that no hazard names (0 is no hazard)"
        raise ApiError(422, "unknown_segment_ids", message, "segments")
    return [Segment(h.label, labels == h.id, 1.0 if h.confidence is None else h.confidence) for h in hazards]


def _intrinsics(fx: float | None, fy: float | None, cx: float | None, cy: float | None) -> Intrinsics | None:
    given = [value is not None for value in (fx, fy, cx, cy)]
    if not any(given):
        return None
    if not all(given):
        missing = [name for name, there in zip(("fx", "fy", "cx", "cy"), given) if not there]
        raise ApiError(422, "missing_intrinsics", f"give all of fx, fy, cx, cy or none; missing {missing}", missing[0])
    return Intrinsics(fx, fy, cx, cy)  # type: ignore[arg-type]


def _extrinsics(text: str | None, stream_id: str | None, intrinsics: Intrinsics | None) -> Extrinsics | None:
    if text is None:
        return None
    if stream_id is None:
        message = "extrinsics feed a stream's hazard memory: give stream_id"
        raise ApiError(422, "missing_stream_id", message, "stream_id")
    if intrinsics is None:
        raise ApiError(422, "missing_intrinsics", "extrinsics need the intrinsics fx, fy, cx, cy", "fx")
    try:
        matrix = json.loads(text)
    except ValueError:
        message = "extrinsics: not JSON (a list of 4 rows of 4 numbers)"
        raise ApiError(422, "invalid_extrinsics", message, "extrinsics") from None
    if not (isinstance(matrix, list) and all(isinstance(row, list) for row in matrix)):
        raise ApiError(422, "invalid_extrinsics", "extrinsics: must be a list of 4 rows of 4 numbers", "extrinsics")
    if any(isinstance(value, bool) or not isinstance(value, int | float) for row in matrix for value in row):
        raise ApiError(422, "invalid_extrinsics", "extrinsics: every entry must be a number", "extrinsics")
    return Extrinsics(matrix)  # checks shape, finiteness and rigidity, naming the field


def _response(answer: RiskmapAnswer, segmenter: str, with_png: bool, started: float) -> RiskmapResponse:
    outcome, summary = answer.outcome, answer.reason
    height, width = outcome.cost.shape
    factors = [
        HazardFactors(
            label=h.label,
            vlm_score=h.vlm_score,
            area_ratio=h.area_ratio,
            area_score=h.area_score,
            confidence_score=h.confidence_score,
            depth_m=h.depth_m,
            depth_status=status,
            depth_score=h.depth_score,
            total=h.total,
            pixels=h.pixels,
            bbox=None
            if h.bbox is None
            else BoundingBox(u_min=h.bbox[0], v_min=h.bbox[1], u_max=h.bbox[2], v_max=h.bbox[3]),
        )
        for h, status in zip(outcome.hazards, outcome.depth_status)
    ]
    return RiskmapResponse(
        riskmap_id=answer.riskmap_id,
        width=width,
        height=height,
        max_cost=outcome.max_cost,
        png=base64.b64encode(encode_png16(outcome.cost, outcome.max_cost)).decode() if with_png else None,
        mode=answer.mode,
        segmenter=segmenter,
        hazards=factors,
        obstacles=[StandingFootprint(**asdict(obstacle)) for obstacle in outcome.obstacles],
        road=None
        if outcome.road is None
        else RoadSurfaceUsed(
            source=road_surface.SOURCE,
            seen=outcome.road.seen,
            off_road_ratio=outcome.road.ratio,
            off_road_cost=outcome.road.cost,
        ),
        reason=ReasonUsed(
            source=summary.source,
            model=summary.model,
            scene_key=summary.scene_key,
            cached=summary.cached,
            degraded=summary.degraded,
            age_ms=summary.age_ms,
            pending=summary.pending,
            weight=summary.weight,
            hazards=Hazard.listed(summary.hazards),
            unlocalized=outcome.unlocalized,
        ),
        memory=None
        if answer.outcome.memory is None or answer.stream_id is None
        else MemoryUsed(
            stream_id=answer.stream_id,
            frames=answer.outcome.memory.frames,
            origin_x=answer.outcome.memory.grid.origin[0],
            origin_y=answer.outcome.memory.grid.origin[1],
            resolution_m=answer.outcome.memory.grid.resolution,
            size_m=2 * MEMORY_HALF_SIZE_M,
        ),
        latency_ms=(time.perf_counter() - started) * 1e3,
    )


@router.post(
    "/riskmap",
    operation_id="riskmap",
    summary="The per-pixel risk map of a frame",
    response_model=RiskmapResponse,
    responses={200: PNG_RESPONSE, **error_responses(400, *COMMON_ERRORS)},
    dependencies=[require_content_type("multipart/form-data")],
)
async def post_riskmap(
    request: Request,
    services: ServicesDep,
    deadline: DeadlineDep,
    image: ImageFile,
    speed: Speed,
    lean: Lean = 0.0,
    scene_id: SceneId = None,
    depth: DepthFile = None,
    fx: Focal = None,
    fy: Focal = None,
    cx: Principal = None,
    cy: Principal = None,
    hazards: HazardsField = None,
    mode: ModeField = "full",
    png: PngField = True,
    segments: SegmentsFile = None,
    stream_id: StreamId = None,
    extrinsics: ExtrinsicsField = None,
) -> Response:
    started = time.perf_counter()
    await check_form_fields(request, FIELDS)
    settings = services.settings
    data = await image.read()
    frame = decode_image(data, "image", settings.max_image_pixels)
    intrinsics = _intrinsics(fx, fy, cx, cy)
    pose = _extrinsics(extrinsics, stream_id, intrinsics)
    depth_map = None
    if depth is not None and settings.depth != "none":
        if intrinsics is None:
            raise ApiError(422, "missing_intrinsics", "a depth image needs the intrinsics fx, fy, cx, cy", "fx")
        depth_map = decode_depth(await depth.read(), "depth", settings.max_image_pixels)
        if depth_map.shape != frame.shape[:2]:
            raise ApiError(
                400,
                "bad_depth",
                f"depth is {depth_map.shape[1]}x{depth_map.shape[0]} but the image is "
                f"{frame.shape[1]}x{frame.shape[0]}",
                "depth",
            )
    parsed = _parse_hazards(hazards)
    given = _reasoned(parsed, segments is not None)
    masks = None
    if segments is not None:
        masks = _segments(
            decode_segments(await segments.read(), "segments", settings.max_image_pixels), parsed, frame.shape
        )
    request_input = RiskmapInput(
        data, frame, speed, lean, scene_id, depth_map, intrinsics, given, mode, masks, stream_id, pose
    )
    answer = await build_riskmap(services, request_input, deadline)
    if "image/png" in request.headers.get("accept", ""):
        raw = encode_png16(answer.outcome.cost, answer.outcome.max_cost)
        headers = {"X-Riskmap-Id": answer.riskmap_id, "X-Max-Cost": repr(answer.outcome.max_cost)}
        return Response(raw, media_type="image/png", headers=headers)
    segmenter = services.segmenter_name if masks is None else "request"
    return json_response(_response(answer, segmenter, png, started))


@router.get(
    "/riskmap/{riskmap_id}.png",
    operation_id="riskmap_view",
    summary="A colour heat view of a stored risk map over its frame, for people",
    response_class=Response,
    responses={200: PNG_RESPONSE, **error_responses(404)},
)
async def get_riskmap_view(
    services: ServicesDep,
    riskmap_id: Annotated[str, Path(min_length=1, max_length=64, description="From a /riskmap answer.")],
) -> Response:
    stored = await services.riskmaps.get(riskmap_id)
    if stored is None:
        raise ApiError(
            404,
            "riskmap_not_found",
            f"risk map {riskmap_id!r} not found: it may have expired (risk maps "
            f"live ARAS_RISKMAP_TTL_S = {services.settings.riskmap_ttl_s:g} s)",
            "riskmap_id",
        )
    frame = cv2.imdecode(np.frombuffer(stored.frame_image, np.uint8), cv2.IMREAD_COLOR)
    return Response(heat_overlay(frame, stored.cost, stored.max_cost), media_type="image/png")
