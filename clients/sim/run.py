"""``aras sim``: trials of one scenario with one method, closed loop against a service (started here if no URL)."""

from __future__ import annotations

import contextlib
import itertools
import json
import queue
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import asdict
from pathlib import Path
from typing import TypeVar

import httpx

from clients.sim.loop import ClosedLoop, LoopSettings, Method, TrialOutcome
from clients.sim.metrics import aggregate
from clients.sim.publish import FeedPublisher
from clients.sim.scenario import Scenario, load_scenario


@contextlib.contextmanager
def service_url(url: str | None) -> Iterator[str]:
    """The given service, or one started as ``service_urls`` starts them."""
    with service_urls([url] if url else []) as (base, *_):
        yield base


@contextlib.contextmanager
def service_urls(urls: Sequence[str], replicas: int = 1) -> Iterator[list[str]]:
    """The given services, or ``replicas`` processes of ``aras serve`` on the embedded defaults started for the
    run's duration: a bike's computer and the server are apart, and the simulator's rendering then shares no
    interpreter lock with the service (nor do replicas with each other)."""
    if urls:
        yield [url.rstrip("/") for url in urls]
        return
    from service.server import serving_replicas  # the app's modules load only when a service is started

    with serving_replicas(replicas) as served:
        yield [service.url for service in served]


def run_sim(
    scenario_path: str | Path,
    method: Method,
    trials: int | None = None,
    seed: int | None = None,
    urls: Sequence[str] = (),
    settings: LoopSettings = LoopSettings(),
    progress: bool = False,
    publish: bool = False,
    jobs: int = 1,
    replicas: int = 1,
) -> dict[str, object]:
    """``urls``: the services to drive (``replicas`` are started here if none); ``publish``: post every step to
    the service's dashboard feed (clients/sim/publish.py); ``jobs``: trials driven at once (each trial's control
    rate then shares the machine with the others)."""
    scenario = load_scenario(scenario_path)
    if seed is not None:
        scenario = scenario.model_copy(update={"seed": seed})
    count = trials if trials is not None else scenario.trials
    label = f"{scenario.name} {method}" if progress else None
    with service_urls(urls, replicas) as bases:
        outcomes = drive_trials(bases, scenario, method, count, jobs, settings, publish, label)
    return sim_report(scenario, scenario_path, method, outcomes)


def drive_trials(
    bases: Sequence[str],
    scenario: Scenario,
    method: Method,
    count: int,
    jobs: int = 1,
    settings: LoopSettings = LoopSettings(),
    publish: bool = False,
    progress_label: str | None = None,
) -> list[TrialOutcome]:
    """Trials ``0 … count-1`` of ``scenario`` with ``method``, as ``drive_cells`` drives them."""
    return drive_cells(bases, [(scenario, method, count)], jobs, settings, publish, progress_label)[0]


Cell = tuple[Scenario, Method, int]
"""A scenario, a method and how many of the scenario's trials to drive with it."""


def drive_cells(
    bases: Sequence[str],
    cells: Sequence[Cell],
    jobs: int = 1,
    settings: LoopSettings = LoopSettings(),
    publish: bool = False,
    progress_label: str | None = None,
) -> list[list[TrialOutcome]]:
    """Every cell's trials, in one queue ``jobs`` at a time (so no job waits for a cell's last trial to end),
    against the services at ``bases``; each cell's outcomes in trial order. Each job slot keeps to one service
    (slot k to ``bases[k % len(bases)]``), so a trial's risk map ids are always asked of the replica that made
    them, and replicas as many as the slots share the load evenly."""
    trials = [(scenario, index, method) for scenario, method, count in cells for index in range(count)]
    with contextlib.ExitStack() as stack:

        def loop(base: str) -> ClosedLoop:
            publisher = (
                FeedPublisher(stack.enter_context(httpx.Client(base_url=base, timeout=60.0))) if publish else None
            )
            return stack.enter_context(ClosedLoop(base, settings, on_step=publisher))

        loops = [loop(bases[slot % len(bases)]) for slot in range(jobs)]  # a loop's connections serve one trial
        outcomes = run_trials(lambda number, slot: loops[slot].run(*trials[number]), len(trials), jobs, progress_label)
    ends = itertools.accumulate(count for _, _, count in cells)
    return [outcomes[end - count : end] for (_, _, count), end in zip(cells, ends)]


Outcome = TypeVar("Outcome")


def run_trials(
    drive: Callable[[int, int], Outcome], count: int, jobs: int = 1, progress_label: str | None = None
) -> list[Outcome]:
    """Trials ``0 … count-1`` by ``drive(index, slot)``, ``jobs`` at a time, in index order: ``slot`` (0 … jobs-1)
    is the job slot driving the trial, never two running trials' at once. ``progress_label`` prints a progress line
    to stderr as trials finish."""
    if jobs < 1:
        raise ValueError(f"jobs must be >= 1, got {jobs}")
    free_slots: queue.SimpleQueue[int] = queue.SimpleQueue()
    for slot in range(jobs):
        free_slots.put(slot)

    def in_a_slot(index: int) -> Outcome:
        slot = free_slots.get()  # one is free: no more trials run than there are slots
        try:
            return drive(index, slot)
        finally:
            free_slots.put(slot)

    outcomes: dict[int, Outcome] = {}
    with ThreadPoolExecutor(max_workers=jobs, thread_name_prefix="sim-trial") as pool:
        started, width = time.monotonic(), 0
        running = {pool.submit(in_a_slot, index): index for index in range(count)}
        for done in as_completed(running):
            outcomes[running[done]] = done.result()
            if progress_label is not None:
                line = progress_line(progress_label, len(outcomes), count, time.monotonic() - started)
                width = max(width, len(line))  # a shorter line still covers the one before it
                print(f"\r{line:<{width}}", end="", file=sys.stderr, flush=True)
    if progress_label is not None:
        print(file=sys.stderr)
    return [outcomes[index] for index in range(count)]


def progress_line(label: str, done: int, count: int, elapsed_s: float) -> str:
    """``label``'s progress after ``done`` of ``count`` trials, with the time the rest would take at the pace so
    far."""
    left_s = elapsed_s / done * (count - done)
    return f"{label}: trial {done}/{count}, {_clock(elapsed_s)} so far, about {_clock(left_s)} to go"


def _clock(seconds: float) -> str:
    minutes, seconds = divmod(round(seconds), 60)
    return f"{minutes}:{seconds:02d}"


def sim_report(
    scenario: Scenario, scenario_path: str | Path, method: Method, outcomes: Sequence[TrialOutcome]
) -> dict[str, object]:
    """One scenario × method: the aggregate metrics, every trial's metrics and every trial's path."""
    return {
        "scenario": scenario.name,
        "path": str(scenario_path),
        "method": method,
        "seed": scenario.seed,
        **aggregate([outcome.metrics for outcome in outcomes]),
        "trials_detail": [asdict(outcome.metrics) for outcome in outcomes],
        "paths": [{"x": outcome.record.x, "y": outcome.record.y} for outcome in outcomes],
    }


def print_summary(report: dict[str, object], as_json: bool) -> None:
    if as_json:
        print(json.dumps(report))
        return
    print(
        f"{report['scenario']} · {report['method']}: success {float(report['success_rate']):.0%} over "
        f"{report['trials']} trials, exposure {float(report['exposure_distance_m']):.2f} m, clearance "
        f"{float(report['clearance_m']):.2f} m, off the asphalt in {float(report['off_road_rate']):.0%} of trials, "
        f"{float(report['control_hz']):.1f} steps/s"
    )
