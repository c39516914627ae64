"""Where a /plan's time goes besides HTTP: each stage of the route's work timed on its own, in this process.

The stages are what ``service/api/routes/plan.py`` and ``service/serving/plan.py`` do for a simulator request
with a ``riskmap_id``: parse and validate the body, build the core's checked objects, the plan request with its
map, plan (one torch thread, as on a CPU worker), and answer; and the pool's hand-off to a worker thread and back,
back to back and after the threads have idled (as between requests at 20–100 rps).
"""

from __future__ import annotations

import asyncio
import json
import statistics
import time
from collections.abc import Callable

import torch

from clients.loadtest.payloads import Payloads, render_shots
from service.api.routes.plan import plan_response
from service.api.schemas import PlanBody
from service.bench.planner import HEIGHT, WIDTH, benchmark_hazards
from service.core.camera import Extrinsics, Intrinsics
from service.core.fusion import fuse_risk_map
from service.core.planner import BikeState, Planner, PlanRequest
from service.pool import PoolSettings, WorkerPool
from service.serving.plan import planner_config

IDLE_S = 0.01


def _median_us(run: Callable[[], object], repeats: int) -> float:
    for _ in range(min(20, repeats)):
        run()
    times = []
    for _ in range(repeats):
        started = time.perf_counter()
        run()
        times.append(time.perf_counter() - started)
    return statistics.median(times) * 1e6


async def _hand_off_us(repeats: int) -> tuple[float, float]:
    """A no-op job through a one-worker pool: back to back, and each after ``IDLE_S`` of idling."""
    pool = WorkerPool(["cpu"], lambda _: {"plan": lambda jobs: [None] * len(jobs)}, PoolSettings(max_wait_s=0.0))
    await pool.start()
    hot, idle = [], []
    try:
        for times, pause in ((hot, 0.0), (idle, IDLE_S)):
            for _ in range(repeats):
                if pause:
                    await asyncio.sleep(pause)
                started = time.perf_counter()
                await pool.submit("plan", None, 10.0)
                times.append(time.perf_counter() - started)
    finally:
        await pool.stop()
    return statistics.median(hot) * 1e6, statistics.median(idle) * 1e6


def plan_path_stages(repeats: int = 200) -> dict[str, float]:
    """Median microseconds of each stage."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        raw = json.dumps(Payloads(render_shots(1)).plan(0, "budget").json).encode()
        body = PlanBody.model_validate(json.loads(raw))
        risk = fuse_risk_map(benchmark_hazards(), HEIGHT, WIDTH).cost.numpy()

        def core() -> tuple[BikeState, Intrinsics, Extrinsics]:
            planner_config({}, {})
            return (
                BikeState(**body.state.model_dump()),
                Intrinsics(**body.intrinsics.model_dump()),
                Extrinsics(body.extrinsics),
            )

        state, intrinsics, extrinsics = core()
        request = PlanRequest(state, body.goal.x, body.goal.y, intrinsics, extrinsics, risk, (), planner_config({}, {}))
        planner = Planner()
        result = planner.plan(request)
        hot, idle = asyncio.run(_hand_off_us(repeats))
        return {
            "parse_and_validate_body": _median_us(lambda: PlanBody.model_validate(json.loads(raw)), repeats),
            "core_objects_checked_again": _median_us(core, repeats),
            "plan_request_with_map": _median_us(
                lambda: PlanRequest(state, 0.0, 0.0, intrinsics, extrinsics, risk, (), request.config), repeats
            ),
            "planner_441_rollouts": _median_us(lambda: planner.plan(request), repeats // 4),
            "answer_with_trajectory": _median_us(
                lambda: plan_response(result, "budget", True, 0.0).model_dump_json(), repeats
            ),
            "answer_trajectory_false": _median_us(
                lambda: plan_response(result, "budget", False, 0.0).model_dump_json(), repeats
            ),
            "pool_hand_off_back_to_back": hot,
            "pool_hand_off_after_10ms_idle": idle,
        }
    finally:
        torch.set_num_threads(threads)
