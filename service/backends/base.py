"""The interfaces every backend implements. Backends run on a worker thread that owns them (one per device)."""

from __future__ import annotations

import functools
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np

from service.core.camera import Intrinsics
from service.core.road_plane import RoadGeometry, road_geometry


@dataclass(frozen=True)
class ReasonedHazard:
    label: str
    """A short noun phrase a segmenter can be prompted with: "pothole", "puddle", "gravel", "traffic cone"."""
    risk: float
    """Contextual risk c_vlm in [0, 1] for this rider in this state."""
    reasoning: str


@dataclass(frozen=True)
class Reasoning:
    hazards: list[ReasonedHazard]
    summary: str
    degraded: bool = False
    """True when the reasoner could not do its job (model down, bad answer); hazards may then be empty."""
    degraded_reason: str | None = None
    details: dict[str, object] = field(default_factory=dict)


class Reasoner(Protocol):
    model: str
    """Names the model; the embedded default's name says it is classical CV, not a VLM."""
    prompt_version: str

    def reason(self, frame: np.ndarray, speed: float, lean: float) -> Reasoning:
        """``frame`` is an (H, W, 3) uint8 BGR image; speed in m/s, lean in rad (> 0 left)."""
        ...


@dataclass(frozen=True)
class Segment:
    label: str
    mask: np.ndarray
    """(H, W) bool, aligned with the frame."""
    confidence: float
    """Detection confidence p_i in [0, 1]."""


@dataclass(frozen=True)
class MetricDepth:
    """A frame's metric z-depth (metres along the optical axis; 0 = missing) and the camera that took it."""

    depth: np.ndarray
    """(H, W) float32, aligned with the frame."""
    intrinsics: Intrinsics

    @functools.cached_property
    def geometry(self) -> RoadGeometry | None:
        """The frame's road plane and the depth it was fitted to, computed once for every stage that needs them."""
        return road_geometry(self.depth, self.intrinsics)


class Segmenter(Protocol):
    name: str

    def segment(self, frame: np.ndarray, labels: Sequence[str], depth: MetricDepth | None = None) -> list[Segment]:
        """Masks for the hazards named by ``labels`` (any number per label, possibly none). ``depth``, when the
        request has it, is the frame's geometry; a segmenter that works on appearance alone ignores it."""
        ...

    def row_scale(self, frame_shape: tuple[int, int]) -> float:
        """Rows of the segmenter's own input per row of a frame of ``frame_shape`` (height, width), at most 1: how
        finely it looks, which bounds how far ahead it resolves a hazard (``service/core/sight.py``)."""
        ...


@dataclass(frozen=True)
class SegmentRequest:
    """One frame's ``Segmenter.segment`` arguments."""

    frame: np.ndarray
    labels: Sequence[str]
    depth: MetricDepth | None = None


@runtime_checkable
class BatchSegmenter(Segmenter, Protocol):
    """A segmenter that does several frames' work in one go: a network's one forward pass over all of them."""

    def segment_batch(self, requests: Sequence[SegmentRequest]) -> list[list[Segment]]:
        """``segment`` of every request, in order."""
        ...


def segment_all(segmenter: Segmenter, requests: Sequence[SegmentRequest]) -> list[list[Segment]]:
    """Every request's segments: in one batch where the segmenter takes one, else frame by frame."""
    if isinstance(segmenter, BatchSegmenter):
        return segmenter.segment_batch(requests)
    return [segmenter.segment(request.frame, request.labels, request.depth) for request in requests]


class RemoteReasoner(Protocol):
    """A reasoner behind a network call (a VLM server). It is awaited on the event loop, never on a worker: a
    worker blocked for seconds on a VLM would stall every plan queued behind it."""

    model: str
    prompt_version: str

    async def reason(self, frame: np.ndarray, speed: float, lean: float) -> Reasoning:
        """Never raises for a failing model: the answer is then ``degraded`` with the reason."""
        ...

    async def aclose(self) -> None: ...


@dataclass(frozen=True)
class DepthMap:
    depth: np.ndarray
    """(H, W) float32, aligned with the frame: metres when ``metric``, else relative depth (larger = farther)."""
    metric: bool


class DepthEstimator(Protocol):
    name: str

    def estimate(self, frame: np.ndarray) -> DepthMap: ...
