"""``aras carla``: the trials of ``aras sim`` with CARLA's cameras, against the same service and scored the same way.

CARLA is connected to before the service is started, so a missing package or server fails in one line at once.
Each trial draws its start, hazards and noise as ``ClosedLoop.run`` does for the simulator (the same seeds); the
sim's appearance (asphalt, shadows) does not apply: CARLA's map and weather are what the server has.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import asdict
from pathlib import Path

from clients import credentials
from clients.carla_bridge.environment import CarlaEnvironment, Stage
from clients.carla_bridge.props import PropChoice
from clients.carla_bridge.world import CarlaStage, CarlaUnavailableError, parse_spawn_point
from clients.sim.loop import ClosedLoop, LoopSettings, Method, trial_rng
from clients.sim.rider import Rider
from clients.sim.run import print_summary, service_url, sim_report
from clients.sim.scenario import Scenario, load_scenario
from clients.sim.world import HazardKind


def _hazard_kinds(scenario: Scenario) -> list[tuple[HazardKind, bool]]:
    return [(spec.kind, spec.water_filled) for spec in scenario.hazards]


def run_carla(
    scenario: Scenario,
    scenario_path: str | Path,
    method: Method,
    trials: int,
    stage: Stage,
    base_url: str,
    props: PropChoice,
    settings: LoopSettings = LoopSettings(),
    progress: bool = False,
) -> dict[str, object]:
    """``trials`` trials on an entered ``stage`` through the service at ``base_url``; ``aras sim``'s report."""
    outcomes = []
    with ClosedLoop(base_url, settings) as loop:
        for index in range(trials):
            rng = trial_rng(scenario, index)
            with CarlaEnvironment(stage, scenario.trial(index), scenario.camera, props, rng) as environment:
                outcomes.append(loop.drive(environment, method, Rider(rng=rng), f"carla-{scenario.name}-{index}"))
            if progress:
                print(
                    f"\r{scenario.name} {method} in CARLA: trial {index + 1}/{trials}",
                    end="",
                    file=sys.stderr,
                    flush=True,
                )
    if progress:
        print(file=sys.stderr)
    carla = {"anchor": asdict(stage.anchor), "unshown_hazards": props.unshown(_hazard_kinds(scenario))}
    return sim_report(scenario, scenario_path, method, outcomes, settings) | {"carla": carla}


def carla_command(args: argparse.Namespace) -> int:
    """``aras carla``: one line on stderr and exit status 2 when CARLA (package, server, blueprint) is missing."""
    try:
        spawn_point = parse_spawn_point(args.spawn_point)
    except ValueError as error:
        print(f"aras carla: --spawn-point: {error}", file=sys.stderr)
        return 2
    scenario = load_scenario(args.scenario)
    props = PropChoice(args.pothole_blueprint, args.puddle_blueprint, args.gravel_blueprint)
    keys = credentials.from_args(args, starts_service=args.url is None)
    settings = LoopSettings(credentials=keys)
    try:
        with CarlaStage(args.host, args.port, args.timeout, settings.dt_s, spawn_point) as stage:
            stage.require(props.blueprints(_hazard_kinds(scenario)))
            for kind in props.unshown(_hazard_kinds(scenario)):
                print(f"aras carla: no blueprint for {kind} hazards: not shown in CARLA, still scored", file=sys.stderr)
            with service_url(args.url, keys) as base:
                trials = args.trials if args.trials is not None else scenario.trials
                report = run_carla(
                    scenario, args.scenario, args.method, trials, stage, base, props, settings, not args.json
                )
    except CarlaUnavailableError as error:
        print(f"aras carla: {error}", file=sys.stderr)
        return 2
    if args.out is not None:
        from clients.sim.evaluate import write_results

        written = write_results({"entries": [report]}, Path(args.out))
        print("wrote " + ", ".join(str(p) for p in written), file=sys.stderr)
    print_summary(report, args.json)
    return 0
