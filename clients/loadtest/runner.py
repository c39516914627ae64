"""The open-loop driver: sends each request at its scheduled time, whatever the answers before it did.

Latency runs from the *intended* send time to the answer. A server (or client) stall therefore shows up in every
request it held back, not just the one that hit it; the client's own lateness is kept too (``send_lag``), so a run
whose generator could not keep up says so. An optional cap on requests in flight makes arrivals wait for a slot;
that wait also counts.
"""

from __future__ import annotations

import asyncio
import json
import time
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Protocol

import httpx

from clients.loadtest.histogram import LatencyHistogram
from clients.loadtest.payloads import LoadRequest, RequestSource

SHED_STATUSES = frozenset({429, 503})
START_LEAD_S = 0.05
"""The schedule starts this long after the call, so the first arrivals are not late by set-up time."""


class Clock(Protocol):
    """Where the driver reads the time and waits for an arrival: the wall clock, or a test's virtual one."""

    def now(self) -> float: ...

    async def sleep(self, seconds: float) -> None: ...


class WallClock:
    def now(self) -> float:
        return time.perf_counter()

    async def sleep(self, seconds: float) -> None:
        await asyncio.sleep(seconds)


@dataclass
class Tally:
    """Everything one run saw, accumulated as answers arrive."""

    target_s: float
    latency: LatencyHistogram = field(default_factory=LatencyHistogram)
    """Every request, from its intended send time to its answer (or timeout, or transport failure)."""
    admitted: LatencyHistogram = field(default_factory=LatencyHistogram)
    """2xx answers only: what the requests the server accepted cost."""
    by_endpoint: dict[str, LatencyHistogram] = field(default_factory=dict)
    """2xx answers per endpoint."""
    send_lag: LatencyHistogram = field(default_factory=LatencyHistogram)
    """How late the client itself sent each request; large values mean the generator was the bottleneck."""
    classes: Counter[str] = field(default_factory=Counter)
    """2xx, 4xx, 5xx..., timeout, transport."""
    statuses: Counter[int] = field(default_factory=Counter)
    shed_with_retry_after: int = 0
    good: int = 0
    """2xx within the latency target."""
    cache_hits: int = 0
    cache_lookups: int = 0
    offered_rps: float = 0.0
    scheduled_s: float = 0.0
    """The schedule's length (the run's nominal duration)."""
    span_s: float = 0.0
    """From the schedule's start to the last answer."""

    @property
    def total(self) -> int:
        return self.latency.count

    def record(self, request: LoadRequest, outcome: str, latency_s: float, response: httpx.Response | None) -> None:
        self.latency.record(latency_s)
        self.classes[outcome] += 1
        if response is None:
            return
        self.statuses[response.status_code] += 1
        if response.status_code in SHED_STATUSES and "retry-after" in response.headers:
            self.shed_with_retry_after += 1
        if outcome != "2xx":
            return
        self.admitted.record(latency_s)
        self.by_endpoint.setdefault(request.endpoint, LatencyHistogram()).record(latency_s)
        self.good += latency_s <= self.target_s
        hit = cache_hit(request.endpoint, response)
        if hit is not None:
            self.cache_lookups += 1
            self.cache_hits += hit


def cache_hit(endpoint: str, response: httpx.Response) -> bool | None:
    """Whether the answer came from the scene cache: /reason's ``cached``, or /riskmap's ``reason.cached`` when the
    map asked the reasoner; None when the answer says nothing about the cache."""
    if endpoint not in ("reason", "riskmap"):
        return None
    try:
        body = json.loads(response.content)
        if endpoint == "reason":
            return bool(body["cached"])
        reason = body["reason"]
        return bool(reason["cached"]) if reason.get("source") == "reasoner" else None
    except (ValueError, KeyError, TypeError):
        return None


def status_class(status: int) -> str:
    return f"{status // 100}xx"


def client_for(
    url: str, concurrency: int | None, timeout_s: float, headers: dict[str, str] | None = None
) -> httpx.AsyncClient:
    """One connection per request in flight: with a cap, at most that many; without, as many as arrivals need.
    ``headers`` go with every request (the API key's)."""
    limits = httpx.Limits(max_connections=concurrency, max_keepalive_connections=concurrency or 1024)
    return httpx.AsyncClient(base_url=url, timeout=httpx.Timeout(timeout_s), limits=limits, headers=headers)


async def send(client: httpx.AsyncClient, request: LoadRequest) -> tuple[str, httpx.Response | None]:
    """Send one request; the outcome is its status class, ``timeout`` or ``transport`` (both errors)."""
    try:
        response = await client.request(
            request.method, request.path, files=request.files, data=request.data, json=request.json
        )
    except httpx.TimeoutException:
        return "timeout", None
    except httpx.TransportError:
        return "transport", None
    return status_class(response.status_code), response


async def run_open_loop(
    client: httpx.AsyncClient,
    source: RequestSource,
    schedule: Sequence[float],
    offered_rps: float,
    target_ms: float,
    concurrency: int | None = None,
    clock: Clock | None = None,
) -> Tally:
    """Send ``source(i)`` at ``schedule[i]`` seconds from the start and tally every answer."""
    clock = clock or WallClock()
    tally = Tally(target_s=target_ms / 1e3, offered_rps=offered_rps)
    tally.scheduled_s = float(schedule[-1]) if len(schedule) else 0.0
    slots = asyncio.Semaphore(concurrency) if concurrency else None
    pending: set[asyncio.Task[None]] = set()
    start = clock.now() + START_LEAD_S
    last_done = start

    async def one(request: LoadRequest, intended: float) -> None:
        nonlocal last_done
        try:
            tally.send_lag.record(clock.now() - intended)
            outcome, response = await send(client, request)
            done = clock.now()
            tally.record(request, outcome, done - intended, response)
            last_done = max(last_done, done)
        finally:
            if slots is not None:
                slots.release()

    for index, offset in enumerate(schedule):
        request = source(index)  # built before the wait, so building it does not make the send late
        intended = start + float(offset)
        if slots is not None:
            await slots.acquire()  # waiting for a slot is part of this request's latency
        delay = intended - clock.now()
        if delay > 0:
            await clock.sleep(delay)
        task = asyncio.create_task(one(request, intended))
        pending.add(task)
        task.add_done_callback(pending.discard)
    if pending:
        await asyncio.gather(*pending)
    tally.span_s = max(last_done - start, tally.scheduled_s)
    return tally
