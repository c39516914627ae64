"""``aras bench budget``: the performance budget, each figure beside its target, all measured in one run.

Over HTTP (``aras serve`` in its own process unless ``--url``): /plan and /reason at concurrency 1, /riskmap on a
simulator frame and on the synthetic one, 64 concurrent identical /reason misses against the reasoner's call
count, /plan's saturated throughput against /livez's through a bare keep-alive client, /plan in an open loop
at half that rate against its concurrency-1 p50, and /riskmap with the learned segmenter against the classical
one (``segmenters``). In this process, after the servers are gone so they do not compete for the CPU: the planner
against its per-rollout reference, risk fusion alone, 32 plans through a WorkerPool batched against one at a time,
where a /plan's time goes stage by stage (``plan_path``), and the learned segmenter's network beside the
classical segmenter. Targets are ratios where absolute times vary between days on a shared machine.
"""

from __future__ import annotations

import asyncio
import itertools
import json
import math
import os
import platform
import statistics
import time
import uuid
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

import httpx
import torch

from clients.loadtest.arrivals import poisson_schedule
from clients.loadtest.payloads import LoadRequest, Payloads, render_shots, request_source
from clients.loadtest.rawhttp import open_loop, saturate, sequential, serialize
from service.bench.http import median_ms
from service.bench.plan_path import plan_path_stages
from service.bench.planner import CASES, HEIGHT, WIDTH, benchmark_hazards, fusion_benchmark, run_planner_benchmark
from service.bench.segmenters import riskmap_p50s, segmenter_timings
from service.bench.served import metric_value
from service.core.camera import CameraMount, Intrinsics, extrinsics_from_mount
from service.core.fusion import fuse_risk_map
from service.core.planner import BikeState, PlanRequest
from service.engine import DeviceEngine
from service.imaging import encode_jpeg
from service.observability import new_metrics
from service.pool import PoolSettings, WorkerPool
from service.server import serving_in_process
from service.settings import Settings
from service.synthetic import Pothole, road_frame, road_scene

SINGLE_FLIGHT_BURST = 64
BATCH = 32


@dataclass(frozen=True)
class Figure:
    name: str
    what: str
    measured: float
    unit: str
    target: float
    at_least: bool = False
    """The target is a floor (throughput, ratios); otherwise a ceiling."""
    detail: dict[str, Any] = field(default_factory=dict)

    @property
    def holds(self) -> bool:
        return self.measured >= self.target if self.at_least else self.measured <= self.target

    def entry(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "what": self.what,
            "measured": round(self.measured, 3),
            "unit": self.unit,
            "target": f"{'>=' if self.at_least else '<='} {self.target:g}",
            "holds": self.holds,
            **self.detail,
        }


def _post(client: httpx.Client, request: LoadRequest) -> httpx.Response:
    return client.request(request.method, request.path, files=request.files, data=request.data, json=request.json)


def _without_trajectory(request: LoadRequest) -> LoadRequest:
    return replace(request, json={**(request.json or {}), "trajectory": False})


def _rotating(build: Callable[[int], LoadRequest], client: httpx.Client) -> Callable[[], httpx.Response]:
    counter = itertools.count()
    return lambda: _post(client, build(next(counter)))


async def _burst(url: str, request: LoadRequest, count: int) -> list[httpx.Response]:
    limits = httpx.Limits(max_connections=count)
    async with httpx.AsyncClient(base_url=url, timeout=60.0, limits=limits) as client:
        return await asyncio.gather(
            *(
                client.request(request.method, request.path, files=request.files, data=request.data)
                for _ in range(count)
            )
        )


def _single_flight(url: str, client: httpx.Client, payloads: Payloads) -> Figure:
    """64 concurrent /reason requests for one scene nobody asked about yet: the reasoner must run once."""
    before = metric_value(client, "aras_batch_size_count", kind="reason")
    responses = asyncio.run(_burst(url, payloads.reason(0, f"single-flight-{uuid.uuid4().hex}"), SINGLE_FLIGHT_BURST))
    calls = metric_value(client, "aras_batch_size_count", kind="reason") - before
    return Figure(
        "reason_single_flight_calls",
        f"reasoner calls for {SINGLE_FLIGHT_BURST} concurrent identical misses (aras_batch_size_count, reason)",
        calls,
        "calls",
        1,
        detail={
            "statuses": sorted({r.status_code for r in responses}),
            "scene_keys": len({r.json().get("scene_key") for r in responses if r.status_code == 200}),
        },
    )


def _non_2xx(statuses: Counter[int]) -> dict[str, int]:
    return {str(status): count for status, count in statuses.items() if status != 200}


def _saturation(url: str, payloads: Payloads, ids: list[str], connections: int, seconds: float) -> Figure:
    """/plan and /livez each driven flat out by ``connections`` keep-alive connections for ``seconds``."""
    requests = {
        "livez": [serialize(url, LoadRequest("livez", "GET", "/livez"))],
        "plan": [serialize(url, payloads.plan(index, ids[index])) for index in range(len(ids))],
    }
    rps, other = {}, {}
    for name, raw in requests.items():
        started = time.perf_counter()
        statuses = asyncio.run(saturate(url, raw, connections, seconds))
        elapsed = time.perf_counter() - started
        rps[name] = statuses[200] / elapsed
        other[name] = _non_2xx(statuses)
    return Figure(
        "plan_saturated_vs_livez",
        f"/plan 2xx throughput over /livez's, {connections} connections flat out, {seconds:g} s each",
        rps["plan"] / rps["livez"],
        "ratio",
        0.5,
        at_least=True,
        detail={
            "plan_rps": round(rps["plan"], 1),
            "livez_rps": round(rps["livez"], 1),
            "non_2xx": other,
        },
    )


async def _open_loop(url: str, payloads: Payloads, ids: list[str], rate_rps: float, requests: int) -> list[Figure]:
    """/plan at ``rate_rps`` (Poisson arrivals, latency from each request's intended send), against the same
    client's concurrency-1 p50 (each request sent when the last has answered). The client is the bare keep-alive
    one the saturated rate is measured with: through httpx its own CPU would load the server's two cores."""
    source = request_source("plan", payloads, ids)
    schedule = poisson_schedule(rate_rps, max(3.0, requests / rate_rps))
    raw = [serialize(url, source(index)) for index in range(max(requests, len(schedule)))]
    await sequential(url, raw[:20])  # warm-up
    alone = await sequential(url, raw[:requests])
    loaded = await open_loop(url, raw[: len(schedule)], schedule)
    c1 = alone.latency.quantile_ms(0.5)
    p50, p99 = loaded.latency.quantile_ms(0.5), loaded.latency.quantile_ms(0.99)
    detail = {
        "offered_rps": round(rate_rps, 1),
        "requests": loaded.latency.count,
        "open_loop_p50_ms": p50,
        "open_loop_p99_ms": p99,
        "concurrency_1_p50_ms": c1,
        "send_lag_p99_ms": loaded.send_lag.quantile_ms(0.99),  # how late the client itself sent: its own share
        "connections": loaded.connections,
        "non_2xx": _non_2xx(alone.statuses + loaded.statuses),
    }
    what = "/plan open loop at half the saturated /plan rate, {} over the concurrency-1 p50 (same bare client)"
    return [
        Figure("plan_open_loop_p50_ratio", what.format("p50"), p50 / c1, "ratio", 1.5, detail=detail),
        Figure("plan_open_loop_p99_ratio", what.format("p99"), p99 / c1, "ratio", 4.0, detail=detail),
    ]


def _http_figures(url: str | None, requests: int, connections: int, saturate_s: float) -> list[Figure]:
    payloads = Payloads(render_shots(8))
    scene = road_scene([Pothole(x=11.0, y=0.0, semi_x=0.8, semi_y=0.6, depth=0.08)])
    synthetic = {"image": ("frame.jpg", encode_jpeg(road_frame(scene)), "image/jpeg")}
    with serving_in_process(url) as service, httpx.Client(base_url=service.url, timeout=60.0) as client:
        ids = [
            _post(client, payloads.riskmap(index, payloads.scene_id(index))).raise_for_status().json()["riskmap_id"]
            for index in range(len(payloads.shots))
        ]
        plan_answer = _post(client, payloads.plan(0, ids[0])).json()
        livez = median_ms(lambda: client.get("/livez"), requests)
        plan = median_ms(_rotating(lambda i: payloads.plan(i, ids[i % len(ids)]), client), requests)
        bare = median_ms(
            _rotating(lambda i: _without_trajectory(payloads.plan(i, ids[i % len(ids)])), client), requests
        )
        hit_scene = median_ms(_rotating(lambda i: payloads.reason(i, "budget-hit"), client), requests)
        hit_hash = median_ms(_rotating(lambda i: payloads.reason(0, None), client), requests)
        fewer = max(10, requests // 5)
        riskmap = median_ms(_rotating(lambda i: payloads.riskmap(i, "budget-riskmap"), client), fewer)
        riskmap_synthetic = median_ms(
            lambda: client.post("/riskmap", files=synthetic, data={"speed": "10", "scene_id": "budget-synthetic"}),
            fewer,
        )
        single_flight = _single_flight(service.url, client, payloads)
        saturation = _saturation(service.url, payloads, ids, connections, saturate_s)
        open_loop = asyncio.run(_open_loop(service.url, payloads, ids, saturation.detail["plan_rps"] / 2, requests))
    c1 = {"requests": requests, "concurrency": 1, "livez_p50_ms": round(livez, 3)}
    return [
        Figure(
            "plan_p50_vs_livez",
            f"/plan p50 over /livez p50, a riskmap_id, {plan_answer['rollouts']} rollouts, simulator states",
            plan / livez,
            "ratio",
            3.0,
            detail={**c1, "plan_p50_ms": round(plan, 3), "plan_p50_ms_trajectory_false": round(bare, 3)},
        ),
        single_flight,
        Figure("reason_cache_hit_p50_ms", "/reason cache hit by scene_id", hit_scene, "ms", 3.0, detail=c1),
        Figure(
            "reason_cache_hit_hash_p50_ms",
            "/reason cache hit matched by perceptual hash (the frame is decoded to hash it)",
            hit_hash,
            "ms",
            3.0,
            detail=c1,
        ),
        Figure(
            "riskmap_p50_vs_livez",
            "/riskmap p50 over /livez p50, 640x360 simulator frames with depth, embedded defaults, reasoning cached",
            riskmap / livez,
            "ratio",
            25.0,
            detail={"requests": fewer, "concurrency": 1, "riskmap_p50_ms": round(riskmap, 3), **c1},
        ),
        Figure(
            "riskmap_synthetic_p50_vs_livez",
            "/riskmap p50 over /livez p50, the 640x360 synthetic road frame of aras bench http, no depth",
            riskmap_synthetic / livez,
            "ratio",
            25.0,
            detail={"requests": fewer, "concurrency": 1, "riskmap_p50_ms": round(riskmap_synthetic, 3), **c1},
        ),
        saturation,
        *open_loop,
    ]


def _plan_requests(count: int) -> list[PlanRequest]:
    """441-rollout requests on the planner benchmark's fused map, from ``count`` different bike states."""
    risk = fuse_risk_map(benchmark_hazards(), HEIGHT, WIDTH).cost
    intrinsics = Intrinsics.from_fov(WIDTH, HEIGHT, math.radians(70.0))
    extrinsics = extrinsics_from_mount(CameraMount(), 0.0, 0.0, 0.0)
    return [
        PlanRequest(
            BikeState(x=0.0, y=0.1 * (i % 5), yaw=0.0, v=6.0 + 0.2 * i, steer=0.0),
            60.0,
            0.0,
            intrinsics,
            extrinsics,
            risk,
        )
        for i in range(count)
    ]


async def _batching(device: str, rounds: int) -> Figure:
    """32 plans through one worker: all submitted at once (batched) against awaited one at a time."""
    metrics = new_metrics()
    settings = PoolSettings(queue_size=BATCH, max_batch=BATCH, max_wait_s=0.0)
    pool = WorkerPool([device], lambda d: DeviceEngine(d, Settings()).handlers(), settings, metrics)
    await pool.start()
    jobs = _plan_requests(BATCH)

    async def together() -> None:
        await asyncio.gather(*(pool.submit("plan", job, 60.0) for job in jobs))

    async def one_by_one() -> None:
        for job in jobs:
            await pool.submit("plan", job, 60.0)

    times: dict[str, list[float]] = {"batched": [], "one_at_a_time": []}
    try:
        await together()  # warm-up: first calls allocate
        await one_by_one()
        for _ in range(rounds):
            for name, run in (("batched", together), ("one_at_a_time", one_by_one)):
                started = time.perf_counter()
                await run()
                times[name].append(time.perf_counter() - started)
    finally:
        await pool.stop()  # joins the worker, so its last batch is in the metrics read below
    # Every one-at-a-time job is a batch of its own; what is left came from the rounds sent together (warm-up too).
    batches = metrics.registry.get_sample_value("aras_batch_size_count", {"kind": "plan"}) or 0.0
    together_batches = (batches - (rounds + 1) * BATCH) / (rounds + 1)
    batched, single = (statistics.median(times[name]) for name in ("batched", "one_at_a_time"))
    return Figure(
        "plan_batching_ratio",
        f"{BATCH} plans through the pool in process, batched vs one at a time, throughput ratio",
        single / batched,
        "x",
        2.0,
        at_least=True,
        detail={
            "device": device,
            "batched_plans_per_s": round(BATCH / batched, 1),
            "one_at_a_time_plans_per_s": round(BATCH / single, 1),
            "batches_per_batched_round": round(together_batches, 2),
            "rounds": rounds,
        },
    )


def _segmenter_riskmaps(requests: int) -> Figure:
    p50 = riskmap_p50s(Payloads(render_shots(8)), requests)
    return Figure(
        "riskmap_learned_over_classical",
        "/riskmap p50 with ARAS_SEGMENTER=learned over classical's, 640x360 simulator frames with depth, same run",
        p50["learned"] / p50["classical"],
        "ratio",
        1.2,
        detail={f"{name}_p50_ms": round(value, 2) for name, value in p50.items()} | {"requests": requests},
    )


def _segmenter_network() -> Figure:
    timings = segmenter_timings()
    return Figure(
        "segmenter_network_ms",
        f"the learned segmenter's network at {timings['internal_size']} on a {timings['frame']} frame, one thread, "
        f"{timings['network_precision']}",
        float(timings["network_ms"]),
        "ms",
        10.0,
        detail={key: round(value, 2) if isinstance(value, float) else value for key, value in timings.items()},
    )


def run_budget(
    url: str | None = None,
    requests: int = 300,
    connections: int = 16,
    saturate_s: float = 5.0,
    device: str = "cpu",
    rounds: int = 20,
) -> dict[str, Any]:
    load_before = os.getloadavg()
    figures = _http_figures(url, requests, connections, saturate_s)
    if url is None:  # two services of our own, one per segmenter
        figures.append(_segmenter_riskmaps(max(10, requests // 5)))
    figures.append(asyncio.run(_batching(device, rounds)))
    planner = run_planner_benchmark(device, repeats=10)
    largest = planner["cases"][len(CASES) - 1]
    figures.append(
        Figure(
            "planner_speedup_vs_reference",
            f"planner per rollout, {largest['rollouts']} rollouts, against the per-rollout Python reference",
            float(planner["speedup_vs_reference"]),
            "x",
            3000.0,
            at_least=True,
            detail={
                "median_ms": round(largest["median_ms"], 3),
                "reference_us_per_rollout": round(planner["reference"]["us_per_rollout"], 1),
                "threads": planner["threads"],
            },
        )
    )
    fusion = fusion_benchmark(device, repeats=50)
    figures.append(
        Figure(
            "fusion_ms",
            f"risk fusion alone, {fusion['hazards']} hazards into {fusion['width']}x{fusion['height']}",
            float(fusion["median_ms"]),
            "ms",
            2.0,
            detail={"torch_threads": torch.get_num_threads()},
        )
    )
    figures.append(_segmenter_network())
    return {
        "figures": [figure.entry() for figure in figures],
        "all_hold": all(figure.holds for figure in figures),
        "plan_path_us": {name: round(value, 1) for name, value in plan_path_stages().items()},
        "machine": {
            "cpus": os.cpu_count(),
            "processor": platform.processor() or platform.machine(),
            "python": platform.python_version(),
            "torch": torch.__version__,
            "load_average_before": [round(value, 2) for value in load_before],
            "load_average_after": [round(value, 2) for value in os.getloadavg()],
        },
        "server": url or "aras serve (started by the benchmark)",
    }


def print_budget(report: dict[str, Any], as_json: bool) -> None:
    if as_json:
        print(json.dumps(report))
        return
    for figure in report["figures"]:
        verdict = "holds" if figure["holds"] else "MISSED"
        measured = f"{figure['measured']:>10.3f} {figure['unit']:6}"
        print(f"{figure['name']:32} {measured} target {figure['target']:>7}  {verdict}")
    print(
        f"all hold: {report['all_hold']}; load average before/after {report['machine']['load_average_before']}"
        f" / {report['machine']['load_average_after']}"
    )
