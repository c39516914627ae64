"""``aras sim``: trials of one scenario with one method, closed loop against a service (started here if no URL)."""

from __future__ import annotations

import contextlib
import itertools
import json
from collections.abc import Iterator, Sequence
from dataclasses import asdict
from pathlib import Path

from clients.credentials import Credentials
from clients.sim.attribution import summarize
from clients.sim.latency import action_cell, charged_text, latency_summary
from clients.sim.loop import LoopSettings, Method, TrialOutcome
from clients.sim.metrics import aggregate
from clients.sim.scenario import Scenario, load_scenario
from clients.sim.slots import job_slots


@contextlib.contextmanager
def service_url(url: str | None, credentials: Credentials = Credentials()) -> Iterator[str]:
    """The given service, or one started as ``service_urls`` starts them."""
    with service_urls([url] if url else [], credentials=credentials) as (base, *_):
        yield base


@contextlib.contextmanager
def service_urls(
    urls: Sequence[str], replicas: int = 1, credentials: Credentials = Credentials()
) -> Iterator[list[str]]:
    """The given services, or ``replicas`` processes of ``aras serve`` on the embedded defaults started for the
    run's duration, taking ``credentials``' keys: a bike's computer and the server are apart, and the simulator's
    rendering then shares no interpreter lock with the service (nor do replicas with each other)."""
    if urls:
        yield [url.rstrip("/") for url in urls]
        return
    from service.server import serving_replicas  # the app's modules load only when a service is started

    with serving_replicas(replicas, credentials.service_env()) as served:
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
    with service_urls(urls, replicas, settings.credentials) as bases:
        outcomes = drive_trials(bases, scenario, method, count, jobs, settings, publish, label)
    return sim_report(scenario, scenario_path, method, outcomes, settings)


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
    """Every cell's trials, in one queue ``jobs`` at a time (so no job waits for a cell's last trial to end), in
    the job slots of ``clients.sim.slots`` against the services at ``bases``; each cell's outcomes in trial
    order."""
    trials = [(scenario, index, method) for scenario, method, count in cells for index in range(count)]
    with job_slots(bases, jobs, settings, publish) as slots:
        outcomes = slots.drive(trials, progress_label)
    ends = itertools.accumulate(count for _, _, count in cells)
    return [outcomes[end - count : end] for (_, _, count), end in zip(cells, ends)]


def sim_report(
    scenario: Scenario,
    scenario_path: str | Path,
    method: Method,
    outcomes: Sequence[TrialOutcome],
    settings: LoopSettings = LoopSettings(),
) -> dict[str, object]:
    """One scenario × method: the aggregate metrics, the latency charged (clients/sim/latency.py), the failure
    causes and detection ranges (clients/sim/attribution.py), every trial's metrics and attribution, and every
    trial's path."""
    return {
        "scenario": scenario.name,
        "path": str(scenario_path),
        "method": method,
        "seed": scenario.seed,
        "depth": settings.depth,
        "latency": latency_summary(settings.latency, [outcome.latency for outcome in outcomes]),
        **aggregate([outcome.metrics for outcome in outcomes]),
        **summarize([o.attribution for o in outcomes], [o.record.hazards for o in outcomes]),
        "trials_detail": [asdict(outcome.metrics) | asdict(outcome.attribution) for outcome in outcomes],
        "paths": [{"x": outcome.record.x, "y": outcome.record.y} for outcome in outcomes],
    }


def print_summary(report: dict[str, object], as_json: bool) -> None:
    if as_json:
        print(json.dumps(report))
        return
    causes = ", ".join(f"{n} {cause}" for cause, n in report["failure_causes"].items() if n)  # type: ignore[union-attr]
    print(
        f"{report['scenario']} · {report['method']}: success {float(report['success_rate']):.0%} over "
        f"{report['trials']} trials ({report['depth']} depth), exposure "
        f"{float(report['exposure_distance_m']):.2f} m, clearance {float(report['clearance_m']):.2f} m, off the "
        f"asphalt in {float(report['off_road_rate']):.0%} of trials, {float(report['control_hz']):.1f} steps/s, "
        f"action latency p50/p99 {action_cell(report['latency'])} ms, {charged_text(report['latency'])}"  # type: ignore[arg-type]
        + (f"; failures: {causes}" if causes else "")
        + (" [oracle: ground-truth masks, an upper bound, not a method]" if report["method"] == "oracle" else "")
    )
