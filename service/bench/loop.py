"""``aras bench loop``: the CPU a closed-loop step costs over HTTP, the service's and the simulator's apart.

``aras serve`` starts in processes of its own (``replicas`` of them) and trials of one scenario are driven against
them ``jobs`` at a time, in the job slots ``aras eval`` drives in (``clients.sim.slots``: a process each for two or
more), each keeping to one replica. The CPU of the services and of the slot processes is read from /proc once
they are ready and again once the trials are done (Linux), this process's from ``getrusage``, so what is counted
is the loop itself, not the start of any process. Per step: the milliseconds of CPU of each side, how many of the
machine's cores the two kept busy, and steps per second. This is what bounds ``aras eval``'s time: its trials
cannot finish sooner than their CPU over the cores.
"""

from __future__ import annotations

import resource
import time
from pathlib import Path

from clients.sim.evaluate import PAPER_SCENARIOS
from clients.sim.loop import LoopSettings, Method
from clients.sim.metrics import aggregate
from clients.sim.scenario import load_scenario
from clients.sim.slots import job_slots
from service.bench.served import process_cpu_s
from service.server import serving_replicas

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
    replicas: int = 1,
) -> dict[str, object]:
    """CPU per closed-loop step of ``trials`` trials, ``jobs`` at a time, against ``replicas`` services started
    here (their CPU summed)."""
    scenario = load_scenario(scenario_path)
    trial_list = [(scenario, index, method) for index in range(trials)]
    with (
        serving_replicas(replicas) as served,
        job_slots([service.url for service in served], jobs, settings) as slots,
    ):
        service_pids = [service.pid for service in served if service.pid is not None]

        def service_cpu_s() -> float:
            return sum(process_cpu_s(pid) for pid in service_pids)

        def client_cpu_s() -> float:
            return _own_cpu_s() + sum(process_cpu_s(pid) for pid in slots.pids)

        service_before, client_before, started = service_cpu_s(), client_cpu_s(), time.perf_counter()
        outcomes = slots.drive(trial_list)
        wall = time.perf_counter() - started
        service, own = service_cpu_s() - service_before, client_cpu_s() - client_before
    steps = sum(outcome.record.steps for outcome in outcomes)
    return {
        "scenario": scenario.name,
        "method": method,
        "trials": trials,
        "jobs": jobs,
        "replicas": replicas,
        "riskmap_every": settings.riskmap_every,
        "steps": steps,
        "wall_s": round(wall, 2),
        "service_cpu_ms_per_step": round(1e3 * service / steps, 2),
        "client_cpu_ms_per_step": round(1e3 * own / steps, 2),
        "cores_busy": round((service + own) / wall, 2),
        "steps_per_s": round(steps / wall, 1),
        "success_rate": aggregate([outcome.metrics for outcome in outcomes])["success_rate"],
    }
