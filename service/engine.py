"""What a worker owns on its device: the planner and the model backends, and the batch handlers the pool calls.

The handlers run on the worker's thread. Requests reach them validated, so a handler's exception is a backend
failure, never a client's mistake.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
import torch

from service.backends.base import (
    DepthEstimator,
    MetricDepth,
    Reasoner,
    Reasoning,
    RemoteReasoner,
    Segment,
    Segmenter,
    SegmentRequest,
    segment_all,
)
from service.backends.classical import ClassicalSegmenter
from service.backends.heuristic import CueSource, HeuristicReasoner, learned_cue_source, rules_version
from service.backends.learned import DEFAULT_WEIGHTS, LearnedSegmenter
from service.backends.road_surface import off_road_mask
from service.core.camera import Extrinsics, Intrinsics
from service.core.fusion import FusionWeights, Hazard, HazardBreakdown, fuse_risk_map
from service.core.hazard_memory import HazardMemory, remember
from service.core.planner import Planner, PlanRequest, PlanResult
from service.core.road_plane import DepthEstimate, depths_below_frame_plane, estimate_hazard_depths
from service.core.standing import StandingObstacle, standing_obstacles
from service.pool import BatchHandler
from service.settings import Settings


def build_local_reasoner(settings: Settings, segmenter: Segmenter) -> Reasoner | None:
    """The reasoner a worker runs, or None when the reasoner is remote (awaited on the event loop instead). The
    embedded rules score the learned segmenter's regions where it is the segmenter, else the classical cues."""
    if settings.reasoner != "heuristic":
        return None
    return HeuristicReasoner(learned_cue_source(segmenter) if isinstance(segmenter, LearnedSegmenter) else CueSource())


def local_reasoner_names(settings: Settings) -> tuple[str, str]:
    """``build_local_reasoner``'s (model, prompt version), without loading a segmenter (the workers do)."""
    return HeuristicReasoner.model, rules_version(settings.segmenter == "learned")


def build_remote_reasoner(settings: Settings) -> RemoteReasoner | None:
    if settings.reasoner != "openai":
        return None
    from service.backends.openai_reasoner import OpenAIReasoner

    key = settings.openai_api_key.get_secret_value() if settings.openai_api_key else None
    return OpenAIReasoner(
        base_url=str(settings.openai_base_url),
        model=str(settings.openai_model),
        api_key=key,
        timeout_s=settings.openai_timeout_s,
        max_side=settings.openai_max_side,
    )


def build_segmenter(settings: Settings, device: str) -> Segmenter:
    if settings.segmenter == "grounded-sam":
        from service.backends.grounded_sam import GroundedSamSegmenter  # transformers only when it is used

        return GroundedSamSegmenter(str(settings.gdino_path), str(settings.sam_path), device)
    if settings.segmenter == "learned":
        return LearnedSegmenter(settings.segmenter_weights or DEFAULT_WEIGHTS, device, settings.segmenter_precision)
    return ClassicalSegmenter()


def segmenter_name(settings: Settings) -> str:
    """The segmenter's name without loading it (that happens on the workers)."""
    names = {"grounded-sam": "grounded-sam", "learned": LearnedSegmenter.name}
    return names.get(settings.segmenter, ClassicalSegmenter.name)


def batched_kinds(settings: Settings, devices: Sequence[str]) -> frozenset[str]:
    """The job kinds the pool hands to a worker in batches: plans always; risk maps where the learned segmenter
    runs on a GPU, which does a batch of frames in about the time of one. On a CPU a batch costs the sum of its
    frames, so there a frame is not held back for the others."""
    on_gpu = any(torch.device(device).type != "cpu" for device in devices)
    return frozenset({"plan", "riskmap"} if settings.segmenter == "learned" and on_gpu else {"plan"})


def build_depth_estimator(settings: Settings, device: str) -> DepthEstimator | None:
    if settings.depth != "depth-anything":
        return None
    from service.backends.depth_anything import DepthAnythingEstimator

    return DepthAnythingEstimator(str(settings.depth_model_path), device)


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
class MemoryUpdate:
    """Fuse the frame's map into its stream's hazard memory: the memory so far (None for a new stream) and the
    camera pose the frame was taken from. The job's intrinsics are given with it."""

    previous: HazardMemory | None
    extrinsics: Extrinsics


@dataclass(frozen=True)
class RiskmapJob:
    frame: np.ndarray
    hazards: Sequence[LabelledRisk]
    weights: FusionWeights
    depth: np.ndarray | None
    intrinsics: Intrinsics | None
    also_look_for: Sequence[str] = ()
    """Labels segmented beside ``hazards``, with no contextual risk; never reported unlocalized."""
    segments: Sequence[Segment] | None = None
    """The client's own masks, one per hazard in ``hazards``' order: the segmenter is skipped."""
    memory: MemoryUpdate | None = None


PricedSegments = list[tuple[Segment, float]]
"""A frame's segments to fuse, each with its contextual risk."""


@dataclass(frozen=True)
class RiskmapOutcome:
    cost: np.ndarray
    """(H, W) float32."""
    max_cost: float
    hazards: list[HazardBreakdown]
    depth_status: list[str]
    unlocalized: list[str]
    obstacles: list[StandingObstacle]
    """Segments that stand above the road, located from depth (none without metric depth)."""
    road: OffRoad | None
    """What the map marks off the road surface; None when the road's edges are not looked for."""
    memory: HazardMemory | None = None
    """The stream's memory with this map fused in, where the job asked for it."""
    row_scale: float = 1.0
    """The segmenter's rows per frame row (``Segmenter.row_scale``); 1 for the client's own masks."""


@dataclass(frozen=True)
class OffRoad:
    seen: bool
    """Whether a road was seen just ahead of the bike; without one nothing is marked off it."""
    ratio: float
    """Share of the frame's pixels marked off the road surface."""
    cost: float
    """What each of them costs at least."""


def _ground_scale(depth: MetricDepth | None, mask: np.ndarray) -> tuple[float, float] | None:
    """Pixels per metre of road at a hazard (what sizes its contextual halo), where the frame's road is known."""
    if depth is None or depth.geometry is None:
        return None
    return depth.geometry.ground_scale(mask, depth.intrinsics)


class DeviceEngine:
    def __init__(self, device: str, settings: Settings) -> None:
        torch.empty(1, device=device)  # a device that is not there fails the worker's load here, saying why
        if torch.device(device).type == "cpu":
            # Measured here: from a thread other than the main one, torch's intra-op threads add overhead and no
            # speed (a 441-rollout plan 3.4 ms with two, 2.0 ms with one; 10,000 rollouts 15 ms either way), and
            # OpenCV's cost CPU for little speed (a simulator risk map 20.1 ms of CPU in 16.3 ms with two, 16.5 ms
            # in 16.5 ms with one). A CPU worker therefore computes on one thread, and the CPU gets one worker per
            # core (ARAS_DEVICES).
            torch.set_num_threads(1)
            cv2.setNumThreads(1)
        self.device = device
        self.planner = Planner(device=device, corridors=settings.corridor)
        self.segmenter = build_segmenter(settings, device)
        self.reasoner = build_local_reasoner(settings, self.segmenter)
        self.depth_estimator = build_depth_estimator(settings, device)
        self.finds_road = settings.road_surface == "classical"

    def handlers(self) -> dict[str, BatchHandler]:
        handlers: dict[str, BatchHandler] = {"plan": self.plan, "riskmap": self.riskmap}
        if self.reasoner is not None:
            handlers["reason"] = self.reason
        return handlers

    def plan(self, requests: list[PlanRequest]) -> list[PlanResult]:
        return self.planner.plan_batch(requests)

    def reason(self, jobs: list[ReasonJob]) -> list[Reasoning]:
        reasoner = self.reasoner
        assert reasoner is not None  # the handler is registered only with a local reasoner
        return [reasoner.reason(job.frame, job.speed, job.lean) for job in jobs]

    def riskmap(self, jobs: list[RiskmapJob]) -> list[RiskmapOutcome]:
        # No gradients: torch skips its autograd bookkeeping on every op (the same maps, 2 % sooner on the CPU).
        with torch.inference_mode():
            depths = [self._metric_depth(job) for job in jobs]
            priced = self._priced_segments([(job, depth) for job, (depth, _) in zip(jobs, depths)])
            return [self._riskmap(job, *depth, found) for job, depth, found in zip(jobs, depths, priced)]

    def _metric_depth(self, job: RiskmapJob) -> tuple[MetricDepth | None, str]:
        """The frame's metric depth: the request's depth image, else the estimator's; or None and why not.
        Relative depth gives no centimetres, so it is not metric depth."""
        depth = job.depth
        if depth is None and self.depth_estimator is not None:
            estimated = self.depth_estimator.estimate(job.frame)
            if not estimated.metric:
                return None, "relative-depth"
            depth = estimated.depth
        if depth is None:
            return None, "no-depth"
        if job.intrinsics is None:
            return None, "no-intrinsics"
        return MetricDepth(depth, job.intrinsics), "ok"

    def _off_road(self, job: RiskmapJob) -> tuple[np.ndarray | None, OffRoad | None]:
        """The pixels off the road surface (None when no road is seen) and what the answer says of them; (None,
        None) when the road is not looked for."""
        if not self.finds_road:
            return None, None
        mask = off_road_mask(job.frame)
        ratio = 0.0 if mask is None else float(mask.mean())
        return mask, OffRoad(mask is not None, ratio, job.weights.off_road_cost)

    def _priced_segments(self, jobs: Sequence[tuple[RiskmapJob, MetricDepth | None]]) -> list[PricedSegments]:
        """Each job's non-empty segments to fuse, each with its contextual risk: the client's own masks with their
        hazards' risks, or the segmenter's for the hazards' labels and ``also_look_for``, priced by label. The
        segmenter gets the jobs it is asked for in one batch (``segment_all``)."""
        requests: dict[int, SegmentRequest] = {}
        for index, (job, depth) in enumerate(jobs):
            if job.segments is None:
                named = {hazard.label.lower() for hazard in job.hazards}
                extra = [label for label in job.also_look_for if label.lower() not in named]
                requests[index] = SegmentRequest(job.frame, [hazard.label for hazard in job.hazards] + extra, depth)
        found = dict(zip(requests, segment_all(self.segmenter, list(requests.values()))))
        answers = []
        for index, (job, _) in enumerate(jobs):
            if job.segments is not None:
                pairs = [(segment, hazard.risk) for segment, hazard in zip(job.segments, job.hazards)]
            else:
                risk_by_label = {hazard.label.lower(): hazard.risk for hazard in job.hazards}
                pairs = [(segment, risk_by_label.get(segment.label.lower(), 0.0)) for segment in found[index]]
            # A segmenter may answer a label it found nothing for with an empty mask: that label is unlocalized.
            answers.append([(segment, risk) for segment, risk in pairs if segment.mask.any()])
        return answers

    def _riskmap(
        self,
        job: RiskmapJob,
        depth: MetricDepth | None,
        depth_status: str,
        priced: PricedSegments,
    ) -> RiskmapOutcome:
        height, width = job.frame.shape[:2]
        segments, risks = [segment for segment, _ in priced], [risk for _, risk in priced]
        found = {segment.label.lower() for segment in segments}
        masks = [segment.mask for segment in segments]
        if depth is None:
            estimates = [DepthEstimate(None, depth_status) for _ in masks]
        elif depth.geometry is not None:  # the frame's road plane is fitted already: measure every hazard on it
            estimates = depths_below_frame_plane(depth.geometry, masks)
        else:
            estimates = estimate_hazard_depths(depth.depth, masks, depth.intrinsics) if masks else []
        hazards = [
            Hazard(
                segment.label,
                segment.mask,
                risk,
                min(max(segment.confidence, 0.0), 1.0),
                estimate.depth_m,
                _ground_scale(depth, segment.mask),
            )
            for segment, risk, estimate in zip(segments, risks, estimates)
        ]
        off_road, road = self._off_road(job)
        fused = fuse_risk_map(hazards, height, width, job.weights, device=self.device, off_road=off_road)
        cost = fused.cost.cpu().numpy()
        memory = None
        if job.memory is not None:
            assert job.intrinsics is not None  # the route asks for them with the extrinsics
            T_cw = np.asarray(job.memory.extrinsics.matrix)
            memory = remember(job.memory.previous, cost, job.intrinsics.matrix(), T_cw)
        return RiskmapOutcome(
            cost=cost,
            max_cost=fused.max_cost,
            hazards=fused.hazards,
            depth_status=[estimate.status for estimate in estimates],
            unlocalized=[hazard.label for hazard in job.hazards if hazard.label.lower() not in found],
            obstacles=[]
            if depth is None or depth.geometry is None
            else standing_obstacles(depth.geometry, [(segment.label, segment.mask) for segment in segments]),
            road=road,
            memory=memory,
            row_scale=1.0 if job.segments is not None else self.segmenter.row_scale((height, width)),
        )
