from __future__ import annotations

import asyncio
import re
import time
from collections.abc import Awaitable, Callable, Sequence

import cv2
import numpy as np
import pytest

from service.cache import (
    CacheSettings,
    MemoryStore,
    RiskMapStore,
    SceneCache,
    Store,
    StoredRiskMap,
    bucket,
    hamming,
    perceptual_hash,
    scene_key,
)
from service.core.standing import StandingObstacle
from service.observability import Metrics, new_metrics


class FakeClock:
    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


class ReasonerCrashedError(Exception):
    pass


class GatedStore:
    """Delegates to a real store and sets `all_missed` once `misses` GETs have come back empty. SceneCache joins
    (or starts) the shared computation without awaiting after its GET, so by then every such caller has joined."""

    def __init__(self, inner: Store, misses: int) -> None:
        self.inner = inner
        self.misses = misses
        self.gets = 0
        self.all_missed = asyncio.Event()
        self.locks_refused = 0
        """acquire_lock calls that found the lock held: how a test knows a replica is waiting on another"""

    async def get(self, key: str) -> bytes | None:
        self.gets += 1
        value = await self.inner.get(key)
        if value is None:
            self.misses -= 1
            if self.misses <= 0:
                self.all_missed.set()
        return value

    async def set(self, key: str, value: bytes, ttl_s: float) -> None:
        await self.inner.set(key, value, ttl_s)

    async def hashes(self, namespace: str) -> list[int]:
        return await self.inner.hashes(namespace)

    async def add_hash(self, namespace: str, phash: int, ttl_s: float) -> None:
        await self.inner.add_hash(namespace, phash, ttl_s)

    async def acquire_lock(self, name: str, ttl_s: float) -> str | None:
        token = await self.inner.acquire_lock(name, ttl_s)
        self.locks_refused += token is None
        return token

    async def release_lock(self, name: str, token: str) -> None:
        await self.inner.release_lock(name, token)

    async def ping(self) -> bool:
        return await self.inner.ping()

    def describe(self) -> str:
        return self.inner.describe()

    async def close(self) -> None:
        await self.inner.close()


def cache_events(metrics: Metrics, cache: str, result: str) -> float:
    value = metrics.registry.get_sample_value("aras_cache_total", {"cache": cache, "result": result})
    return 0.0 if value is None else value


async def assert_single_flight(store: Store, callers: int = 32) -> None:
    """`callers` concurrent misses on one key run compute once and all get its value; the next call is a hit."""
    metrics = new_metrics()
    gate = GatedStore(store, misses=callers)
    cache = SceneCache(gate, CacheSettings(), metrics)
    calls = 0

    async def compute() -> bytes:
        nonlocal calls
        calls += 1
        await gate.all_missed.wait()
        return b"risk"

    results = await asyncio.gather(*(cache.get_or_compute("k", compute) for _ in range(callers)))
    assert calls == 1
    assert results == [(b"risk", False)] * callers
    assert await cache.get_or_compute("k", compute) == (b"risk", True)
    assert calls == 1
    assert cache_events(metrics, "scene", "miss") == callers
    assert cache_events(metrics, "scene", "hit") == 1


async def until(condition: Callable[[], bool], deadline_s: float = 10.0) -> None:
    """Poll `condition` on the event loop until it holds; fail past the deadline."""
    deadline = time.monotonic() + deadline_s
    while not condition():
        assert time.monotonic() < deadline, "the condition did not hold in time"
        await asyncio.sleep(0.005)


async def assert_single_flight_across_replicas(stores: Sequence[Store], callers: int = 32) -> None:
    """`callers` concurrent misses spread over one SceneCache per store (replicas sharing one backend) run compute
    once: it waits until every caller has missed, so all of them overlap it."""
    metrics = [new_metrics() for _ in stores]
    caches = [SceneCache(store, CacheSettings(), m) for store, m in zip(stores, metrics)]
    calls = 0

    async def compute() -> bytes:
        nonlocal calls
        calls += 1
        await until(lambda: sum(cache_events(m, "scene", "miss") for m in metrics) == callers)
        return b"risk"

    results = await asyncio.gather(*(caches[i % len(caches)].get_or_compute("k", compute) for i in range(callers)))
    assert calls == 1
    assert results == [(b"risk", False)] * callers
    assert [cache_events(m, "scene", "miss") for m in metrics] == [callers / len(stores)] * len(stores)
    assert [await cache.get_or_compute("k", compute) for cache in caches] == [(b"risk", True)] * len(caches)


async def assert_a_waiting_replica_takes_over(holder: Store, waiter: Store) -> None:
    """The lock freed without a value (the holder's computation failed) hands the computation to a replica that
    was waiting: it computes itself rather than waiting for a value that will never come."""
    gate = GatedStore(waiter, misses=1)
    first, second = SceneCache(holder, CacheSettings()), SceneCache(gate, CacheSettings())
    holding = asyncio.Event()

    async def failing() -> bytes:
        holding.set()
        await until(lambda: gate.locks_refused > 0)
        raise ReasonerCrashedError("reasoner crashed")

    async def working() -> bytes:
        return b"ok"

    failed = asyncio.create_task(first.get_or_compute("handed-over", failing))
    await asyncio.wait_for(holding.wait(), timeout=10.0)
    assert await second.get_or_compute("handed-over", working) == (b"ok", False)
    with pytest.raises(ReasonerCrashedError):
        await failed


async def assert_a_dead_holders_lock_expires(store: Store) -> None:
    """A lock whose holder died (taken, never released) holds the key until its TTL, then a waiter computes."""
    cache = SceneCache(store, CacheSettings(lock_ttl_s=5.0))
    assert await store.acquire_lock("orphaned", ttl_s=0.2) is not None  # the dead replica's claim
    calls = 0

    async def compute() -> bytes:
        nonlocal calls
        calls += 1
        return b"risk"

    assert await asyncio.wait_for(cache.get_or_compute("orphaned", compute), timeout=5.0) == (b"risk", False)
    assert calls == 1


async def assert_lock_semantics(store: Store) -> None:
    """One holder at a time; only the holder's token releases; a released lock can be taken again."""
    token = await store.acquire_lock("k", ttl_s=60)
    assert token is not None
    assert await store.acquire_lock("k", ttl_s=60) is None
    assert await store.acquire_lock("other", ttl_s=60) is not None  # locks are per name
    await store.release_lock("k", "not-the-token")
    assert await store.acquire_lock("k", ttl_s=60) is None
    await store.release_lock("k", token)
    again = await store.acquire_lock("k", ttl_s=60)
    assert again is not None and again != token
    await store.release_lock("k", token)  # a stale token frees nothing
    assert await store.acquire_lock("k", ttl_s=60) is None


def sample_riskmap() -> StoredRiskMap:
    cost = np.zeros((360, 640), dtype=np.float32)
    cost[200:260, 100:220] = 2.25
    cost[250:300, 400:500] = 1.5
    cost[300, 0] = -0.0  # every bit survives, not just the value
    ok, jpeg = cv2.imencode(".jpg", np.full((360, 640, 3), 90, dtype=np.uint8))
    assert ok
    meta: dict[str, object] = {"hazards": [{"kind": "pothole", "cost": 2.25}], "reasoning": "wet patch", "fx": 457.0}
    cone = StandingObstacle("traffic cone", x=0.4, y=1.1, z=9.5, radius=0.2)
    return StoredRiskMap(cost=cost, max_cost=5.0, frame_image=jpeg.tobytes(), meta=meta, obstacles=(cone,))


async def assert_riskmap_round_trip(store: Store) -> None:
    metrics = new_metrics()
    riskmaps = RiskMapStore(store, ttl_s=60.0, metrics=metrics)
    record = sample_riskmap()
    riskmap_id = await riskmaps.put(record)
    assert re.fullmatch("[0-9a-f]{32}", riskmap_id)
    loaded = await riskmaps.get(riskmap_id)
    assert loaded is not None
    assert loaded.cost.dtype == np.float32
    assert loaded.cost.tobytes() == record.cost.tobytes()
    assert loaded.max_cost == record.max_cost
    assert loaded.obstacles == record.obstacles
    assert loaded.frame_image == record.frame_image
    assert loaded.meta == record.meta
    assert await riskmaps.get("0" * 32) is None
    assert cache_events(metrics, "riskmap", "hit") == 1
    assert cache_events(metrics, "riskmap", "miss") == 1


def run(scenario: Callable[[], Awaitable[None]]) -> None:
    asyncio.run(scenario())


# MemoryStore


def test_memory_store_evicts_the_least_recently_used_entry() -> None:
    async def scenario() -> None:
        store = MemoryStore(max_entries=2)
        await store.set("a", b"1", 60)
        await store.set("b", b"2", 60)
        assert await store.get("a") == b"1"  # now b is the least recently used
        await store.set("c", b"3", 60)
        assert await store.get("b") is None
        assert await store.get("a") == b"1"
        assert await store.get("c") == b"3"

    run(scenario)


def test_memory_store_expires_entries_on_read_and_frees_their_slot() -> None:
    async def scenario() -> None:
        clock = FakeClock()
        store = MemoryStore(max_entries=2, clock=clock)
        await store.set("short", b"s", 10)
        await store.set("long", b"l", 100)
        clock.now = 9.9
        assert await store.get("short") == b"s"
        clock.now = 10.0
        assert await store.get("short") is None
        await store.set("new", b"n", 100)  # fits without evicting "long": the expired entry was removed
        assert await store.get("long") == b"l"
        assert await store.get("new") == b"n"

    run(scenario)


def test_memory_store_keeps_the_newest_hashes_per_namespace() -> None:
    async def scenario() -> None:
        store = MemoryStore(max_hashes_per_namespace=3)
        for phash in range(1, 6):
            await store.add_hash("ns", phash, 60)
        assert await store.hashes("ns") == [5, 4, 3]
        await store.add_hash("ns", 3, 60)
        assert await store.hashes("ns") == [3, 5, 4]
        assert await store.hashes("other") == []

    run(scenario)


def test_memory_store_hashes_expire() -> None:
    async def scenario() -> None:
        clock = FakeClock()
        store = MemoryStore(clock=clock)
        await store.add_hash("ns", 1, 10)
        clock.now = 5.0
        await store.add_hash("ns", 2, 10)
        clock.now = 10.0
        assert await store.hashes("ns") == [2]
        clock.now = 15.0
        assert await store.hashes("ns") == []

    run(scenario)


def test_memory_store_bounds_the_number_of_namespaces() -> None:
    async def scenario() -> None:
        store = MemoryStore(max_entries=2)
        await store.add_hash("a", 1, 60)
        await store.add_hash("b", 2, 60)
        assert await store.hashes("a") == [1]  # now b is the least recently used namespace
        await store.add_hash("c", 3, 60)
        assert await store.hashes("b") == []
        assert await store.hashes("a") == [1]
        assert await store.hashes("c") == [3]

    run(scenario)


def test_memory_store_locks() -> None:
    run(lambda: assert_lock_semantics(MemoryStore()))


def test_memory_store_locks_expire() -> None:
    async def scenario() -> None:
        clock = FakeClock()
        store = MemoryStore(clock=clock)
        assert await store.acquire_lock("k", ttl_s=10) is not None
        clock.now = 9.9
        assert await store.acquire_lock("k", ttl_s=10) is None
        clock.now = 10.0  # the holder never released it: it died
        assert await store.acquire_lock("k", ttl_s=10) is not None

    run(scenario)


@pytest.mark.parametrize("ttl_s", [0.0, -1.0, float("nan"), float("inf")])
def test_memory_store_rejects_a_meaningless_ttl(ttl_s: float) -> None:
    store = MemoryStore()
    with pytest.raises(ValueError, match="ttl_s"):
        asyncio.run(store.set("k", b"v", ttl_s))
    with pytest.raises(ValueError, match="ttl_s"):
        asyncio.run(store.add_hash("ns", 1, ttl_s))
    with pytest.raises(ValueError, match="ttl_s"):
        asyncio.run(store.acquire_lock("k", ttl_s))


# Keys


def textured_scene(seed: int) -> np.ndarray:
    """A smooth random texture, like a road scene at the scale pHash looks at (32×32)."""
    coarse = np.random.default_rng(seed).random((45, 80, 3)).astype(np.float32)
    return (cv2.resize(coarse, (640, 360), interpolation=cv2.INTER_CUBIC).clip(0, 1) * 255).astype(np.uint8)


def test_perceptual_hash_survives_jpeg_and_noise_but_not_a_new_view() -> None:
    k = CacheSettings().hamming_k
    frame = textured_scene(0)
    phash = perceptual_hash(frame)
    assert 0 <= phash < 1 << 64
    assert perceptual_hash(frame.copy()) == phash

    ok, jpeg = cv2.imencode(".jpg", frame, [cv2.IMWRITE_JPEG_QUALITY, 80])
    assert ok
    assert hamming(perceptual_hash(cv2.imdecode(jpeg, cv2.IMREAD_COLOR)), phash) <= k
    noise = np.random.default_rng(1).normal(0.0, 4.0, frame.shape)
    assert hamming(perceptual_hash((frame + noise).clip(0, 255).astype(np.uint8)), phash) <= k

    assert hamming(perceptual_hash(np.roll(frame, 160, axis=1)), phash) > k
    assert hamming(perceptual_hash(textured_scene(1)), phash) > k


def test_perceptual_hash_rejects_non_bgr_frames() -> None:
    with pytest.raises(ValueError, match="BGR"):
        perceptual_hash(np.zeros((32, 32), dtype=np.uint8))
    with pytest.raises(ValueError, match="BGR"):
        perceptual_hash(np.zeros((32, 32, 3), dtype=np.float32))


def test_hamming_bucket_and_scene_key() -> None:
    assert hamming(0b1011, 0b0001) == 2
    assert hamming((1 << 64) - 1, 0) == 64
    assert bucket(3.9, 2.0) == 1
    assert bucket(4.0, 2.0) == 2
    assert bucket(-0.05, 0.1) == -1
    assert scene_key("m", "p1", "id:x", 3, -1) == "m|p1|id:x|v3|l-1"
    with pytest.raises(ValueError, match="width"):
        bucket(1.0, 0.0)
    with pytest.raises(ValueError, match="non-finite"):
        bucket(float("nan"), 1.0)


# SceneCache keys


def test_key_for_a_client_scene_id() -> None:
    async def scenario() -> None:
        store = MemoryStore()
        cache = SceneCache(store, CacheSettings())
        key = await cache.key_for("m", "p1", speed=5.0, lean=-0.05, scene_id="abc", frame_hash=None)
        assert key == "m|p1|id:abc|v2|l-1"
        assert await store.hashes("m|p1|v2|l-1") == []  # a named scene records no hash

    run(scenario)


def test_key_for_snaps_near_duplicate_frames_to_the_first_hash() -> None:
    async def scenario() -> None:
        cache = SceneCache(MemoryStore(), CacheSettings(hamming_k=6))
        first = 0x0123_4567_89AB_CDEF
        near = first ^ 0b10_0101  # 3 bits
        far = first ^ 0x7F  # 7 bits

        key = await cache.key_for("m", "p1", speed=5.0, lean=0.0, scene_id=None, frame_hash=first)
        assert key == "m|p1|ph:0123456789abcdef|v2|l0"
        assert await cache.key_for("m", "p1", speed=5.9, lean=0.0, scene_id=None, frame_hash=near) == key
        assert await cache.key_for("m", "p1", speed=5.0, lean=0.0, scene_id=None, frame_hash=far) != key
        other_speed = await cache.key_for("m", "p1", speed=6.0, lean=0.0, scene_id=None, frame_hash=near)
        assert other_speed == f"m|p1|ph:{near:016x}|v3|l0"  # another ride state is another namespace
        other_prompt = await cache.key_for("m", "p2", speed=5.0, lean=0.0, scene_id=None, frame_hash=near)
        assert other_prompt == f"m|p2|ph:{near:016x}|v2|l0"

    run(scenario)


def test_key_for_picks_the_closest_recorded_hash() -> None:
    async def scenario() -> None:
        store = MemoryStore()
        cache = SceneCache(store, CacheSettings(hamming_k=6))
        await store.add_hash("m|p1|v0|l0", 0b0000, 60)
        await store.add_hash("m|p1|v0|l0", 0b1111, 60)
        key = await cache.key_for("m", "p1", speed=0.0, lean=0.0, scene_id=None, frame_hash=0b0011_0111)
        assert key == f"m|p1|ph:{0b1111:016x}|v0|l0"

    run(scenario)


@pytest.mark.parametrize(("scene_id", "frame_hash"), [(None, None), ("abc", 1), (None, -1), (None, 1 << 64)], ids=str)
def test_key_for_rejects_bad_scene_arguments(scene_id: str | None, frame_hash: int | None) -> None:
    cache = SceneCache(MemoryStore(), CacheSettings())
    with pytest.raises(ValueError):
        asyncio.run(cache.key_for("m", "p1", speed=0.0, lean=0.0, scene_id=scene_id, frame_hash=frame_hash))


# SceneCache.get_or_compute


def test_concurrent_misses_share_one_computation() -> None:
    run(lambda: assert_single_flight(MemoryStore()))


def test_concurrent_misses_on_replicas_sharing_a_store_share_one_computation() -> None:
    store = MemoryStore()
    run(lambda: assert_single_flight_across_replicas([store, store]))


def test_a_replica_waiting_on_a_failed_computation_takes_over() -> None:
    store = MemoryStore()
    run(lambda: assert_a_waiting_replica_takes_over(store, store))


def test_a_dead_holders_lock_expires() -> None:
    run(lambda: assert_a_dead_holders_lock_expires(MemoryStore()))


def test_a_failed_computation_reaches_every_waiter_and_is_not_stored() -> None:
    async def scenario() -> None:
        store = MemoryStore()
        gate = GatedStore(store, misses=4)
        cache = SceneCache(gate, CacheSettings())
        calls = 0

        async def failing() -> bytes:
            nonlocal calls
            calls += 1
            await gate.all_missed.wait()
            raise ReasonerCrashedError("reasoner crashed")

        results = await asyncio.gather(*(cache.get_or_compute("k", failing) for _ in range(4)), return_exceptions=True)
        assert calls == 1
        assert isinstance(results[0], ReasonerCrashedError)
        assert all(result is results[0] for result in results)
        assert await store.get("k") is None

        async def working() -> bytes:
            return b"ok"

        assert await cache.get_or_compute("k", working) == (b"ok", False)
        assert await store.get("k") == b"ok"

    run(scenario)


def test_store_if_false_keeps_the_value_out_of_the_cache() -> None:
    async def scenario() -> None:
        store = MemoryStore()
        cache = SceneCache(store, CacheSettings())
        values = iter([b"degraded", b"good"])

        async def compute() -> bytes:
            return next(values)

        def keep(value: bytes) -> bool:
            return value != b"degraded"

        assert await cache.get_or_compute("k", compute, store_if=keep) == (b"degraded", False)
        assert await store.get("k") is None
        assert await cache.get_or_compute("k", compute, store_if=keep) == (b"good", False)
        assert await cache.get_or_compute("k", compute, store_if=keep) == (b"good", True)

    run(scenario)


def test_an_expired_answer_is_computed_again() -> None:
    async def scenario() -> None:
        clock = FakeClock()
        cache = SceneCache(MemoryStore(clock=clock), CacheSettings(ttl_s=10.0))
        calls = 0

        async def compute() -> bytes:
            nonlocal calls
            calls += 1
            return b"answer %d" % calls

        assert await cache.get_or_compute("k", compute) == (b"answer 1", False)
        clock.now = 9.0
        assert await cache.get_or_compute("k", compute) == (b"answer 1", True)
        clock.now = 10.0
        assert await cache.get_or_compute("k", compute) == (b"answer 2", False)

    run(scenario)


def test_cancelling_one_waiter_leaves_the_computation_to_the_others() -> None:
    async def scenario() -> None:
        gate = GatedStore(MemoryStore(), misses=3)
        cache = SceneCache(gate, CacheSettings())
        release = asyncio.Event()
        calls = 0

        async def compute() -> bytes:
            nonlocal calls
            calls += 1
            await release.wait()
            return b"risk"

        waiters = [asyncio.create_task(cache.get_or_compute("k", compute)) for _ in range(3)]
        await gate.all_missed.wait()
        waiters[0].cancel()
        with pytest.raises(asyncio.CancelledError):
            await waiters[0]
        release.set()
        assert await asyncio.gather(*waiters[1:]) == [(b"risk", False)] * 2
        assert calls == 1
        assert await cache.get_or_compute("k", compute) == (b"risk", True)

    run(scenario)


# RiskMapStore


def test_riskmap_round_trip() -> None:
    run(lambda: assert_riskmap_round_trip(MemoryStore()))


def test_riskmap_malformed_ids_are_not_looked_up() -> None:
    async def scenario() -> None:
        metrics = new_metrics()
        gate = GatedStore(MemoryStore(), misses=1)
        riskmaps = RiskMapStore(gate, ttl_s=60.0, metrics=metrics)
        riskmap_id = await riskmaps.put(sample_riskmap())
        for malformed in ["", riskmap_id.upper(), riskmap_id[:-1], riskmap_id + "0", "../" + riskmap_id[3:]]:
            assert await riskmaps.get(malformed) is None
        assert gate.gets == 0
        assert cache_events(metrics, "riskmap", "miss") == 0

    run(scenario)


def test_riskmaps_expire() -> None:
    async def scenario() -> None:
        clock = FakeClock()
        riskmaps = RiskMapStore(MemoryStore(clock=clock), ttl_s=30.0)
        riskmap_id = await riskmaps.put(sample_riskmap())
        clock.now = 29.0
        assert await riskmaps.get(riskmap_id) is not None
        clock.now = 30.0
        assert await riskmaps.get(riskmap_id) is None

    run(scenario)


def test_a_riskmap_just_put_or_fetched_is_not_decoded_again(monkeypatch: pytest.MonkeyPatch) -> None:
    """/plan asks for the map a client has just made: the decoded record is kept, while the store holds it."""
    import service.cache.riskmaps as riskmaps_module

    decoded: list[bytes] = []
    decode = riskmaps_module.deserialize
    monkeypatch.setattr(riskmaps_module, "deserialize", lambda blob: decoded.append(blob) or decode(blob))

    async def scenario() -> None:
        clock = FakeClock()
        store = MemoryStore(clock=clock)
        record = sample_riskmap()
        riskmaps = RiskMapStore(store, ttl_s=30.0)
        riskmap_id = await riskmaps.put(record)
        assert await riskmaps.get(riskmap_id) is record and await riskmaps.get(riskmap_id) is record
        assert decoded == []
        # Another replica sharing the store decodes it once, then keeps it too.
        other = RiskMapStore(store, ttl_s=30.0)
        first = await other.get(riskmap_id)
        assert first is not None and await other.get(riskmap_id) is first and len(decoded) == 1
        # More maps made since push it out; it is decoded again while the store still has it.
        for _ in range(RiskMapStore._RECENT):
            await riskmaps.put(record)
        again = await riskmaps.get(riskmap_id)
        assert again is not None and again is not record and len(decoded) == 2
        clock.now = 30.0
        assert await riskmaps.get(riskmap_id) is None  # kept decoded or not, it expires with the store's copy

    run(scenario)


def test_riskmap_rejects_a_cost_that_is_not_a_2d_map() -> None:
    record = sample_riskmap()
    flat = StoredRiskMap(cost=record.cost.ravel(), max_cost=5.0, frame_image=b"", meta={})
    with pytest.raises(ValueError, match="cost"):
        asyncio.run(RiskMapStore(MemoryStore(), ttl_s=60.0).put(flat))
