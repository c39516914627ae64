"""What every request's logic needs: the pool, the caches, the settings, and a per-request deadline."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal, Protocol

import numpy as np

from service.backends.base import ReasonedHazard, RemoteReasoner
from service.cache.hazard_memories import HazardMemoryStore
from service.cache.riskmaps import RiskMapStore
from service.cache.scene_cache import SceneCache
from service.cache.stores import Store
from service.observability import Metrics
from service.pool import DeadlineExceeded, WorkerPool
from service.settings import Settings

Source = Literal["reasoner", "stream", "vocabulary"]


@dataclass(frozen=True)
class ReasonContext:
    """What a risk map gets from the reasoning: hazards with their risk in the current state, the weight of the
    contextual term, and where they came from."""

    source: Source
    hazards: list[ReasonedHazard]
    """Risks already carried to the current state; the weight is applied by the fusion, not here."""
    weight: float
    age_ms: float | None
    pending: bool
    """A background call for this scene is in flight (this map did not wait for it)."""
    degraded: bool
    cached: bool
    scene_key: str


class BackgroundReasoning(Protocol):
    """/riskmap's background reasoner calls, as the requests use them (service/serving/reasoning.py)."""

    clock: Callable[[], float]

    async def context(
        self,
        services: Services,
        image: bytes,
        frame: np.ndarray,
        speed: float,
        lean: float,
        scene_id: str | None,
        stream_id: str | None,
    ) -> ReasonContext: ...

    async def close(self) -> None: ...


@dataclass(frozen=True)
class Services:
    settings: Settings
    metrics: Metrics
    pool: WorkerPool
    store: Store
    scenes: SceneCache
    riskmaps: RiskMapStore
    memories: HazardMemoryStore
    """Each stream's hazards on the ground (service/core/hazard_memory.py)."""
    reasoner_model: str
    prompt_version: str
    segmenter_name: str
    remote_reasoner: RemoteReasoner | None
    """Set when the reasoner is a model server: it is awaited here, not queued on a worker."""
    reasoning: BackgroundReasoning
    """/riskmap's background reasoner calls (service/serving/reasoning.py)."""


class Deadline:
    """The request's time budget, shared by every pool call it makes."""

    def __init__(self, seconds: float) -> None:
        self.expires = time.monotonic() + seconds

    def remaining(self) -> float:
        left = self.expires - time.monotonic()
        if left <= 0:
            raise DeadlineExceeded("the request passed its deadline (ARAS_REQUEST_TIMEOUT_S)")
        return left
