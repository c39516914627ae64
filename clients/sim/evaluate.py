"""``aras eval``: the paper's three scenarios × three methods, a table shaped like its Table I, results JSON,
trajectory figures (like its Fig. 6) and camera / segmentation / risk-map triptychs (like its Fig. 5)."""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

import httpx

from clients.credentials import Credentials
from clients.sim.figures import trajectory_figure
from clients.sim.latency import action_cell, charged_text
from clients.sim.loop import METHODS, LoopSettings, Method
from clients.sim.run import drive_cells, service_url, service_urls, sim_report
from clients.sim.scenario import SCENARIO_DIR, load_scenario
from clients.sim.triptych import write_triptychs

PAPER_SCENARIOS = (
    SCENARIO_DIR / "paper-1-small-pothole-in-lane.json",
    SCENARIO_DIR / "paper-2-large-pothole-road-centre.json",
    SCENARIO_DIR / "paper-3-large-pothole-with-cone.json",
)
PAPER_TABLE_I = {
    "success_rate": {"dwa": (None, None, None), "no-vlm": (0.74, 0.62, 0.52), "full": (0.78, 0.70, 0.68)},
    "exposure_distance_m": {"dwa": (0.22, 0.33, 0.19), "no-vlm": (0.31, 0.39, 0.35), "full": (0.32, 0.45, 0.38)},
}
"""The paper's Table I (CARLA, 50 trials each); its DWA success rates are not given."""


def run_eval(
    scenarios: Sequence[str | Path] = PAPER_SCENARIOS,
    methods: Sequence[Method] = METHODS,
    trials: int | None = None,
    urls: Sequence[str] = (),
    settings: LoopSettings = LoopSettings(),
    progress: bool = False,
    jobs: int = 1,
    replicas: int = 1,
) -> dict[str, object]:
    """Every (scenario, method) pair against the services at ``urls`` (``replicas`` started here if none),
    ``jobs`` trials at once from one queue of all the pairs' trials."""
    pairs = [(path, load_scenario(path), method) for path in scenarios for method in methods]
    cells = [(scenario, method, trials if trials is not None else scenario.trials) for _, scenario, method in pairs]
    with service_urls(urls, replicas) as bases:
        outcomes = drive_cells(bases, cells, jobs, settings, progress_label="aras eval" if progress else None)
    entries = [
        sim_report(scenario, path, method, cell, settings) for (path, scenario, method), cell in zip(pairs, outcomes)
    ]
    return {"entries": entries, "paper_table_i": PAPER_TABLE_I}


def _cell(value: float | None, percent: bool) -> str:
    if value is None:
        return "  -  "
    return f"{value:.0%}" if percent else f"{value:.2f}"


def table(report: dict[str, object]) -> str:
    """Table I's layout: a block per metric, a row per method, ours and the paper's per scenario."""
    entries: list[dict[str, object]] = report["entries"]  # type: ignore[assignment]
    scenarios = list(dict.fromkeys(str(e["scenario"]) for e in entries))
    methods = list(dict.fromkeys(str(e["method"]) for e in entries))
    by_key = {(str(e["scenario"]), str(e["method"])): e for e in entries}
    header = "".join(f"{'ours / paper · ' + str(index + 1):>22}" for index in range(len(scenarios)))
    depths = sorted({str(e["depth"]) for e in entries})
    charged = sorted({charged_text(e["latency"]) for e in entries})  # type: ignore[arg-type]
    lines = [
        f"depth sensor: {', '.join(depths)}; the paper's: CARLA's depth camera (ideal); service latency: "
        + ", ".join(charged)
    ]
    lines.append(f"{'metric':<22}{'method':<8}{header}")
    rows = (("success_rate", True), ("exposure_distance_m", False), ("clearance_m", False), ("off_road_rate", True))
    for metric, percent in rows:
        for method in methods:
            paper = PAPER_TABLE_I.get(metric, {}).get(method, (None,) * len(scenarios))
            cells = []
            for index, scenario in enumerate(scenarios):
                ours = float(by_key[(scenario, method)][metric])  # type: ignore[arg-type]
                theirs = paper[index] if index < len(paper) and scenario.startswith("paper-") else None
                cells.append(f"{_cell(ours, percent) + ' / ' + _cell(theirs, percent):>22}")
            lines.append(f"{metric:<22}{method:<8}" + "".join(cells))
    for method in methods:  # frame capture -> the recommendation acting (clients/sim/latency.py)
        cells = [f"{action_cell(by_key[(scenario, method)]['latency']):>22}" for scenario in scenarios]  # type: ignore[arg-type]
        lines.append(f"{'action ms p50/p99':<22}{method:<8}" + "".join(cells))
    for method in methods:  # why trials failed: perception miss / late / planning (clients/sim/attribution.py)
        cells = []
        for scenario in scenarios:
            causes: dict[str, int] = by_key[(scenario, method)]["failure_causes"]  # type: ignore[assignment]
            cells.append(f"{causes['perception-miss']}/{causes['late']}/{causes['planning']}".rjust(22))
        lines.append(f"{'fails miss/late/plan':<22}{method:<8}" + "".join(cells))
    return "\n".join(lines)


def write_results(report: dict[str, object], out_dir: Path) -> list[Path]:
    out_dir.mkdir(parents=True, exist_ok=True)
    results = out_dir / "results.json"
    results.write_text(json.dumps(report, indent=2))
    written = [results]
    entries: list[dict[str, object]] = report["entries"]  # type: ignore[assignment]
    for name in dict.fromkeys(str(e["scenario"]) for e in entries):
        scenario = load_scenario(next(Path(str(e["path"])) for e in entries if e["scenario"] == name))
        figure = out_dir / f"trajectories-{name}.png"
        written.append(trajectory_figure(scenario, [e for e in entries if e["scenario"] == name], figure))
    return written


def evaluate_and_write(
    out_dir: Path,
    scenarios: Sequence[str | Path] = PAPER_SCENARIOS,
    methods: Sequence[Method] = METHODS,
    trials: int | None = None,
    urls: Sequence[str] = (),
    settings: LoopSettings = LoopSettings(),
    progress: bool = False,
    jobs: int = 1,
    replicas: int = 1,
) -> tuple[dict[str, object], list[Path]]:
    """``run_eval``, then the results JSON, trajectory figures and triptychs, all against the same services (the
    triptychs' maps from the first)."""
    with service_urls(urls, replicas, settings.credentials) as bases:
        report = run_eval(scenarios, methods, trials, bases, settings, progress, jobs)
        triptychs = write_triptych_figures(report, out_dir, bases[0], settings.credentials)
        written = write_results(report, out_dir) + triptychs
    return report, written


def write_triptych_figures(
    report: dict[str, object], out_dir: Path, url: str | None = None, credentials: Credentials = Credentials()
) -> list[Path]:
    """``triptych-<scenario>.png`` for the report's scenarios, the risk maps from the service at ``url`` (one started
    here on the embedded defaults unless given). Apart from ``write_results``, which also takes reports of runs in
    other worlds (CARLA), where the simulator's frames would not be what was driven."""
    entries: list[dict[str, object]] = report["entries"]  # type: ignore[assignment]
    paths = list(dict.fromkeys(str(e["path"]) for e in entries))
    with (
        service_url(url, credentials) as base,
        httpx.Client(base_url=base, timeout=60.0, headers=credentials.headers()) as client,
    ):
        return write_triptychs(paths, out_dir, client)
