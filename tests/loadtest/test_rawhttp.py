"""The bare keep-alive client: answers counted by status, one connection per request in flight, latencies of one
request at a time exact on the fake server's virtual time, and a refused connection counted, not raised."""

from __future__ import annotations

import asyncio
import socket

import pytest

from clients.loadtest.payloads import LoadRequest
from clients.loadtest.rawhttp import open_loop, sequential, serialize
from tests.loadtest.fake_server import VirtualClock


def _raw(url: str, *paths: str) -> list[bytes]:
    return [serialize(url, LoadRequest("work", "GET", path)) for path in paths]


def test_one_at_a_time_each_latency_is_its_own_work(fake_service: tuple[str, VirtualClock]) -> None:
    url, clock = fake_service
    # Four on one connection: each answer's body is read to its end, or the next would read the rest of it.
    tally = asyncio.run(sequential(url, _raw(url, "/work/5", "/work/1", "/missing", "/work/3"), clock))
    assert tally.statuses == {200: 3, 404: 1}
    assert tally.latency.count == 4 and tally.connections == 1
    assert tally.latency.max_us == 5000 and tally.latency.min_us == 0  # the 404 took no virtual time
    assert tally.latency.quantile_ms(0.75) == pytest.approx(3.0, rel=1e-3)


def test_each_request_in_flight_gets_its_own_connection(fake_service: tuple[str, VirtualClock]) -> None:
    """Eight arrivals at once on a server that answers none until all eight wait: only eight connections, one a
    request, let the run finish; every answer is counted from its intended send."""
    url, _ = fake_service
    run = open_loop(url, _raw(url, *["/gather/eight/8"] * 8), [0.0] * 8)
    tally = asyncio.run(asyncio.wait_for(run, timeout=30.0))  # a shared connection would wait for ever
    assert tally.statuses == {200: 8}
    assert tally.connections == 8 and tally.latency.count == 8 and tally.send_lag.count == 8


def test_a_refused_connection_counts_as_status_0() -> None:
    with socket.socket() as probe:  # a port nothing listens on once the probe is closed
        probe.bind(("127.0.0.1", 0))
        url = f"http://127.0.0.1:{probe.getsockname()[1]}"
    tally = asyncio.run(open_loop(url, _raw(url, "/livez", "/livez"), [0.0, 0.0]))
    assert tally.statuses == {0: 2} and tally.latency.count == 2
