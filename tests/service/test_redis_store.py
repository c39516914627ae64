from __future__ import annotations

import asyncio
import math
import time
import uuid
from collections.abc import Awaitable, Callable

import pytest
import redis
import redis.asyncio

from service.cache import CacheSettings, RedisStore, SceneCache, StoreUnavailable
from service.server import free_port
from tests.service.test_cache import (
    assert_a_dead_holders_lock_expires,
    assert_a_waiting_replica_takes_over,
    assert_lock_semantics,
    assert_riskmap_round_trip,
    assert_single_flight,
    assert_single_flight_across_replicas,
)

Scenario = Callable[[RedisStore, redis.asyncio.Redis, str], Awaitable[None]]


def run_on_redis(url: str, scenario: Scenario) -> None:
    """Run scenario(store, raw client, the store's key prefix) in a fresh event loop, the prefix fresh too so tests
    sharing the server cannot see each other's keys."""

    async def main() -> None:
        prefix = f"test:{uuid.uuid4().hex}:"
        store = RedisStore(url, prefix=prefix, max_hashes_per_namespace=3)
        raw = redis.asyncio.Redis.from_url(url)
        try:
            await scenario(store, raw, prefix)
        finally:
            await raw.aclose()
            await store.close()

    asyncio.run(main())


def test_values_are_stored_with_a_millisecond_ttl(redis_url: str) -> None:
    async def scenario(store: RedisStore, raw: redis.asyncio.Redis, prefix: str) -> None:
        assert await store.ping()
        assert await store.get("k") is None
        # A TTL no slow machine outlives during the test, with a fraction of a second that a TTL in whole seconds
        # would lose: its absolute expiry lies between the clock read before and after the SET, plus 30.125 s.
        before_ms = time.time() * 1000
        await store.set("k", b"\x00value", ttl_s=30.125)
        after_ms = time.time() * 1000
        assert await store.get("k") == b"\x00value"
        assert await raw.keys(prefix + "*") == [(prefix + "v:k").encode()]
        expires_ms = await raw.pexpiretime(prefix + "v:k")
        assert math.floor(before_ms) + 30_125 <= expires_ms <= math.ceil(after_ms) + 30_125

    run_on_redis(redis_url, scenario)


def test_hashes_come_newest_first_and_bounded(redis_url: str) -> None:
    async def scenario(store: RedisStore, raw: redis.asyncio.Redis, prefix: str) -> None:
        for phash in [1, 2, (1 << 64) - 1, 4, 5]:
            await store.add_hash("ns", phash, ttl_s=60)
        assert await store.hashes("ns") == [5, 4, (1 << 64) - 1]
        await store.add_hash("ns", 4, ttl_s=60)
        assert await store.hashes("ns") == [4, 5, (1 << 64) - 1]
        assert await store.hashes("other") == []

    run_on_redis(redis_url, scenario)


def test_expired_hashes_are_excluded_and_dropped(redis_url: str) -> None:
    async def scenario(store: RedisStore, raw: redis.asyncio.Redis, prefix: str) -> None:
        await store.add_hash("ns", 7, ttl_s=30)
        zset = prefix + "h:ns"
        assert await raw.keys(prefix + "*") == [zset.encode()]
        expiry_ms = await raw.zscore(zset, "7")
        assert expiry_ms == pytest.approx(time.time() * 1000 + 30_000, abs=5_000)
        assert 25_000 < await raw.pttl(zset) <= 30_000  # an idle namespace vanishes

        await raw.zadd(zset, {"8": time.time() * 1000 - 1})  # as if recorded 30 s ago with a 30 s TTL
        assert await store.hashes("ns") == [7]
        await store.add_hash("ns", 9, ttl_s=30)
        assert sorted(int(member) for member in await raw.zrange(zset, 0, -1)) == [7, 9]

    run_on_redis(redis_url, scenario)


def test_scene_cache_on_redis(redis_url: str) -> None:
    async def scenario(store: RedisStore, raw: redis.asyncio.Redis, prefix: str) -> None:
        cache = SceneCache(store, CacheSettings(hamming_k=6))
        first = 0xFEDC_BA98_7654_3210
        key = await cache.key_for("m", "p1", speed=1.0, lean=0.0, scene_id=None, frame_hash=first)
        assert await cache.key_for("m", "p1", speed=1.0, lean=0.0, scene_id=None, frame_hash=first ^ 0b111) == key
        await assert_single_flight(store)

    run_on_redis(redis_url, scenario)


def test_locks_on_redis_expire_and_only_their_holder_releases_them(redis_url: str) -> None:
    async def scenario(store: RedisStore, raw: redis.asyncio.Redis, prefix: str) -> None:
        await assert_lock_semantics(store)
        assert 0 < await raw.pttl(prefix + "l:k") <= 60_000  # a holder that dies cannot keep it
        await assert_a_dead_holders_lock_expires(store)

    run_on_redis(redis_url, scenario)


def test_single_flight_spans_replicas_sharing_redis(redis_url: str) -> None:
    async def scenario(store: RedisStore, raw: redis.asyncio.Redis, prefix: str) -> None:
        other = RedisStore(redis_url, prefix=prefix)  # another replica: its own connections, the same keys
        try:
            await assert_single_flight_across_replicas([store, other])
            await assert_a_waiting_replica_takes_over(store, other)
        finally:
            await other.close()

    run_on_redis(redis_url, scenario)


def test_riskmaps_on_redis(redis_url: str) -> None:
    async def scenario(store: RedisStore, raw: redis.asyncio.Redis, prefix: str) -> None:
        await assert_riskmap_round_trip(store)

    run_on_redis(redis_url, scenario)


def test_an_unreachable_redis_raises_store_unavailable() -> None:
    port = free_port()  # nothing listens here

    async def scenario() -> None:
        store = RedisStore(f"redis://user:secret@127.0.0.1:{port}/0", timeout_s=0.5)
        try:
            assert await store.ping() is False
            operations: list[Callable[[], Awaitable[object]]] = [
                lambda: store.get("k"),
                lambda: store.set("k", b"v", 1.0),
                lambda: store.hashes("ns"),
                lambda: store.add_hash("ns", 1, 1.0),
                lambda: store.acquire_lock("k", 1.0),
                lambda: store.release_lock("k", "token"),
            ]
            for operation in operations:
                with pytest.raises(StoreUnavailable, match=f"redis at redis://127.0.0.1:{port}/0") as raised:
                    await operation()
                assert "secret" not in str(raised.value)

            calls = 0

            async def compute() -> bytes:
                nonlocal calls
                calls += 1
                return b"v"

            with pytest.raises(StoreUnavailable):
                await SceneCache(store, CacheSettings()).get_or_compute("k", compute)
            assert calls == 0
        finally:
            await store.close()

    asyncio.run(scenario())
