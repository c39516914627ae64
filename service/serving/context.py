"""What every request's logic needs: the pool, the caches, the settings, and a per-request deadline."""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import TYPE_CHECKING

from service.backends.base import RemoteReasoner
from service.cache.riskmaps import RiskMapStore
from service.cache.scene_cache import SceneCache
from service.cache.stores import Store
from service.observability import Metrics
from service.pool import DeadlineExceeded, WorkerPool
from service.settings import Settings

if TYPE_CHECKING:
    from service.serving.reasoning import AsyncReasoning


@dataclass(frozen=True)
class Services:
    settings: Settings
    metrics: Metrics
    pool: WorkerPool
    store: Store
    scenes: SceneCache
    riskmaps: RiskMapStore
    reasoner_model: str
    prompt_version: str
    segmenter_name: str
    remote_reasoner: RemoteReasoner | None
    """Set when the reasoner is a model server: it is awaited here, not queued on a worker."""
    reasoning: AsyncReasoning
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
