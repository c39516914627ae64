"""A shared store a replica can do without: while Redis is unreachable the caches live in the replica's own
memory, and Redis is taken back as soon as it answers again."""

from __future__ import annotations

import asyncio
import contextlib
import logging
from collections.abc import Awaitable, Callable
from typing import TypeVar

from service.cache.stores import MemoryStore, Store, StoreCredentialsRejected, StoreUnavailable
from service.observability import Metrics

log = logging.getLogger(__name__)

T = TypeVar("T")


class FallbackStore:
    """Every operation goes to `shared` until one fails with StoreUnavailable, then to `local` while a probe
    pings `shared` every `retry_s` and hands operations back to it once it answers.

    Why degrade rather than fail: every replica shares one Redis, so answering 503 (or failing readiness) when it
    goes away would turn a cache outage into an outage of the whole service. Served from memory the answers are
    as right as before; what is lost until Redis returns is sharing: each replica computes its own misses, and a
    riskmap_id is usable only on the replica that made it (and only during the outage: memory entries are not
    copied to Redis when it returns)."""

    def __init__(self, shared: Store, local: MemoryStore, retry_s: float, metrics: Metrics) -> None:
        if not retry_s > 0:
            raise ValueError(f"retry_s must be positive, got {retry_s}")
        self._shared = shared
        self._local = local
        self._retry_s = retry_s
        self._metrics = metrics
        self._probe: asyncio.Task[None] | None = None
        """Set exactly while `shared` is considered lost: the task waiting for it to answer again."""
        self._refused = False
        """Whether it was lost by refusing the credentials (a configuration error) rather than by not answering."""

    async def _run(self, operation: Callable[[Store], Awaitable[T]]) -> T:
        if self._probe is None:
            try:
                return await operation(self._shared)
            except StoreUnavailable as error:
                self._fall_back(error)
        return await operation(self._local)

    def _fall_back(self, error: StoreUnavailable) -> None:
        if self._probe is not None:  # many requests fail at once when Redis goes: one warning per outage
            return
        self._refused = isinstance(error, StoreCredentialsRejected)
        if self._refused:
            log.error("%s; caching in this replica's memory, and /readyz answers 503, until it accepts them", error)
        else:
            log.warning("shared cache lost, caching in this replica's memory until it answers again: %s", error)
        self._metrics.cache_fallback.set(1)
        self._metrics.cache_fallbacks.inc()
        self._probe = asyncio.create_task(self._wait_for_shared(), name="cache-probe")

    async def _wait_for_shared(self) -> None:
        while True:
            await asyncio.sleep(self._retry_s)
            with contextlib.suppress(StoreCredentialsRejected):  # still refused: wait on, as for an outage
                if await self._shared.ping():
                    break
        log.info("shared cache (%s) answers again; using it", self._shared.describe())
        self._metrics.cache_fallback.set(0)
        self._probe, self._refused = None, False

    async def get(self, key: str) -> bytes | None:
        return await self._run(lambda store: store.get(key))

    async def set(self, key: str, value: bytes, ttl_s: float) -> None:
        await self._run(lambda store: store.set(key, value, ttl_s))

    async def hashes(self, namespace: str) -> list[int]:
        return await self._run(lambda store: store.hashes(namespace))

    async def add_hash(self, namespace: str, phash: int, ttl_s: float) -> None:
        await self._run(lambda store: store.add_hash(namespace, phash, ttl_s))

    async def acquire_lock(self, name: str, ttl_s: float) -> str | None:
        return await self._run(lambda store: store.acquire_lock(name, ttl_s))

    async def release_lock(self, name: str, token: str) -> None:
        # A lock taken in Redis before an outage (or in memory during one) and released on the other backend is
        # not found there and stays until its TTL: a bounded wait for waiters, never two holders in one backend.
        await self._run(lambda store: store.release_lock(name, token))

    async def ping(self) -> bool:
        """Pings `shared` while it is in use, so that an idle replica's /readyz notices an outage too. True when
        Redis does not answer: the memory fallback does. False while Redis refuses the credentials: a wrong
        password is a configuration error that readiness must show (a rollout with it then stops at its first
        replica), where an outage of the one Redis every replica shares must not take them all out."""
        if self._probe is None:
            try:
                if not await self._shared.ping():
                    self._fall_back(StoreUnavailable(f"{self._shared.describe()} did not answer PING"))
            except StoreCredentialsRejected as error:
                self._fall_back(error)
        return not self._refused

    def describe(self) -> str:
        if self._probe is None:
            return self._shared.describe()
        lost = "refused the credentials" if self._refused else "unreachable"
        return f"memory (fallback: {self._shared.describe()} {lost})"

    async def close(self) -> None:
        if self._probe is not None:
            self._probe.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._probe
        await self._shared.close()
        await self._local.close()
