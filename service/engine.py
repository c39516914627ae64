"""What a worker owns on its device: the planner and the model backends, and the batch handlers the pool calls.

The handlers run on the worker's thread. Requests reach them validated, so a handler's exception is a backend
failure, never a client's mistake.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from service.backends.base import Reasoner, Reasoning, Segmenter
from service.backends.classical import ClassicalSegmenter
from service.backends.heuristic import HeuristicReasoner
from service.core.camera import Intrinsics
from service.core.fusion import FusionWeights, Hazard, HazardBreakdown, fuse_risk_map
from service.core.planner import Planner, PlanRequest, PlanResult
from service.core.road_plane import DepthEstimate, estimate_hazard_depths
from service.pool import BatchHandler
from service.settings import Settings


def build_reasoner(settings: Settings) -> Reasoner:
    return HeuristicReasoner()


def build_segmenter(settings: Settings) -> Segmenter:
    return ClassicalSegmenter()


@dataclass(frozen=True)
class ReasonJob:
    frame: np.ndarray
    speed: float
    lean: float


@dataclass(frozen=True)
class LabelledRisk:
    label: str
    risk: float


@dataclass(frozen=True)
class RiskmapJob:
    frame: np.ndarray
    hazards: Sequence[LabelledRisk]
    weights: FusionWeights
    depth: np.ndarray | None
    intrinsics: Intrinsics | None


@dataclass(frozen=True)
class RiskmapOutcome:
    cost: np.ndarray
    """(H, W) float32."""
    max_cost: float
    hazards: list[HazardBreakdown]
    depth_status: list[str]
    unlocalized: list[str]


class DeviceEngine:
    def __init__(self, device: str, settings: Settings) -> None:
        torch.empty(1, device=device)  # a device that is not there fails the worker's load here, saying why
        if torch.device(device).type == "cpu":
            # Measured here: from a thread other than the main one, torch's intra-op threads add overhead and no
            # speed (a 441-rollout plan 3.4 ms with two, 2.0 ms with one; 10,000 rollouts 15 ms either way). A CPU
            # worker therefore computes on one thread, and the CPU gets one worker per core (ARAS_DEVICES).
            torch.set_num_threads(1)
        self.device = device
        self.planner = Planner(device=device)
        self.reasoner = build_reasoner(settings)
        self.segmenter = build_segmenter(settings)

    def handlers(self) -> dict[str, BatchHandler]:
        return {"plan": self.plan, "reason": self.reason, "riskmap": self.riskmap}

    def plan(self, requests: list[PlanRequest]) -> list[PlanResult]:
        return self.planner.plan_batch(requests)

    def reason(self, jobs: list[ReasonJob]) -> list[Reasoning]:
        return [self.reasoner.reason(job.frame, job.speed, job.lean) for job in jobs]

    def riskmap(self, jobs: list[RiskmapJob]) -> list[RiskmapOutcome]:
        return [self._riskmap(job) for job in jobs]

    def _riskmap(self, job: RiskmapJob) -> RiskmapOutcome:
        height, width = job.frame.shape[:2]
        risk_by_label = {hazard.label.lower(): hazard.risk for hazard in job.hazards}
        segments = self.segmenter.segment(job.frame, [hazard.label for hazard in job.hazards])
        found = {segment.label.lower() for segment in segments}
        estimates: list[DepthEstimate]
        if job.depth is not None and job.intrinsics is not None:
            estimates = estimate_hazard_depths(job.depth, [s.mask for s in segments], job.intrinsics)
        else:
            estimates = [DepthEstimate(None, "no-depth") for _ in segments]
        hazards = [
            Hazard(
                segment.label,
                segment.mask,
                risk_by_label.get(segment.label.lower(), 0.0),
                min(max(segment.confidence, 0.0), 1.0),
                estimate.depth_m,
            )
            for segment, estimate in zip(segments, estimates)
        ]
        fused = fuse_risk_map(hazards, height, width, job.weights, device=self.device)
        return RiskmapOutcome(
            cost=fused.cost.cpu().numpy(),
            max_cost=fused.max_cost,
            hazards=fused.hazards,
            depth_status=[estimate.status for estimate in estimates],
            unlocalized=[hazard.label for hazard in job.hazards if hazard.label.lower() not in found],
        )
