"""The overload guards the overload benchmark relies on: a worker whose outstanding jobs are expected to take
longer than ``max_backlog_s`` refuses new ones at once (429 upstream) instead of queueing them, and past
``max_in_flight`` requests in progress the HTTP layer answers 503 before reading the body."""

from __future__ import annotations

import asyncio
import json
import threading
from collections.abc import Callable
from typing import Any

import pytest
from starlette.types import Message, Receive, Scope, Send

from service.api.middleware import InFlightLimitMiddleware
from service.pool import Overloaded
from tests.service.test_pool import WAIT_S, Backend, admit, run, started


def test_a_worker_with_more_expected_work_than_allowed_refuses_at_once() -> None:
    backend = Backend()

    async def main() -> None:
        async with started(backend, devices=("cpu",), max_backlog_s=1e-9) as pool:
            assert await pool.submit("plan", 1, WAIT_S) == 2  # times the kind: a plan job now costs > 1e-9 s
            backend.gate.clear()
            (stuck,) = await admit(pool.submit("plan", 2, WAIT_S))
            await asyncio.to_thread(backend.wait_calls, 2)
            with pytest.raises(Overloaded) as info:
                await pool.submit("plan", 3, WAIT_S)  # the queue has room; the expected work does not
            assert info.value.retry_after_s >= 1
            backend.gate.set()
            assert await stuck == 4
            assert await pool.submit("plan", 5, WAIT_S) == 10  # the backlog drained with the job

    run(main())


def test_a_kind_is_timed_before_its_answer_is_back() -> None:
    """A caller that submits again the moment it has its answer must find the kind timed: were the time recorded
    after the answer went back, its next jobs would count as free and pass ``max_backlog_s``. The worker is held
    just after it hands its first answer back, where a late recording would not have happened yet."""
    backend = Backend()
    answered, resume = threading.Event(), threading.Event()

    async def main() -> None:
        async with started(backend, devices=("cpu",), max_backlog_s=1e-9) as pool:
            post = pool._post

            def post_then_hold(callback: Callable[..., None], *args: Any) -> None:
                post(callback, *args)
                if not answered.is_set():
                    answered.set()
                    resume.wait(WAIT_S)

            pool._post = post_then_hold
            try:
                assert await pool.submit("plan", 1, WAIT_S) == 2
                (queued,) = await admit(pool.submit("plan", 2, WAIT_S))  # waits: the worker is held
                with pytest.raises(Overloaded):
                    await pool.submit("plan", 3, WAIT_S)
            finally:
                resume.set()
            assert await queued == 4

    run(main())


def test_without_a_backlog_limit_only_the_queue_length_refuses() -> None:
    backend = Backend()

    async def main() -> None:
        async with started(backend, devices=("cpu",), queue_size=2) as pool:
            assert await pool.submit("plan", 1, WAIT_S) == 2
            backend.gate.clear()
            tasks = await admit(*(pool.submit("plan", payload, WAIT_S) for payload in (2, 3)))
            await asyncio.to_thread(backend.wait_calls, 2)
            backend.gate.set()
            assert await asyncio.gather(*tasks) == [4, 6]

    run(main())


async def _no_body() -> Message:
    return {"type": "http.request", "body": b"", "more_body": False}


def test_requests_past_the_in_flight_cap_get_503_with_retry_after_and_health_is_exempt() -> None:
    release = asyncio.Event()

    async def slow_app(scope: Scope, receive: Receive, send: Send) -> None:
        await release.wait()
        await send({"type": "http.response.start", "status": 200, "headers": []})
        await send({"type": "http.response.body", "body": b"ok"})

    limited = InFlightLimitMiddleware(slow_app, max_in_flight=1)

    async def call(path: str) -> list[Message]:
        sent: list[Message] = []

        async def send(message: Message) -> None:
            sent.append(message)

        await limited({"type": "http", "path": path, "method": "GET", "headers": []}, _no_body, send)
        return sent

    async def main() -> None:
        first = asyncio.ensure_future(call("/plan"))
        await asyncio.sleep(0)  # one loop turn: the first request is now in progress, held by the app
        refused = await call("/plan")
        assert refused[0]["status"] == 503 and (b"retry-after", b"1") in refused[0]["headers"]
        assert json.loads(refused[1]["body"])["error"]["code"] == "server_busy"
        health = asyncio.ensure_future(call("/livez"))  # exempt: it reaches the (held) app instead of a 503
        await asyncio.sleep(0)
        assert not health.done()
        release.set()
        assert (await first)[0]["status"] == 200 and (await health)[0]["status"] == 200
        assert limited.in_flight == 0

    asyncio.run(asyncio.wait_for(main(), WAIT_S))
