"""One ``aras loadtest`` invocation: render the payloads, fetch the risk maps /plan needs, then run (or step)."""

from __future__ import annotations

import asyncio
from dataclasses import dataclass, field
from typing import Any

import httpx

from clients.credentials import Credentials
from clients.loadtest import DEFAULT_TARGET_MS, Endpoint
from clients.loadtest.arrivals import poisson_schedule
from clients.loadtest.payloads import Payloads, render_shots, request_source
from clients.loadtest.report import summarize
from clients.loadtest.runner import client_for, run_open_loop
from clients.loadtest.step import step_load


@dataclass(frozen=True)
class LoadOptions:
    """What ``aras loadtest`` was asked for; ``shots`` distinct frames, scene ids changing every ``scene_every``."""

    endpoint: Endpoint = "mix"
    rate_rps: float = 20.0
    duration_s: float = 10.0
    concurrency: int | None = None
    target_ms: float = DEFAULT_TARGET_MS
    timeout_s: float = 10.0
    seed: int = 0
    shots: int = 16
    scene_every: int = 20
    credentials: Credentials = field(default_factory=Credentials)


async def riskmap_ids(client: httpx.AsyncClient, payloads: Payloads) -> list[str]:
    """One map per shot, made before the run (on scene ids of their own, so the run's scenes start cold)."""
    ids = []
    for index in range(len(payloads.shots)):
        request = payloads.riskmap(index, payloads.scene_id(-1 - index))
        response = await client.post(request.path, files=request.files, data=request.data)
        response.raise_for_status()
        ids.append(response.json()["riskmap_id"])
    return ids


class LoadSession:
    """The payloads and risk maps of one target, reused by every run against it (a step load has many)."""

    def __init__(self, client: httpx.AsyncClient, options: LoadOptions, payloads: Payloads) -> None:
        self.client, self.options, self.payloads = client, options, payloads
        self.ids: list[str] = []
        self.runs = 0

    async def prepare(self) -> None:
        if self.options.endpoint in ("plan", "mix"):
            self.ids = await riskmap_ids(self.client, self.payloads)

    async def run(self, rate_rps: float, duration_s: float | None = None) -> dict[str, Any]:
        """One open-loop run at ``rate_rps``; each run gets its own schedule seed and fresh scene ids."""
        options = self.options
        self.runs += 1
        payloads = Payloads(self.payloads.shots, f"{self.payloads.tag}r{self.runs}")
        source = request_source(options.endpoint, payloads, self.ids, options.scene_every)
        schedule = poisson_schedule(rate_rps, duration_s or options.duration_s, seed=options.seed + self.runs)
        tally = await run_open_loop(self.client, source, schedule, rate_rps, options.target_ms, options.concurrency)
        return {"endpoint": options.endpoint, **summarize(tally)}


async def _loadtest(url: str, options: LoadOptions, step: tuple[float, float] | None) -> dict[str, Any]:
    payloads = Payloads(render_shots(options.shots, seed=options.seed))
    async with client_for(url, options.concurrency, options.timeout_s, options.credentials.headers()) as client:
        session = LoadSession(client, options, payloads)
        await session.prepare()
        if step is None:
            return await session.run(options.rate_rps)
        factor, max_rps = step
        stepped = await step_load(session.run, options.rate_rps, factor, max_rps, options.target_ms)
        return {"endpoint": options.endpoint, "duration_s_per_step": options.duration_s, **stepped}


def run_loadtest(url: str, options: LoadOptions, step: tuple[float, float] | None = None) -> dict[str, Any]:
    """A single run, or with ``step = (factor, max_rps)`` a step load from ``options.rate_rps``."""
    return asyncio.run(_loadtest(url.rstrip("/"), options, step))
