"""/reason: the reasoner's hazards for a frame and state, cached per scene with single flight."""

from __future__ import annotations

import asyncio
import json
from dataclasses import asdict, dataclass

import numpy as np

from service.backends.base import ReasonedHazard, Reasoning
from service.cache.keys import perceptual_hash
from service.engine import ReasonJob
from service.imaging import decode_image
from service.pool import DeadlineExceeded
from service.serving.context import Deadline, Services


@dataclass(frozen=True)
class ReasonOutcome:
    reasoning: Reasoning
    scene_key: str
    cached: bool


def _encode(reasoning: Reasoning) -> bytes:
    return json.dumps(asdict(reasoning)).encode()


def _decode(data: bytes) -> Reasoning:
    raw = json.loads(data)
    raw["hazards"] = [ReasonedHazard(**hazard) for hazard in raw["hazards"]]
    return Reasoning(**raw)


async def reason(
    services: Services,
    image: bytes,
    frame: np.ndarray | None,
    speed: float,
    lean: float,
    scene_id: str | None,
    deadline: Deadline,
) -> ReasonOutcome:
    """``image`` is the upload, already checked (``check_image``); ``frame`` its decoded pixels when the caller has
    them. With a ``scene_id`` a cache hit decodes nothing; without one the frame is decoded for its hash."""
    max_pixels = services.settings.max_image_pixels
    if scene_id is None and frame is None:
        frame = decode_image(image, "image", max_pixels)
    frame_hash = None if scene_id is not None else perceptual_hash(frame)
    key = await services.scenes.key_for(
        services.reasoner_model, services.prompt_version, speed, lean, scene_id, frame_hash
    )

    async def ask() -> bytes:
        pixels = frame if frame is not None else decode_image(image, "image", max_pixels)
        if services.remote_reasoner is not None:
            try:
                remote = services.remote_reasoner.reason(pixels, speed, lean)
                answer = await asyncio.wait_for(remote, deadline.remaining())
            except TimeoutError:
                raise DeadlineExceeded("the reasoner did not answer within the request's deadline") from None
        else:
            answer = await services.pool.submit("reason", ReasonJob(pixels, speed, lean), deadline.remaining())
        return _encode(answer)

    # A degraded answer is served but not cached: the next request tries the reasoner again.
    value, cached = await services.scenes.get_or_compute(key, ask, store_if=lambda data: not _decode(data).degraded)
    return ReasonOutcome(_decode(value), key, cached)
