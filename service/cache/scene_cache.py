"""The reasoner's answer cache: near-duplicate frames of one scene at the same ride state share one answer, and
concurrent misses on one key share one computation."""

from __future__ import annotations

import asyncio
from collections.abc import Awaitable, Callable
from dataclasses import dataclass

from service.cache.keys import HASH_BITS, bucket, hamming, scene_key
from service.cache.stores import Store
from service.observability import Metrics, cache_counters


@dataclass(frozen=True)
class CacheSettings:
    ttl_s: float = 300.0
    """A rider passes through a scene in minutes at most; older answers describe a road that is behind them."""
    hamming_k: int = 6
    """Bits (of 64) two frame hashes may differ by and still be one scene: JPEG re-encoding and sensor noise
    flip a few, a new view flips far more."""
    speed_bucket_mps: float = 2.0
    """The reasoner's risk is conditioned on speed; 2 m/s (~7 km/h) bins change the answer only where it could."""
    lean_bucket_rad: float = 0.1
    """Likewise for lean angle: ~6° bins."""


class SceneCache:
    def __init__(self, store: Store, settings: CacheSettings, metrics: Metrics | None = None) -> None:
        self._store = store
        self._settings = settings
        self._hits, self._misses = cache_counters(metrics, "scene")
        self._in_flight: dict[str, asyncio.Task[bytes]] = {}

    async def key_for(
        self,
        model: str,
        prompt_version: str,
        speed: float,
        lean: float,
        scene_id: str | None,
        frame_hash: int | None,
    ) -> str:
        """The cache key for one request. A client's scene_id names the scene outright; otherwise the frame hash
        is snapped to the closest recent hash within hamming_k at the same model, prompt and ride state (or
        recorded as a new scene). Two near-duplicate first frames racing here may record two scenes; that costs
        one extra computation, never a wrong answer."""
        speed_bucket = bucket(speed, self._settings.speed_bucket_mps)
        lean_bucket = bucket(lean, self._settings.lean_bucket_rad)
        if scene_id is not None and frame_hash is None:
            scene = "id:" + scene_id
        elif frame_hash is not None and scene_id is None:
            namespace = f"{model}|{prompt_version}|v{speed_bucket}|l{lean_bucket}"
            scene = f"ph:{await self._snap(namespace, frame_hash):016x}"
        else:
            raise ValueError("give exactly one of scene_id and frame_hash")
        return scene_key(model, prompt_version, scene, speed_bucket, lean_bucket)

    async def _snap(self, namespace: str, frame_hash: int) -> int:
        if not 0 <= frame_hash < 1 << HASH_BITS:
            raise ValueError(f"frame_hash must be a {HASH_BITS}-bit unsigned integer, got {frame_hash}")
        known = await self._store.hashes(namespace)
        if known:
            closest = min(known, key=lambda phash: hamming(phash, frame_hash))  # ties: the newest
            if hamming(closest, frame_hash) <= self._settings.hamming_k:
                return closest
        await self._store.add_hash(namespace, frame_hash, self._settings.ttl_s)
        return frame_hash

    async def get_or_compute(
        self,
        key: str,
        compute: Callable[[], Awaitable[bytes]],
        store_if: Callable[[bytes], bool] | None = None,
    ) -> tuple[bytes, bool]:
        """(value, served from the cache). Concurrent misses on one key share one call of compute, whose value
        is stored for ttl_s unless store_if rejects it (e.g. a degraded answer); if it raises, every waiter gets
        the exception, nothing is stored and the next call computes again."""
        value = await self._store.get(key)
        if value is not None:
            self._hits.inc()
            return value, True
        self._misses.inc()
        # A computation that finished while our GET was in flight is not found here; that costs one extra
        # computation, never a wrong answer.
        task = self._in_flight.get(key)
        if task is None:
            task = asyncio.create_task(self._compute_and_store(key, compute, store_if))
            self._in_flight[key] = task
            task.add_done_callback(lambda _: self._in_flight.pop(key))
        # Shielded: a waiter that is cancelled (its client went away) must not cancel the others' computation.
        return await asyncio.shield(task), False

    async def _compute_and_store(
        self, key: str, compute: Callable[[], Awaitable[bytes]], store_if: Callable[[bytes], bool] | None
    ) -> bytes:
        value = await compute()
        if store_if is None or store_if(value):
            await self._store.set(key, value, self._settings.ttl_s)
        return value
