"""A fake service on loopback whose work takes virtual time, so that latencies are known exactly and no test
waits on the wall clock."""

from __future__ import annotations

import asyncio

from fastapi import FastAPI


class VirtualClock:
    """Time passes only when the fake server works (``advance``) or the driver waits for an arrival (``sleep``).

    With one request in flight at a time this is a discrete-event simulation of the run: exact and repeatable."""

    def __init__(self) -> None:
        self.t = 0.0

    def now(self) -> float:
        return self.t

    def advance(self, seconds: float) -> None:
        self.t += seconds

    async def sleep(self, seconds: float) -> None:
        self.t += seconds
        await asyncio.sleep(0)  # still yield, as a real wait would


def fake_app(clock: VirtualClock) -> FastAPI:
    app = FastAPI()
    arrived: dict[str, list[asyncio.Event]] = {}

    @app.get("/gather/{group}/{count}")
    async def gather(group: str, count: int) -> dict[str, bool]:
        """Answers no request of ``group`` until ``count`` of them are waiting at once: a client that sends them
        one after another, on one connection, never gets an answer."""
        events = arrived.setdefault(group, [])
        events.append(asyncio.Event())
        mine = events[-1]
        if len(events) == count:
            for event in events:
                event.set()
        await mine.wait()
        return {"ok": True}

    @app.get("/work/{ms}")
    async def work(ms: float) -> dict[str, bool]:
        clock.advance(ms / 1e3)
        return {"ok": True}

    return app
