"""/riskmap: hazards (asked, cached, or given) → segments → depth → the fused cost map, stored by id for /plan."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Literal

import numpy as np

from service.backends.base import ReasonedHazard, Segment
from service.cache.riskmaps import StoredRiskMap
from service.core.camera import Extrinsics, Intrinsics
from service.core.fusion import FusionWeights
from service.engine import LabelledRisk, MemoryUpdate, RiskmapJob, RiskmapOutcome
from service.serving.context import Deadline, Services

Mode = Literal["full", "no-vlm"]

DEFAULT_VOCABULARY = ("pothole", "puddle", "gravel", "traffic cone")
"""The hazards the system knows. Mode no-vlm segments just these; mode full segments them too, beside whatever the
reasoner names, so that a hazard the reasoner missed (too far, too small for it) is still on the map, priced
without the contextual term. The reasoner adds labels and context; it never takes a known hazard off the map."""


@dataclass(frozen=True)
class ReasonSummary:
    source: Literal["reasoner", "stream", "vocabulary", "request", "none"]
    model: str | None
    scene_key: str | None
    cached: bool
    degraded: bool
    hazards: list[ReasonedHazard]
    weight: float = 1.0
    """The share of the contextual term the map gave these hazards' risk (service/core/context.py)."""
    age_ms: float | None = None
    pending: bool = False


@dataclass(frozen=True)
class RiskmapAnswer:
    riskmap_id: str
    outcome: RiskmapOutcome
    reason: ReasonSummary
    mode: Mode
    stream_id: str | None = None


@dataclass(frozen=True)
class RiskmapInput:
    image: bytes
    """The upload, for the cache key."""
    frame: np.ndarray
    speed: float
    lean: float
    scene_id: str | None
    depth: np.ndarray | None
    intrinsics: Intrinsics | None
    given: Sequence[ReasonedHazard] | None
    """Hazards from the request (an earlier /reason answer): the reasoner is skipped."""
    mode: Mode
    segments: Sequence[Segment] | None = None
    """The client's own masks, one per given hazard in its order: the segmenter is skipped."""
    stream_id: str | None = None
    """The client's stream (one bike's camera): its latest reasoning stands in while a scene's is pending."""
    extrinsics: Extrinsics | None = None
    """The frame's camera pose: with ``stream_id`` and the intrinsics, the map is fused into the stream's memory."""


def _vocabulary(why: str) -> list[ReasonedHazard]:
    return [ReasonedHazard(label, 0.0, why) for label in DEFAULT_VOCABULARY]


async def _hazards_to_map(services: Services, request: RiskmapInput) -> ReasonSummary:
    if request.given is not None:
        weight = 0.0 if request.mode == "no-vlm" else 1.0
        return ReasonSummary("request", None, None, False, False, list(request.given), weight)
    if request.mode == "no-vlm":
        return ReasonSummary("none", None, None, False, False, _vocabulary("no reasoning (mode no-vlm)"), 0.0)
    context = await services.reasoning.context(
        services, request.image, request.frame, request.speed, request.lean, request.scene_id, request.stream_id
    )
    # Without reasoning (none yet, or a failed reasoner) the map carries on as the w/o-VLM ablation does, over
    # the known hazards.
    why = "reasoner degraded" if context.degraded else "reasoning pending" if context.pending else "no reasoning"
    hazards = context.hazards if context.source != "vocabulary" else _vocabulary(why)
    return ReasonSummary(
        context.source,
        services.reasoner_model,
        context.scene_key,
        context.cached,
        context.degraded,
        hazards,
        context.weight,
        context.age_ms,
        context.pending,
    )


async def build_riskmap(services: Services, request: RiskmapInput, deadline: Deadline) -> RiskmapAnswer:
    summary = await _hazards_to_map(services, request)
    memory = None
    if request.stream_id is not None and request.extrinsics is not None:
        memory = MemoryUpdate(await services.memories.get(request.stream_id), request.extrinsics)
    job = RiskmapJob(
        frame=request.frame,
        hazards=[LabelledRisk(h.label, h.risk) for h in summary.hazards],
        weights=FusionWeights().with_context(summary.weight),
        depth=request.depth,
        intrinsics=request.intrinsics,
        # Hazards given in the request are exactly what the client asked to map; a reasoner's are a floor.
        also_look_for=DEFAULT_VOCABULARY if summary.source in ("reasoner", "stream") else (),
        segments=request.segments,
        memory=memory,
    )
    outcome: RiskmapOutcome = await services.pool.submit("riskmap", job, deadline.remaining())
    meta = {
        "hazards": [asdict(h) for h in outcome.hazards],
        "depth_status": outcome.depth_status,
        "mode": request.mode,
    }
    # The upload itself is the frame the colour view draws on: it is a JPEG or PNG already.
    stored = StoredRiskMap(
        outcome.cost,
        outcome.max_cost,
        frame_image=request.image,
        meta=meta,
        obstacles=tuple(outcome.obstacles),
        memory=outcome.memory,
        row_scale=outcome.row_scale,
    )
    if outcome.memory is not None:
        assert request.stream_id is not None  # a memory is fused only for a stream
        await services.memories.put(request.stream_id, outcome.memory)
    riskmap_id = await services.riskmaps.put(stored)
    return RiskmapAnswer(riskmap_id, outcome, summary, request.mode, request.stream_id)
