from __future__ import annotations

import asyncio
import shutil
import socket
import subprocess
import time
import uuid
from collections.abc import Awaitable, Callable, Iterator
from pathlib import Path

import pytest
import redis
import redis.asyncio

from service.cache import CacheSettings, RedisStore, SceneCache, StoreUnavailable
from tests.service.test_cache import assert_riskmap_round_trip, assert_single_flight


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def wait_for_ping(process: subprocess.Popen[bytes], port: int, log: Path, deadline_s: float = 10.0) -> None:
    client = redis.Redis(host="127.0.0.1", port=port, socket_timeout=0.5, socket_connect_timeout=0.5)
    deadline = time.monotonic() + deadline_s
    try:
        while True:
            if process.poll() is not None:
                pytest.fail(f"redis-server exited with {process.returncode}:\n{log.read_text()}")
            try:
                if client.ping():
                    return
            except redis.exceptions.ConnectionError:
                pass
            if time.monotonic() > deadline:
                pytest.fail(f"redis-server did not answer PING within {deadline_s} s:\n{log.read_text()}")
            time.sleep(0.02)  # polling a starting server, bounded by the deadline above
    finally:
        client.close()


@pytest.fixture(scope="module")
def redis_url(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """A throwaway redis-server on a free loopback port, without persistence."""
    server = shutil.which("redis-server")
    if server is None:
        pytest.fail("redis-server is required: apt-get install redis-server")
    port = free_port()
    log = tmp_path_factory.mktemp("redis") / "redis.log"
    with log.open("wb") as log_file:
        process = subprocess.Popen(
            [server, "--port", str(port), "--bind", "127.0.0.1", "--save", "", "--appendonly", "no"],
            stdout=log_file,
            stderr=subprocess.STDOUT,
        )
    try:
        wait_for_ping(process, port, log)
        yield f"redis://127.0.0.1:{port}/0"
    finally:
        process.terminate()
        try:
            process.wait(timeout=10)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()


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
        await store.set("k", b"\x00value", ttl_s=0.2)
        assert await store.get("k") == b"\x00value"
        assert await raw.keys(prefix + "*") == [(prefix + "v:k").encode()]
        assert 0 < await raw.pttl(prefix + "v:k") <= 200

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
