"""``aras bench loop``: the CPU a closed-loop step costs over HTTP, the service's and the simulator's apart.

``aras serve`` starts in its own process and trials of one scenario are driven against it from this one, ``jobs``
at a time, as ``aras eval`` drives them. The service's CPU is read from /proc before and after (Linux), this
process's from ``getrusage`` once its modules are loaded, so what is counted is the loop itself. Per step: the
milliseconds of CPU of each side, how many of the machine's cores the two kept busy, and steps per second. This
is what bounds ``aras eval``'s time: its trials cannot finish sooner than their CPU over the cores.
"""

from __future__ import annotations

import resource
import time
from pathlib import Path

import httpx

from clients.sim.evaluate import PAPER_SCENARIOS
from clients.sim.loop import ClosedLoop, LoopSettings, Method
from clients.sim.metrics import aggregate
from clients.sim.run import run_trials
from clients.sim.scenario import load_scenario
from service.bench.served import process_cpu_s
from service.server import serving_in_process

DEFAULT_SCENARIO = PAPER_SCENARIOS[2]
"""Paper scenario 3: a large pothole in the lane with a cone before it."""


def _own_cpu_s() -> float:
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime


def run_loop_benchmark(
    scenario_path: str | Path = DEFAULT_SCENARIO,
    method: Method = "full",
    trials: int = 4,
    jobs: int = 2,
    settings: LoopSettings = LoopSettings(),
) -> dict[str, object]:
    """CPU per closed-loop step of ``trials`` trials, ``jobs`` at a time, against a service started here."""
    scenario = load_scenario(scenario_path)
    with serving_in_process() as served, httpx.Client(base_url=served.url, timeout=60.0) as client:
        assert served.pid is not None  # started here
        loop = ClosedLoop(client, settings)
        service_before, client_before, started = process_cpu_s(served.pid), _own_cpu_s(), time.perf_counter()
        outcomes = run_trials(lambda index: loop.run(scenario, index, method), trials, jobs)
        wall = time.perf_counter() - started
        service, own = process_cpu_s(served.pid) - service_before, _own_cpu_s() - client_before
    steps = sum(outcome.record.steps for outcome in outcomes)
    return {
        "scenario": scenario.name,
        "method": method,
        "trials": trials,
        "jobs": jobs,
        "riskmap_every": settings.riskmap_every,
        "steps": steps,
        "wall_s": round(wall, 2),
        "service_cpu_ms_per_step": round(1e3 * service / steps, 2),
        "client_cpu_ms_per_step": round(1e3 * own / steps, 2),
        "cores_busy": round((service + own) / wall, 2),
        "steps_per_s": round(steps / wall, 1),
        "success_rate": aggregate([outcome.metrics for outcome in outcomes])["success_rate"],
    }
