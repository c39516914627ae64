"""POST /reason."""

from __future__ import annotations

import time
from typing import Annotated

from fastapi import APIRouter, File, Form, Request, UploadFile
from fastapi.responses import Response
from pydantic import FiniteFloat

from service.api.deps import DeadlineDep, ServicesDep, check_form_fields, require_content_type
from service.api.errors import COMMON_ERRORS, error_responses
from service.api.schemas import Hazard, ReasonResponse, json_response
from service.imaging import check_image
from service.serving.reason import reason

router = APIRouter(tags=["reason"])

FIELDS = frozenset({"image", "speed", "lean", "scene_id"})

ImageFile = Annotated[UploadFile, File(description="The front camera frame, JPEG or PNG.")]
Speed = Annotated[FiniteFloat, Form(ge=0.0, le=100.0, description="Speed v, m/s.")]
Lean = Annotated[FiniteFloat, Form(ge=-1.5, le=1.5, description="Lean φ, rad, > 0 leaning left.")]
SceneId = Annotated[
    str | None,
    Form(
        min_length=1,
        max_length=128,
        description="The client's scene id; without it frames are matched by a perceptual hash.",
    ),
]


@router.post(
    "/reason",
    operation_id="reason",
    summary="Hazards in the frame with their contextual risk, cached per scene",
    response_model=ReasonResponse,
    responses=error_responses(400, *COMMON_ERRORS),
    dependencies=[require_content_type("multipart/form-data")],
)
async def post_reason(
    request: Request,
    services: ServicesDep,
    deadline: DeadlineDep,
    image: ImageFile,
    speed: Speed,
    lean: Lean = 0.0,
    scene_id: SceneId = None,
) -> Response:
    started = time.perf_counter()
    await check_form_fields(request, FIELDS)
    data = await image.read()
    check_image(data, "image", services.settings.max_image_pixels)
    outcome = await reason(services, data, None, speed, lean, scene_id, deadline)
    reasoning = outcome.reasoning
    return json_response(
        ReasonResponse(
            scene_key=outcome.scene_key,
            cached=outcome.cached,
            model=services.reasoner_model,
            prompt_version=services.prompt_version,
            degraded=reasoning.degraded,
            degraded_reason=reasoning.degraded_reason,
            hazards=Hazard.listed(reasoning.hazards),
            summary=reasoning.summary,
            latency_ms=(time.perf_counter() - started) * 1e3,
        )
    )
