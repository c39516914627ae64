"""/riskmap: hazards (asked, cached, or given) → segments → depth → the fused cost map, stored by id for /plan."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Literal

import numpy as np

from service.backends.base import ReasonedHazard, Segment
from service.cache.riskmaps import StoredRiskMap
from service.core.camera import Intrinsics
from service.core.fusion import FusionWeights
from service.engine import LabelledRisk, RiskmapJob, RiskmapOutcome
from service.serving.context import Deadline, Services
from service.serving.reason import reason

Mode = Literal["full", "no-vlm"]

DEFAULT_VOCABULARY = ("pothole", "puddle", "gravel", "traffic cone")
"""The hazards the system knows. Mode no-vlm segments just these; mode full segments them too, beside whatever the
reasoner names, so that a hazard the reasoner missed (too far, too small for it) is still on the map, priced
without the contextual term. The reasoner adds labels and context; it never takes a known hazard off the map."""


@dataclass(frozen=True)
class ReasonSummary:
    source: Literal["reasoner", "request", "none"]
    model: str | None
    scene_key: str | None
    cached: bool
    degraded: bool
    hazards: list[ReasonedHazard]


@dataclass(frozen=True)
class RiskmapAnswer:
    riskmap_id: str
    outcome: RiskmapOutcome
    reason: ReasonSummary
    mode: Mode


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


def _vocabulary(why: str) -> list[ReasonedHazard]:
    return [ReasonedHazard(label, 0.0, why) for label in DEFAULT_VOCABULARY]


async def _hazards_to_map(services: Services, request: RiskmapInput, deadline: Deadline) -> ReasonSummary:
    if request.given is not None:
        return ReasonSummary("request", None, None, False, False, list(request.given))
    if request.mode == "no-vlm":
        return ReasonSummary("none", None, None, False, False, _vocabulary("no reasoning (mode no-vlm)"))
    outcome = await reason(
        services, request.image, request.frame, request.speed, request.lean, request.scene_id, deadline
    )
    reasoning = outcome.reasoning
    # A failed reasoner names nothing; the map carries on as the w/o-VLM ablation does, over the known hazards.
    hazards = (
        _vocabulary(f"reasoner degraded: {reasoning.degraded_reason}") if reasoning.degraded else reasoning.hazards
    )
    return ReasonSummary(
        "reasoner", services.reasoner_model, outcome.scene_key, outcome.cached, reasoning.degraded, hazards
    )


async def build_riskmap(services: Services, request: RiskmapInput, deadline: Deadline) -> RiskmapAnswer:
    summary = await _hazards_to_map(services, request, deadline)
    # A degraded reasoner carries on without the contextual term, exactly like the w/o-VLM ablation.
    ablated = request.mode == "no-vlm" or summary.degraded
    job = RiskmapJob(
        frame=request.frame,
        hazards=[LabelledRisk(h.label, h.risk) for h in summary.hazards],
        weights=FusionWeights().without_vlm() if ablated else FusionWeights(),
        depth=request.depth,
        intrinsics=request.intrinsics,
        # Hazards given in the request are exactly what the client asked to map; a reasoner's are a floor.
        also_look_for=DEFAULT_VOCABULARY if summary.source == "reasoner" else (),
        segments=request.segments,
    )
    outcome: RiskmapOutcome = await services.pool.submit("riskmap", job, deadline.remaining())
    meta = {
        "hazards": [asdict(h) for h in outcome.hazards],
        "depth_status": outcome.depth_status,
        "mode": request.mode,
    }
    # The upload itself is the frame the colour view draws on: it is a JPEG or PNG already.
    stored = StoredRiskMap(
        outcome.cost, outcome.max_cost, frame_image=request.image, meta=meta, obstacles=tuple(outcome.obstacles)
    )
    riskmap_id = await services.riskmaps.put(stored)
    return RiskmapAnswer(riskmap_id, outcome, summary, request.mode)
