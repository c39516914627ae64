"""The reasoner's answer cache: near-duplicate frames of one scene at the same ride state share one answer, and
concurrent misses on one key share one computation, across every replica sharing the store."""

from __future__ import annotations

import asyncio
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass

from service.cache.keys import HASH_BITS, bucket, hamming, scene_key
from service.cache.stores import Store
from service.observability import Metrics, cache_counters

_POLL_FIRST_S = 0.005
_POLL_MAX_S = 0.1
"""A replica waiting on another's computation polls for its value, doubling the interval up to this: a VLM call
takes seconds, so waiters learn of its answer at most 0.1 s late, for two small Redis commands a poll."""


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
    lock_ttl_s: float = 10.0
    """How long a replica's claim to compute a key lasts, so one that dies frees it this long after at most. It
    must outlast the computation (else a second replica computes too); the app uses the request deadline, which
    every computation stops at."""


class SceneCache:
    def __init__(self, store: Store, settings: CacheSettings, metrics: Metrics | None = None) -> None:
        self._store = store
        self._settings = settings
        self._hits, self._misses = cache_counters(metrics, "scene")
        self._in_flight: dict[str, asyncio.Task[bytes]] = {}

    @property
    def ttl_s(self) -> float:
        return self._settings.ttl_s

    async def key_for(
        self,
        model: str,
        prompt_version: str,
        speed: float | None,
        lean: float | None,
        scene_id: str | None,
        frame_hash: int | None,
    ) -> str:
        """The cache key for one request. A client's scene_id names the scene outright; otherwise the frame hash
        is snapped to the closest recent hash within hamming_k at the same model, prompt and ride state (or
        recorded as a new scene). Two near-duplicate first frames racing here may record two scenes; that costs
        one extra computation, never a wrong answer. Speed and lean None: one key for the scene in any state
        (the risk map's, which carries an answer to the current state itself: service/core/context.py)."""
        speed_bucket: int | str = "*" if speed is None else bucket(speed, self._settings.speed_bucket_mps)
        lean_bucket: int | str = "*" if lean is None else bucket(lean, self._settings.lean_bucket_rad)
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
        """(value, served from the cache). Concurrent misses on one key share one call of compute, in this
        process and across the replicas sharing the store; its value is stored for ttl_s unless store_if rejects
        it (e.g. a degraded answer). If it raises, every waiter in this process gets the exception and nothing is
        stored: the next call, or a replica that was waiting, computes again."""
        value = await self._store.get(key)
        if value is not None:
            self._hits.inc()
            return value, True
        self._misses.inc()
        # Concurrent misses in this process join one task without awaiting, so each replica has one task per key.
        task = self._in_flight.get(key)
        if task is None:
            task = asyncio.create_task(self._fill(key, compute, store_if))
            self._in_flight[key] = task
            task.add_done_callback(lambda _: self._in_flight.pop(key))
        # Shielded: a waiter that is cancelled (its client went away) must not cancel the others' computation.
        return await asyncio.shield(task), False

    async def _fill(
        self, key: str, compute: Callable[[], Awaitable[bytes]], store_if: Callable[[bytes], bool] | None
    ) -> bytes:
        """The value for a missed key, computed by whichever replica takes the key's lock. The others poll for the
        value, and take over when the lock is freed without one (the holder failed, or its value was not to be
        stored) or expires (the holder died). Waiting is bounded by the lock's TTL: past it, compute here."""
        give_up = time.monotonic() + self._settings.lock_ttl_s
        delay = _POLL_FIRST_S
        while True:
            token = await self._store.acquire_lock(key, self._settings.lock_ttl_s)
            if token is not None:
                try:
                    # Another replica may have stored the value and released the lock since our first GET.
                    value = await self._store.get(key)
                    return value if value is not None else await self._compute_and_store(key, compute, store_if)
                finally:
                    await self._store.release_lock(key, token)
            if time.monotonic() >= give_up:
                return await self._compute_and_store(key, compute, store_if)
            await asyncio.sleep(delay)
            delay = min(2 * delay, _POLL_MAX_S)
            value = await self._store.get(key)
            if value is not None:
                return value

    async def _compute_and_store(
        self, key: str, compute: Callable[[], Awaitable[bytes]], store_if: Callable[[bytes], bool] | None
    ) -> bytes:
        value = await compute()
        if store_if is None or store_if(value):
            await self._store.set(key, value, self._settings.ttl_s)
        return value
