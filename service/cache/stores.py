"""Byte stores behind the caches: in-process (one replica, tests) or Redis (shared by replicas, survives restarts).

Both keep values with a TTL and, per namespace, a short list of recent perceptual hashes for near-duplicate lookup.
"""

from __future__ import annotations

import math
import time
import uuid
from collections import OrderedDict
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Protocol
from urllib.parse import urlsplit, urlunsplit

import redis.asyncio
import redis.exceptions


class StoreUnavailable(Exception):  # noqa: N818 (the name is the HTTP layer's contract)
    """The store's backend cannot be reached; the HTTP layer answers 503 rather than computing uncached."""


class StoreCredentialsRejected(StoreUnavailable):
    """The backend answers but refuses the credentials (a wrong or missing password): a configuration error, which
    waiting does not mend, unlike an outage."""


class Store(Protocol):
    async def get(self, key: str) -> bytes | None:
        """The value stored under key, or None when absent or expired."""
        ...

    async def set(self, key: str, value: bytes, ttl_s: float) -> None: ...

    async def hashes(self, namespace: str) -> list[int]:
        """Unexpired hashes recorded in namespace, newest first, at most the store's per-namespace bound."""
        ...

    async def add_hash(self, namespace: str, phash: int, ttl_s: float) -> None: ...

    async def acquire_lock(self, name: str, ttl_s: float) -> str | None:
        """A token when the lock `name` was free (it is then held for ttl_s at most: a holder that dies cannot
        keep it), else None. Replicas sharing the store use it to compute a missing value once between them."""
        ...

    async def release_lock(self, name: str, token: str) -> None:
        """Free the lock if `token` still holds it; one that expired and was taken by another is left alone."""
        ...

    async def ping(self) -> bool:
        """Whether the backend answers (for readiness probes); raises StoreCredentialsRejected only, when it answers
        but refuses the credentials."""
        ...

    def describe(self) -> str:
        """The backend serving now, as /readyz reports it."""
        ...

    async def close(self) -> None: ...


def _check_ttl(ttl_s: float) -> None:
    if not (math.isfinite(ttl_s) and ttl_s > 0):
        raise ValueError(f"ttl_s must be a positive number of seconds, got {ttl_s}")


class MemoryStore:
    """An in-process LRU with lazy TTLs. Entries, namespaces and hashes per namespace are all bounded, so a
    long-running replica's memory cannot grow without bound."""

    def __init__(
        self, max_entries: int = 4096, max_hashes_per_namespace: int = 256, clock: Callable[[], float] = time.monotonic
    ) -> None:
        if max_entries < 1 or max_hashes_per_namespace < 1:
            raise ValueError("max_entries and max_hashes_per_namespace must be at least 1")
        self._max_entries = max_entries
        self._max_hashes = max_hashes_per_namespace
        self._clock = clock
        self._entries: OrderedDict[str, tuple[float, bytes]] = OrderedDict()
        """key → (expiry, value), least recently used first"""
        self._hashes: OrderedDict[str, OrderedDict[int, float]] = OrderedDict()
        """namespace → {hash: expiry} oldest first; namespaces least recently used first, at most max_entries"""
        self._locks: dict[str, tuple[float, str]] = {}
        """name → (expiry, token); an entry lives while its computation runs, which releases it when done"""

    async def get(self, key: str) -> bytes | None:
        item = self._entries.get(key)
        if item is None:
            return None
        expiry, value = item
        if expiry <= self._clock():
            del self._entries[key]
            return None
        self._entries.move_to_end(key)
        return value

    async def set(self, key: str, value: bytes, ttl_s: float) -> None:
        _check_ttl(ttl_s)
        self._entries[key] = (self._clock() + ttl_s, value)
        self._entries.move_to_end(key)
        while len(self._entries) > self._max_entries:
            self._entries.popitem(last=False)

    async def hashes(self, namespace: str) -> list[int]:
        recorded = self._hashes.get(namespace)
        if recorded is None:
            return []
        now = self._clock()
        for phash in [phash for phash, expiry in recorded.items() if expiry <= now]:
            del recorded[phash]
        if not recorded:
            del self._hashes[namespace]
            return []
        self._hashes.move_to_end(namespace)
        return list(reversed(recorded))

    async def add_hash(self, namespace: str, phash: int, ttl_s: float) -> None:
        _check_ttl(ttl_s)
        recorded = self._hashes.setdefault(namespace, OrderedDict())
        self._hashes.move_to_end(namespace)
        recorded.pop(phash, None)  # a re-recorded hash becomes the newest
        recorded[phash] = self._clock() + ttl_s
        while len(recorded) > self._max_hashes:
            recorded.popitem(last=False)
        while len(self._hashes) > self._max_entries:
            self._hashes.popitem(last=False)

    async def acquire_lock(self, name: str, ttl_s: float) -> str | None:
        _check_ttl(ttl_s)
        held = self._locks.get(name)
        if held is not None and held[0] > self._clock():
            return None
        token = uuid.uuid4().hex
        self._locks[name] = (self._clock() + ttl_s, token)
        return token

    async def release_lock(self, name: str, token: str) -> None:
        held = self._locks.get(name)
        if held is not None and held[1] == token:
            del self._locks[name]

    async def ping(self) -> bool:
        return True

    def describe(self) -> str:
        return "memory"

    async def close(self) -> None:
        self._entries.clear()
        self._hashes.clear()
        self._locks.clear()


def _redacted(url: str) -> str:
    """The URL without credentials or query, safe for error messages and logs."""
    parts = urlsplit(url)
    return urlunsplit((parts.scheme, parts.netloc.rpartition("@")[2], parts.path, "", ""))


def _ttl_ms(ttl_s: float) -> int:
    _check_ttl(ttl_s)
    return max(1, math.ceil(ttl_s * 1000))


def _now_ms() -> float:
    """Wall-clock milliseconds, as the hash scores must mean the same on every replica (so not a monotonic clock).
    Fractional, so hashes added within one millisecond still sort newest first."""
    return time.time_ns() / 1e6


# Delete the lock only while it still holds our token, in one step: a GET then DEL could delete a lock that
# expired in between and was taken by another replica.
_RELEASE_LOCK = "if redis.call('get', KEYS[1]) == ARGV[1] then return redis.call('del', KEYS[1]) end return 0"


class RedisStore:
    """A Redis-backed store shared by replicas. Values live under `{prefix}v:{key}` with a PX TTL; each
    namespace's hashes are a sorted set `{prefix}h:{namespace}` scored by expiry time (ms since the epoch), so
    expired members are dropped by score and the set itself expires once idle; locks are `{prefix}l:{name}`,
    taken with SET NX PX (so they expire) and released by a script that checks the holder's token."""

    def __init__(
        self, url: str, prefix: str = "aras:", max_hashes_per_namespace: int = 256, timeout_s: float = 1.0
    ) -> None:
        if max_hashes_per_namespace < 1:
            raise ValueError("max_hashes_per_namespace must be at least 1")
        self._client = redis.asyncio.Redis.from_url(url, socket_timeout=timeout_s, socket_connect_timeout=timeout_s)
        self._where = _redacted(url)
        self._prefix = prefix
        self._max_hashes = max_hashes_per_namespace
        self._release_lock = self._client.register_script(_RELEASE_LOCK)

    @contextmanager
    def _reaching(self, operation: str) -> Iterator[None]:
        # redis.exceptions.RedisError covers redis' own ConnectionError/TimeoutError and server errors;
        # OSError covers the builtin ConnectionError/TimeoutError a socket can raise directly.
        # A password Redis refuses reads as AuthenticationError (WRONGPASS), none where one is needed as NOAUTH.
        # Neither message holds the password.
        try:
            yield
        except redis.exceptions.AuthenticationError as exc:
            raise StoreCredentialsRejected(self._refused(operation, exc)) from exc
        except redis.exceptions.ResponseError as exc:
            if str(exc).startswith(("NOAUTH", "WRONGPASS")):
                raise StoreCredentialsRejected(self._refused(operation, exc)) from exc
            raise StoreUnavailable(f"redis at {self._where} failed during {operation}: {exc}") from exc
        except (redis.exceptions.RedisError, OSError) as exc:
            raise StoreUnavailable(f"redis at {self._where} failed during {operation}: {exc}") from exc

    def _refused(self, operation: str, exc: Exception) -> str:
        return f"redis at {self._where} refused the credentials of ARAS_REDIS_URL during {operation}: {exc}"

    async def get(self, key: str) -> bytes | None:
        with self._reaching("GET"):
            return await self._client.get(self._prefix + "v:" + key)

    async def set(self, key: str, value: bytes, ttl_s: float) -> None:
        ttl_ms = _ttl_ms(ttl_s)
        with self._reaching("SET"):
            await self._client.set(self._prefix + "v:" + key, value, px=ttl_ms)

    async def hashes(self, namespace: str) -> list[int]:
        with self._reaching("ZREVRANGEBYSCORE"):
            members = await self._client.zrevrangebyscore(
                self._prefix + "h:" + namespace, "+inf", f"({_now_ms()!r}", start=0, num=self._max_hashes
            )
        return [int(member) for member in members]

    async def add_hash(self, namespace: str, phash: int, ttl_s: float) -> None:
        ttl_ms = _ttl_ms(ttl_s)
        zset = self._prefix + "h:" + namespace
        now_ms = _now_ms()
        with self._reaching("ZADD"):
            # One MULTI/EXEC round trip: record, drop the expired, keep the newest, and let an idle set vanish.
            # (The set's own expiry follows the latest add, so mixing TTLs in one namespace can only drop hashes
            # early, which costs a cache miss, never a wrong answer.)
            await (
                self._client.pipeline(transaction=True)
                .zadd(zset, {str(phash): now_ms + ttl_ms})
                .zremrangebyscore(zset, "-inf", now_ms)
                .zremrangebyrank(zset, 0, -self._max_hashes - 1)
                .pexpire(zset, ttl_ms)
                .execute()
            )

    async def acquire_lock(self, name: str, ttl_s: float) -> str | None:
        ttl_ms = _ttl_ms(ttl_s)
        token = uuid.uuid4().hex
        with self._reaching("SET NX"):
            taken = await self._client.set(self._prefix + "l:" + name, token, nx=True, px=ttl_ms)
        return token if taken else None

    async def release_lock(self, name: str, token: str) -> None:
        with self._reaching("EVALSHA"):  # the script object loads itself again after a Redis restart
            await self._release_lock(keys=[self._prefix + "l:" + name], args=[token])

    async def ping(self) -> bool:
        try:
            with self._reaching("PING"):
                return bool(await self._client.ping())
        except StoreCredentialsRejected:
            raise
        except StoreUnavailable:
            return False

    def describe(self) -> str:
        return "redis"

    async def close(self) -> None:
        await self._client.aclose()
