"""/reason: the reasoner's hazards for a frame and state, cached per scene with single flight."""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass

import numpy as np

from service.backends.base import ReasonedHazard, Reasoning
from service.cache.keys import perceptual_hash
from service.engine import ReasonJob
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
    services: Services, frame: np.ndarray, speed: float, lean: float, scene_id: str | None, deadline: Deadline
) -> ReasonOutcome:
    key = await services.scenes.key_for(
        services.reasoner_model,
        services.prompt_version,
        speed,
        lean,
        scene_id,
        None if scene_id is not None else perceptual_hash(frame),
    )

    async def ask() -> bytes:
        answer = await services.pool.submit("reason", ReasonJob(frame, speed, lean), deadline.remaining())
        return _encode(answer)

    # A degraded answer is served but not cached: the next request tries the reasoner again.
    value, cached = await services.scenes.get_or_compute(key, ask, store_if=lambda data: not _decode(data).degraded)
    return ReasonOutcome(_decode(value), key, cached)
