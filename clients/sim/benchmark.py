"""``aras eval --benchmark``: every method on the held-out generated scenarios, in one table.

The rules: tuning is done on generated seeds below ``TUNING_SEED_LIMIT`` (10 000); results are reported on the
held-out seeds ``HELD_OUT_SEEDS`` (10 000–10 199), which nobody tunes on; the paper's three scenarios stay a table of
their own (``aras eval``). Each held-out scenario is driven ``trials`` times with each method (1 by default: the
scenarios, not the trials, are what varies), at the depth sensor model of the loop settings.

The table gives, per method, success (no hazard touched), mean exposure and clearance, the share of trials that
left the asphalt, and the failure causes of clients/sim/attribution.py; then per hazard kind, the share of its
hazards each method kept clear of, with the median distance at which they were first on a risk map; then success
by layout type (clients/sim/layouts.py). The JSON report also has every trial's record: seed, method, success,
failure cause and layout types, so two runs can be compared scenario by scenario.
"""

from __future__ import annotations

import math
import statistics
from collections import Counter
from collections.abc import Sequence

from clients.sim.attribution import CAUSES
from clients.sim.generate import HELD_OUT_SEEDS, generate_scenario
from clients.sim.latency import LatencyMode, action_cell, latency_summary
from clients.sim.layouts import LAYOUTS, layout_types
from clients.sim.loop import ALL_METHODS, LoopSettings, Method, TrialOutcome
from clients.sim.run import drive_cells, service_urls
from clients.sim.world import truth_label


def run_benchmark(
    count: int = len(HELD_OUT_SEEDS),
    methods: Sequence[Method] = ALL_METHODS,
    trials: int = 1,
    urls: Sequence[str] = (),
    settings: LoopSettings = LoopSettings(),
    progress: bool = False,
    jobs: int = 1,
    replicas: int = 1,
) -> dict[str, object]:
    """The first ``count`` held-out scenarios × ``methods``, ``trials`` each, against the services at ``urls``
    (``replicas`` started here if none)."""
    if not 1 <= count <= len(HELD_OUT_SEEDS):
        raise ValueError(f"count must be 1..{len(HELD_OUT_SEEDS)}, got {count}")
    seeds = HELD_OUT_SEEDS[:count]
    scenarios = [generate_scenario(seed) for seed in seeds]
    cells = [(scenario, method, trials) for scenario in scenarios for method in methods]
    with service_urls(urls, replicas, settings.credentials) as bases:
        label = "aras eval --benchmark" if progress else None
        outcomes = drive_cells(bases, cells, jobs, settings, progress_label=label)
    by_method: dict[str, list[TrialOutcome]] = {method: [] for method in methods}
    layouts: dict[str, list[tuple[str, ...]]] = {method: [] for method in methods}
    trials_run: list[dict[str, object]] = []
    for (scenario, method, _), cell in zip(cells, outcomes):
        by_method[method].extend(cell)
        types = layout_types(scenario)
        layouts[method].extend([types] * len(cell))
        trials_run += [
            {
                "seed": scenario.seed,
                "method": method,
                "trial": index,
                "success": outcome.metrics.success,
                "cause": outcome.attribution.cause,
                "layouts": list(types),
            }
            for index, outcome in enumerate(cell)
        ]
    return {
        "benchmark": {
            "seeds": [seeds[0], seeds[-1]],
            "scenarios": count,
            "trials_per_scenario": trials,
            "depth": settings.depth,
        },
        "methods": {
            method: {**method_summary(results, settings.latency), "by_layout": by_layout(results, layouts[method])}
            for method, results in by_method.items()
        },
        "trials": trials_run,
    }


def by_layout(outcomes: Sequence[TrialOutcome], types: Sequence[tuple[str, ...]]) -> dict[str, dict[str, float]]:
    """Success per layout type over the trials of that type (``types[i]``: trial i's), for the types present."""
    found: dict[str, list[bool]] = {}
    for outcome, layouts in zip(outcomes, types, strict=True):
        for layout in layouts:
            found.setdefault(layout, []).append(outcome.metrics.success)
    return {
        layout: {"trials": len(found[layout]), "success_rate": statistics.fmean(found[layout])}
        for layout in LAYOUTS
        if layout in found
    }


def method_summary(outcomes: Sequence[TrialOutcome], latency: LatencyMode = LatencyMode()) -> dict[str, object]:
    """One method's figures over its trials (module docstring)."""
    metrics = [outcome.metrics for outcome in outcomes]
    causes = Counter(outcome.attribution.cause for outcome in outcomes if outcome.attribution.cause is not None)
    kinds: dict[str, dict[str, list[float]]] = {}
    for outcome in outcomes:
        contacts = outcome.metrics.first_contact_t_s
        for hazard, touched, mapped in zip(outcome.record.hazards, contacts, outcome.attribution.first_mapped_m):
            kind = kinds.setdefault(truth_label(hazard), {"avoided": [], "range": [], "mapped": []})
            kind["avoided"].append(float(touched is None))
            kind["mapped"].append(float(mapped is not None))
            if mapped is not None:
                kind["range"].append(mapped)
    return {
        "trials": len(metrics),
        "success_rate": statistics.fmean(m.success for m in metrics),
        "exposure_distance_m": _finite_mean([m.exposure_distance_m for m in metrics]),
        "clearance_m": _finite_mean([m.clearance_m for m in metrics]),
        "off_road_rate": statistics.fmean(m.off_road_m > 0 for m in metrics),
        "failure_causes": {cause: causes.get(cause, 0) for cause in CAUSES},
        "latency": latency_summary(latency, [outcome.latency for outcome in outcomes]),
        "by_kind": {
            label: {
                "hazards": len(values["avoided"]),
                "avoided_rate": statistics.fmean(values["avoided"]),
                "mapped_rate": statistics.fmean(values["mapped"]),
                "detection_range_m": statistics.median(values["range"]) if values["range"] else None,
            }
            for label, values in sorted(kinds.items())
        },
    }


def _finite_mean(values: Sequence[float]) -> float:
    finite = [value for value in values if math.isfinite(value)]
    return statistics.fmean(finite) if finite else math.nan


def benchmark_table(report: dict[str, object]) -> str:
    meta: dict[str, object] = report["benchmark"]  # type: ignore[assignment]
    methods: dict[str, dict[str, object]] = report["methods"]  # type: ignore[assignment]
    first, last = meta["seeds"]  # type: ignore[misc]
    lines = [
        f"held-out seeds {first}-{last} ({meta['scenarios']} scenarios), {meta['trials_per_scenario']} trial(s) "
        f"each, depth sensor: {meta['depth']}; oracle = ground-truth masks, an upper bound, not a method",
        f"{'method':<8}{'success':>9}{'exposure m':>12}{'clearance m':>13}{'off-road':>10}{'action ms':>12}"
        + "".join(f"{cause:>17}" for cause in CAUSES),
    ]
    for method, summary in methods.items():
        causes: dict[str, int] = summary["failure_causes"]  # type: ignore[assignment]
        lines.append(
            f"{method:<8}{float(summary['success_rate']):>9.0%}{float(summary['exposure_distance_m']):>12.2f}"
            f"{float(summary['clearance_m']):>13.2f}{float(summary['off_road_rate']):>10.0%}"
            f"{action_cell(summary['latency']):>12}" + "".join(f"{causes[cause]:>17}" for cause in CAUSES)  # type: ignore[arg-type]
        )
    labels = sorted({label for summary in methods.values() for label in summary["by_kind"]})  # type: ignore[attr-defined]
    lines.append("hazards kept clear of, by kind (median metres ahead when first on a risk map)")
    lines.append(f"{'kind':<26}" + "".join(f"{method:>16}" for method in methods))
    for label in labels:
        count = next(s["by_kind"][label]["hazards"] for s in methods.values() if label in s["by_kind"])  # type: ignore[index]
        cells = []
        for summary in methods.values():
            kind = summary["by_kind"].get(label)  # type: ignore[attr-defined]
            if kind is None:
                cells.append(f"{'-':>16}")
                continue
            distance = kind["detection_range_m"]
            seen = "" if distance is None else f" ({distance:.0f} m)"
            cells.append(f"{kind['avoided_rate']:.0%}{seen}".rjust(16))
        lines.append(f"{label + f' (n={count})':<26}" + "".join(cells))
    lines.append("success by layout type (a scenario may be several)")
    lines.append(f"{'layout':<26}" + "".join(f"{method:>16}" for method in methods))
    for layout in LAYOUTS:
        found = [summary["by_layout"].get(layout) for summary in methods.values()]  # type: ignore[attr-defined]
        if not any(found):
            continue
        count = next(entry["trials"] for entry in found if entry)
        cells = [f"{'-':>16}" if entry is None else f"{entry['success_rate']:.0%}".rjust(16) for entry in found]
        lines.append(f"{layout + f' (n={count})':<26}" + "".join(cells))
    return "\n".join(lines)
