"""``aras bench overload``: twice the highest sustainable rate for a minute, then the sustainable rate again.

The service should shed what it cannot serve (429/503 with Retry-After) while what it admits keeps a bounded
latency, survive, keep its resident memory bounded, and serve normally afterwards. The sustainable rate is found
by a step load (``clients.loadtest.step``) unless given. Memory is read from /proc, so the figures need the
server this command starts (with ``--url`` they are left out). That server runs niced: client and server share
the machine, and at twice its capacity the server would otherwise starve the client, whose late sends and
reads would then be counted as the server's latency.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
from typing import Any

import httpx

from clients.loadtest import Endpoint
from clients.loadtest.payloads import Payloads, render_shots
from clients.loadtest.runner import client_for
from clients.loadtest.session import LoadOptions, LoadSession
from clients.loadtest.step import step_load
from service.bench.served import memory_kib
from service.server import serving_in_process

MEMORY_SAMPLE_S = 0.5
SERVER_NICE = 10
SHED_FIELDS = ("429", "503")
KEPT = (
    "offered_rps",
    "achieved_rps",
    "ok_rps",
    "p50_ms",
    "p99_ms",
    "max_ms",
    "error_rate",
    "errors_by_class",
    "statuses",
    "shed_with_retry_after",
    "goodput_rps",
    "send_lag_p99_ms",
)


async def _sample_memory(pid: int, peak: dict[str, int]) -> None:
    """Keep the highest VmRSS seen until cancelled."""
    while True:
        peak["VmRSS"] = max(peak.get("VmRSS", 0), memory_kib(pid)["VmRSS"])
        await asyncio.sleep(MEMORY_SAMPLE_S)


def _kept(report: dict[str, Any]) -> dict[str, Any]:
    return {key: report[key] for key in KEPT} | {"admitted": report["admitted"], "by_endpoint": report["by_endpoint"]}


async def _overload(
    url: str,
    pid: int | None,
    options: LoadOptions,
    sustainable_rps: float | None,
    step_s: float,
    after_s: float,
) -> dict[str, Any]:
    async with client_for(url, None, options.timeout_s) as client:
        session = LoadSession(client, options, Payloads(render_shots(options.shots, seed=options.seed)))
        await session.prepare()
        search = None
        if sustainable_rps is None:
            search = await step_load(
                lambda rate: session.run(rate, step_s), options.rate_rps, 1.25, 10_000.0, options.target_ms
            )
            sustainable_rps = search["highest_held_rps"]
            if sustainable_rps is None:
                return {"error": f"no rate from {options.rate_rps:g} rps up held the target", "search": search}
        memory_before = memory_kib(pid) if pid else None
        peak: dict[str, int] = {}
        sampler = asyncio.create_task(_sample_memory(pid, peak)) if pid else None
        try:
            overload = await session.run(2 * sustainable_rps)
        finally:
            if sampler is not None:
                sampler.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await sampler
        after = await session.run(sustainable_rps, after_s)
        alive = (await client.get("/readyz")).status_code == 200
    shed = sum(overload["statuses"].get(status, 0) for status in SHED_FIELDS)
    memory = None
    if pid:
        now = memory_kib(pid)
        memory = {
            "before_kib": memory_before["VmRSS"],
            "peak_rss_sampled_kib": peak.get("VmRSS"),
            "after_kib": now["VmRSS"],
            "peak_hwm_kib": now["VmHWM"],
        }
    return {
        "endpoint": options.endpoint,
        "target_ms": options.target_ms,
        "load_average_after": [round(value, 2) for value in os.getloadavg()],
        "sustainable_rps": sustainable_rps,
        "search": search,
        "overload": {
            "duration_s": options.duration_s,
            **_kept(overload),
            "shed": shed,
            "shed_all_with_retry_after": shed == overload["shed_with_retry_after"],
        },
        "memory": memory,
        "after": _kept(after),
        "ready_after": alive,
        "recovered": alive and after["error_rate"] == 0,
        "after_p99_within_target": after["p99_ms"] <= options.target_ms,
    }


def run_overload(
    url: str | None = None,
    endpoint: Endpoint = "mix",
    sustainable_rps: float | None = None,
    duration_s: float = 60.0,
    target_ms: float = 500.0,
    start_rps: float = 5.0,
    step_s: float = 8.0,
    after_s: float = 10.0,
) -> dict[str, Any]:
    """``target_ms`` is the p99 a rate must keep to count as sustainable (and the one checked afterwards)."""
    options = LoadOptions(endpoint=endpoint, rate_rps=start_rps, duration_s=duration_s, target_ms=target_ms)
    load_before = [round(value, 2) for value in os.getloadavg()]
    with serving_in_process(url, nice=SERVER_NICE) as service:
        try:
            report = asyncio.run(_overload(service.url, service.pid, options, sustainable_rps, step_s, after_s))
        except httpx.TransportError as error:
            report = {"error": f"the service stopped answering: {error!r}", "endpoint": endpoint}
    return {"load_average_before": load_before, "server_nice": SERVER_NICE if url is None else None, **report}
