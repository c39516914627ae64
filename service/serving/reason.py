"""/reason: the reasoner's hazards for a frame and state, cached per scene with single flight."""

from __future__ import annotations

import asyncio
import json
from dataclasses import asdict, dataclass
from typing import Any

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


async def call_reasoner(
    services: Services, pixels: np.ndarray, speed: float, lean: float, deadline: Deadline
) -> Reasoning:
    """One reasoner call: a model server awaited here, the embedded reasoner on a worker."""
    if services.remote_reasoner is None:
        return await services.pool.submit("reason", ReasonJob(pixels, speed, lean), deadline.remaining())
    try:
        return await asyncio.wait_for(services.remote_reasoner.reason(pixels, speed, lean), deadline.remaining())
    except TimeoutError:
        raise DeadlineExceeded("the reasoner did not answer within the request's deadline") from None


def encode_reasoning(reasoning: Reasoning) -> dict[str, object]:
    return asdict(reasoning)


def decode_reasoning(raw: dict[str, object]) -> Reasoning:
    fields = dict(raw)
    fields["hazards"] = [ReasonedHazard(**hazard) for hazard in raw["hazards"]]  # type: ignore[union-attr]
    return Reasoning(**fields)  # type: ignore[arg-type]


@dataclass(frozen=True)
class Recalled:
    """A reasoner's answer as kept: when it was given (wall-clock seconds, comparable across replicas) and in
    which ride state."""

    reasoning: Reasoning
    answered_at: float
    speed: float
    lean: float

    def as_dict(self) -> dict[str, object]:
        return {
            "reasoning": encode_reasoning(self.reasoning),
            "answered_at": self.answered_at,
            "speed": self.speed,
            "lean": self.lean,
        }

    @classmethod
    def from_dict(cls, raw: dict[str, Any]) -> Recalled:
        return cls(decode_reasoning(raw["reasoning"]), raw["answered_at"], raw["speed"], raw["lean"])

    def encode(self) -> bytes:
        return json.dumps(self.as_dict()).encode()

    @classmethod
    def decode(cls, data: bytes) -> Recalled:
        return cls.from_dict(json.loads(data))


async def any_state_key(services: Services, scene_id: str | None, frame_hash: int | None) -> str:
    """The key of a scene's answer in any ride state, as /riskmap keeps it (service/serving/reasoning.py)."""
    return await services.scenes.key_for(
        services.reasoner_model, services.prompt_version, None, None, scene_id, frame_hash
    )


def _encode(reasoning: Reasoning) -> bytes:
    return json.dumps(encode_reasoning(reasoning)).encode()


def _decode(data: bytes) -> Reasoning:
    return decode_reasoning(json.loads(data))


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
        return _encode(await call_reasoner(services, pixels, speed, lean, deadline))

    # A degraded answer is served but not cached: the next request tries the reasoner again.
    value, cached = await services.scenes.get_or_compute(key, ask, store_if=lambda data: not _decode(data).degraded)
    reasoning = _decode(value)
    if not (cached or reasoning.degraded):  # risk maps of this scene use it too, in whatever state they are made
        recalled = Recalled(reasoning, services.reasoning.clock(), speed, lean).encode()
        await services.store.set(await any_state_key(services, scene_id, frame_hash), recalled, services.scenes.ttl_s)
    return ReasonOutcome(reasoning, key, cached)
