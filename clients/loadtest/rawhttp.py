"""A bare HTTP/1.1 keep-alive client for figures where the client must cost far less than the server.

httpx spends more CPU per request than uvicorn does to answer ``/livez`` (on this 2-core machine it tops out near
the server's own rate), so a saturation figure measured through it would be the client's. In an open loop at half
that rate its ~3 ms of CPU a /plan (1.7 ms with its sync client) takes a third of a core from the server it
measures. Here each request is serialised once, up front, and a response costs one header parse and one body read.
"""

from __future__ import annotations

import asyncio
import time
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from urllib.parse import urlsplit

import httpx

from clients.loadtest.histogram import LatencyHistogram
from clients.loadtest.payloads import LoadRequest
from clients.loadtest.runner import START_LEAD_S, Clock, WallClock

_FAILED = (OSError, asyncio.IncompleteReadError, ValueError)
"""What a dropped or garbled connection raises in ``_exchange``."""


def serialize(base_url: str, request: LoadRequest) -> bytes:
    """The request's bytes on the wire, built by httpx (so multipart and JSON encode exactly as in a normal run)."""
    built = httpx.Request(
        request.method, base_url + request.path, files=request.files, data=request.data, json=request.json
    )
    body = built.read()
    head = [f"{request.method} {request.path} HTTP/1.1", f"Host: {built.url.netloc.decode()}"]
    head += [f"{name}: {value}" for name, value in built.headers.items() if name.lower() != "host"]
    if "content-length" not in built.headers:
        head.append(f"Content-Length: {len(body)}")
    return ("\r\n".join(head) + "\r\n\r\n").encode("latin-1") + body


async def _exchange(reader: asyncio.StreamReader, writer: asyncio.StreamWriter, raw: bytes) -> int:
    writer.write(raw)
    head = await reader.readuntil(b"\r\n\r\n")
    lines = head.split(b"\r\n")
    status = int(lines[0].split(b" ", 2)[1])
    length = 0
    for line in lines[1:]:
        name, _, value = line.partition(b":")
        if name.strip().lower() == b"content-length":
            length = int(value)
    if length:
        await reader.readexactly(length)
    return status


Connection = tuple[asyncio.StreamReader, asyncio.StreamWriter]


async def _connect(base_url: str) -> Connection:
    parts = urlsplit(base_url)
    return await asyncio.open_connection(parts.hostname, parts.port)


async def saturate(base_url: str, requests: Sequence[bytes], connections: int, duration_s: float) -> Counter[int]:
    """``connections`` keep-alive connections, each sending ``requests`` round robin back to back for
    ``duration_s``; the count of answers by status (key 0: a connection failed). Elapsed time is the caller's."""
    statuses: Counter[int] = Counter()
    stop = time.perf_counter() + duration_s

    async def connection(offset: int) -> None:
        reader, writer = await _connect(base_url)
        try:
            index = offset
            while time.perf_counter() < stop:
                statuses[await _exchange(reader, writer, requests[index % len(requests)])] += 1
                index += 1
        except _FAILED:
            statuses[0] += 1
        finally:
            writer.close()

    await asyncio.gather(*(connection(offset) for offset in range(connections)))
    return statuses


@dataclass
class RawTally:
    """What ``sequential`` or ``open_loop`` saw: latency of every request from its intended send time (a failed
    connection's too), how late the client itself sent each, answers by status (key 0: a connection failed), and
    how many connections it opened."""

    latency: LatencyHistogram = field(default_factory=LatencyHistogram)
    send_lag: LatencyHistogram = field(default_factory=LatencyHistogram)
    statuses: Counter[int] = field(default_factory=Counter)
    connections: int = 0


async def sequential(base_url: str, requests: Sequence[bytes], clock: Clock | None = None) -> RawTally:
    """``requests`` one after another on one keep-alive connection: the concurrency-1 latency of this client."""
    clock = clock or WallClock()
    tally = RawTally(connections=1)
    reader, writer = await _connect(base_url)
    try:
        for raw in requests:
            started = clock.now()
            try:
                tally.statuses[await _exchange(reader, writer, raw)] += 1
            except _FAILED:
                tally.statuses[0] += 1
                break
            finally:
                tally.latency.record(clock.now() - started)
    finally:
        writer.close()
    return tally


async def open_loop(
    base_url: str, requests: Sequence[bytes], schedule: Sequence[float], clock: Clock | None = None
) -> RawTally:
    """Send ``requests[i]`` at ``schedule[i]`` seconds from the start, whatever the answers before it did, each on
    an idle keep-alive connection or, when every one is busy, a new one (kept for later requests)."""
    clock = clock or WallClock()
    tally = RawTally()
    idle: list[Connection] = []
    start = clock.now() + START_LEAD_S

    async def one(raw: bytes, intended: float) -> None:
        tally.send_lag.record(clock.now() - intended)
        connection = idle.pop() if idle else None
        try:
            if connection is None:
                tally.connections += 1
                connection = await _connect(base_url)
            tally.statuses[await _exchange(*connection, raw)] += 1
            idle.append(connection)
        except _FAILED:
            tally.statuses[0] += 1
            if connection is not None:
                connection[1].close()
        finally:
            tally.latency.record(clock.now() - intended)

    tasks = []
    for raw, offset in zip(requests, schedule, strict=True):
        intended = start + float(offset)
        delay = intended - clock.now()
        if delay > 0:
            await clock.sleep(delay)
        tasks.append(asyncio.create_task(one(raw, intended)))
    await asyncio.gather(*tasks)
    for _, writer in idle:
        writer.close()
    return tally
