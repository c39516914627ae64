"""The ``aras`` command line: ``serve``, ``openapi``, ``demo``, ``tour``, ``sim``, ``eval``, ``perception``,
``carla``, ``loadtest``, and ``bench planner``, ``bench http``, ``bench budget``, ``bench step``, ``bench loop``
and ``bench overload``."""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import os
import signal
import sys
import threading
from collections.abc import Sequence
from typing import TYPE_CHECKING, NoReturn

import httpx

from clients import credentials
from clients.loadtest import ENDPOINTS
from clients.loadtest.command import add_arguments as loadtest_arguments
from service.runtime import tune_allocator

if TYPE_CHECKING:
    from clients.credentials import Credentials
    from clients.sim.loop import LoopSettings

URL_CHECK_TIMEOUT_S = 5.0


class CommandError(Exception):
    """A mistake in the command's arguments: ``aras`` prints it as one line and exits with status 2."""


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:
        # argparse prints its usage block first, a dozen lines for some commands; `--help` shows it on request.
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


_DEPTH_MODELS = ("ideal", "stereo", "stereo-automotive", "none")
"""clients.sim.sensors.DEPTH_MODELS, spelled here so that the parser loads no simulator module."""


def _depth_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--depth",
        choices=_DEPTH_MODELS,
        default="ideal",
        help="the bike's depth sensor: ideal (exact, like CARLA's depth camera; the default), stereo (a ZED-2-like "
        "pair), stereo-automotive (a 0.54 m rig), none (RGB only); see clients/sim/sensors.py",
    )


def _loop_arguments(parser: argparse.ArgumentParser, default_jobs: int = 1) -> None:
    _depth_argument(parser)
    parser.add_argument(
        "--riskmap-every",
        type=_positive_int,
        default=1,
        help="a new risk map every K control steps (default: 1, every step)",
    )
    parser.add_argument(
        "--sequential",
        action="store_true",
        help="plan every step on its own frame's risk map, waiting for it (default: plan on the previous frame's "
        "map while this frame's is made)",
    )
    parser.add_argument(
        "--no-memory",
        action="store_true",
        help="send no camera pose with /riskmap: the service keeps no hazard memory for the trials, and /plan sees "
        "only each frame's view (default: each trial's stream remembers its hazards on the ground)",
    )
    parser.add_argument(
        "--latency",
        default="measured",
        help="how the service's time is charged to the bike: measured (each request's round trip, the default), "
        "fixed:MS (every /riskmap and /plan round trip counts MS ms: reproducible), none (the world waits for "
        "every answer); see clients/sim/latency.py",
    )
    parser.add_argument(
        "--jobs",
        type=_positive_int,
        default=default_jobs,
        help=f"trials driven at once against the service, each of 2 or more job slots in a process of its own "
        f"(default: {default_jobs}). Each trial's control rate then shares the machine; on 2 cores, 2 jobs (on 2 "
        "replicas) finish 1.2x sooner (aras bench loop --jobs 1 / 2)",
    )
    parser.add_argument(
        "--replicas",
        type=_positive_int,
        help="processes of aras serve started for the run, each job slot keeping to one (default: one per job, up "
        "to the machine's cores; each loads the configured models, so give 1 to share one GPU's). Replicas share "
        "no interpreter lock: on 2 cores, 2 jobs run 1.1-1.2x faster on 2 replicas than on 1 (aras bench loop "
        "--replicas 1 / 2)",
    )


_EVAL_JOBS = min(os.cpu_count() or 1, 4)
"""An evaluation is judged by its total time, not by one trial's control rate: a job per core, each on its own
replica, at most four (every replica loads the configured models)."""


def _replicas(args: argparse.Namespace) -> int:
    return args.replicas or min(args.jobs, os.cpu_count() or 1)


_METHODS = ("dwa", "no-vlm", "full", "oracle")
"""clients.sim.loop.ALL_METHODS, spelled here so that the parser loads no simulator module."""


def _methods(text: str) -> tuple[str, ...]:
    methods = tuple(method.strip() for method in text.split(",") if method.strip())
    unknown = [method for method in methods if method not in _METHODS]
    if unknown or not methods:
        raise argparse.ArgumentTypeError(f"methods are a comma list of {', '.join(_METHODS)}; got {text!r}")
    return methods


def _positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def _loop_settings(args: argparse.Namespace, keys: Credentials | None = None) -> LoopSettings:
    from clients.sim.latency import LatencyMode
    from clients.sim.loop import LoopSettings

    try:
        latency = LatencyMode.parse(args.latency)
    except ValueError as error:
        raise CommandError(f"--latency: {error}") from None
    settings = LoopSettings(
        riskmap_every=args.riskmap_every,
        pipeline=not args.sequential,
        depth=args.depth,
        latency=latency,
        memory=not args.no_memory,
    )
    return settings if keys is None else dataclasses.replace(settings, credentials=keys)


def _keys(args: argparse.Namespace) -> Credentials:
    """The keys given; for the services a run starts for itself (no --url), keys generated where none is given."""
    return credentials.from_args(args, starts_service=not args.url)


def _require_service(url: str) -> None:
    """A given ``--url`` answers ``/livez`` as an ARAS service does, or the command stops before it starts."""
    try:
        status = httpx.get(f"{url.rstrip('/')}/livez", timeout=URL_CHECK_TIMEOUT_S).status_code
    except (httpx.HTTPError, httpx.InvalidURL) as error:
        raise CommandError(f"--url {url}: no service answers there ({error or type(error).__name__})") from None
    if status != 200:
        raise CommandError(f"--url {url}: GET /livez answered {status}, not an ARAS service")


def _check_arguments(args: argparse.Namespace) -> None:
    """What can be checked before anything starts: scenario files, and the services named by ``--url``."""
    urls = getattr(args, "url", None) or []
    urls = [urls] if isinstance(urls, str) else urls
    if getattr(args, "replicas", None) is not None and urls:
        raise CommandError("--replicas starts services for the run; it cannot be given with --url")
    paths = [getattr(args, "scenario", None), *(getattr(args, "scenarios", None) or [])]
    if any(path is not None for path in paths):
        from clients.sim.scenario import ScenarioError, load_scenario  # deferred: it loads the renderer and torch

        try:
            for path in filter(None, paths):
                load_scenario(path)
        except ScenarioError as error:  # it names the file and the field
            raise CommandError(str(error)) from None
    for url in urls:
        _require_service(url)


def main(argv: Sequence[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    tune_allocator()
    if args.command != "serve" and threading.current_thread() is threading.main_thread():
        # A command's services and job processes are stopped by its finally blocks; SIGTERM (kill, pkill, a CI
        # timeout) would end the process without them and leave the replicas it started running.
        signal.signal(signal.SIGTERM, lambda signum, _: sys.exit(128 + signum))
    try:
        _check_arguments(args)
        return _run(args)
    except CommandError as error:
        print(f"aras {args.command}: {error}", file=sys.stderr)
        return 2


def _parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="aras", description="ARAS: rider assistance from a front camera.")
    commands = parser.add_subparsers(dest="command", required=True)
    demo = commands.add_parser("demo", help="the closed loop on paper scenario 1, three methods: rows and figures")
    demo.add_argument("--trials", type=int, default=2, help="per method (default: 2)")
    demo.add_argument("--out", default="demo-output", help="folder for results.json and the figures")
    tour = commands.add_parser("tour", help="call /reason, /riskmap and /plan once on a synthetic frame, print them")
    credentials.add_arguments(tour)
    serve = commands.add_parser("serve", help="run the HTTP service (settings from ARAS_* environment variables)")
    serve.add_argument("--host", help="overrides ARAS_HOST")
    serve.add_argument("--port", type=int, help="overrides ARAS_PORT")
    sim = commands.add_parser("sim", help="closed-loop trials of a scenario over HTTP (starts a service unless --url)")
    sim.add_argument("--scenario", required=True, help="a scenario JSON file (clients/sim/scenarios/ has some)")
    sim.add_argument(
        "--method",
        choices=_METHODS,
        default="full",
        help="oracle: the full method fed the renderer's ground-truth masks (an upper bound, not a method)",
    )
    sim.add_argument("--trials", type=int, help="default: the scenario's own count")
    sim.add_argument("--seed", type=int, help="default: the scenario's own seed")
    sim.add_argument(
        "--url",
        action="append",
        default=[],
        help="a running service (give several to spread the job slots over them); default: start --replicas",
    )
    sim.add_argument("--json", action="store_true", help="print one JSON object")
    sim.add_argument("--publish", action="store_true", help="post every step to the service's feed for /dashboard/")
    credentials.add_arguments(sim, feed=True)
    _loop_arguments(sim)
    evaluation = commands.add_parser("eval", help="the paper's three scenarios x three methods, like its Table I")
    evaluation.add_argument("--trials", type=int, help="per scenario and method; default: each scenario's own")
    evaluation.add_argument(
        "--scenarios", nargs="+", help="scenario JSON files; default: the paper's three (clients/sim/scenarios/paper-*)"
    )
    evaluation.add_argument(
        "--url",
        action="append",
        default=[],
        help="a running service (give several to spread the job slots over them); default: start --replicas",
    )
    evaluation.add_argument(
        "--benchmark",
        action="store_true",
        help="the held-out generated scenarios (seeds 10000-10199) x dwa, no-vlm, full and oracle: one table",
    )
    evaluation.add_argument(
        "--count", type=_positive_int, default=200, help="--benchmark: the first N held-out scenarios (default: 200)"
    )
    evaluation.add_argument(
        "--methods",
        type=_methods,
        default=_METHODS,
        help=f"--benchmark: a comma list of the methods to ride (default: {','.join(_METHODS)})",
    )
    evaluation.add_argument(
        "--reasoner-latency",
        type=float,
        metavar="S",
        help="run the services started for the eval with the openai reasoner pointed at the stub VLM "
        "(service/bench/vlm_stub.py) answering the embedded rules' hazards after S seconds: the same reasoning, "
        "slow",
    )
    evaluation.add_argument("--out", default="eval-output", help="folder for results.json and the figures")
    evaluation.add_argument("--json", action="store_true", help="print one JSON object")
    credentials.add_arguments(evaluation)
    _loop_arguments(evaluation, default_jobs=_EVAL_JOBS)
    perception = commands.add_parser("perception", help="segmenter IoU and reasoner recall on rendered ground truth")
    perception.add_argument("--trials", type=int, default=5, help="per scenario, at most its own count (default: 5)")
    perception.add_argument("--scenarios", nargs="+", help="scenario JSON files; default: clients/sim/scenarios/")
    perception.add_argument("--out", help="also write perception.json to this folder")
    _depth_argument(perception)
    perception.add_argument("--json", action="store_true", help="print one JSON object")
    scenarios = commands.add_parser("scenarios", help="procedural scenario files")
    scenario_commands = scenarios.add_subparsers(dest="scenarios_command", required=True)
    generate = scenario_commands.add_parser("generate", help="write N passable random scenarios (seeds S..S+N-1)")
    generate.add_argument("--count", type=_positive_int, required=True)
    generate.add_argument("--seed", type=int, required=True, help="the first scenario's seed (tune below 10000)")
    generate.add_argument("--out", required=True, help="folder to write generated-<seed>.json files to")
    carla = commands.add_parser("carla", help="the closed loop of aras sim with a CARLA server's cameras (extra carla)")
    carla.add_argument("--host", default="127.0.0.1", help="the CARLA server (default: 127.0.0.1)")
    carla.add_argument("--port", type=int, default=2000, help="its RPC port (default: 2000)")
    carla.add_argument("--timeout", type=float, default=10.0, help="seconds to wait for the server (default: 10)")
    carla.add_argument("--scenario", required=True, help="a scenario JSON file (clients/sim/scenarios/ has some)")
    carla.add_argument("--method", choices=["dwa", "no-vlm", "full"], default="full")
    carla.add_argument("--trials", type=int, help="default: the scenario's own count")
    carla.add_argument("--url", help="a running service; default: start one on the embedded defaults")
    carla.add_argument("--spawn-point", default="0", help="our origin in the map: a spawn point index or x,y,z,yaw")
    for kind in ("pothole", "puddle", "gravel"):
        carla.add_argument(f"--{kind}-blueprint", help=f"blueprint id shown for {kind} hazards (stock CARLA has none)")
    carla.add_argument("--out", help="also write results.json and the trajectory figure to this folder")
    carla.add_argument("--json", action="store_true", help="print one JSON object")
    credentials.add_arguments(carla)
    stub = commands.add_parser("vlm-stub", help="a stand-in OpenAI-compatible VLM server (service/bench/vlm_stub.py)")
    stub.add_argument("--host", default="127.0.0.1")
    stub.add_argument("--port", type=int, default=8001)
    stub.add_argument("--delay", type=float, default=0.0, help="seconds before each answer (default: 0)")
    stub.add_argument(
        "--mode",
        choices=["good", "fail", "garbage"],
        default="good",
        help="good: the embedded rules' hazards as a VLM's JSON; fail: 503; garbage: content that is not JSON",
    )
    train = commands.add_parser("train", help="train a model")
    train_targets = train.add_subparsers(dest="target", required=True)
    from clients.train.command import add_arguments as train_arguments

    train_arguments(train_targets.add_parser("segmenter", help="the learned segmenter, on simulated frames"))
    loadtest_arguments(commands.add_parser("loadtest", help="open-loop load against a running service"))
    spec = commands.add_parser("openapi", help="write the service's OpenAPI document")
    spec.add_argument("--out", default="openapi/openapi.json", help="path, or - for stdout")
    bench = commands.add_parser("bench", help="benchmarks that print figures")
    targets = bench.add_subparsers(dest="target", required=True)
    planner = targets.add_parser("planner", help="vectorized planner vs a per-rollout Python loop")
    planner.add_argument("--device", default="cpu", help="torch device, e.g. cpu or cuda (default: cpu)")
    planner.add_argument("--repeats", type=int, default=30, help="timed runs per case (default: 30)")
    planner.add_argument("--json", action="store_true", help="print one JSON object")
    http = targets.add_parser("http", help="latency over HTTP at concurrency 1 (starts aras serve unless --url)")
    http.add_argument("--url", help="a running service to measure instead")
    http.add_argument("--requests", type=int, default=300, help="timed requests per endpoint (default: 300)")
    budget = targets.add_parser("budget", help="every figure of the performance budget beside its target")
    budget.add_argument("--url", help="a running service to measure instead of starting aras serve")
    budget.add_argument("--requests", type=int, default=300, help="timed requests per concurrency-1 figure")
    budget.add_argument("--device", default="cpu", help="torch device of the in-process figures (default: cpu)")
    budget.add_argument("--json", action="store_true", help="print one JSON object")
    slow = targets.add_parser("reasoner", help="/riskmap p50 and p99 with a slow stub VLM beside the embedded rules")
    slow.add_argument("--delay", type=float, default=5.0, help="seconds the stub VLM takes to answer (default: 5)")
    slow.add_argument("--requests", type=_positive_int, default=200, help="timed /riskmap per service (default: 200)")
    step = targets.add_parser("step", help="one closed-loop step's CPU cost, stage by stage, on simulator frames")
    step.add_argument("--frames", type=int, default=40, help="frames per paper scenario (default: 40)")
    loop = targets.add_parser("loop", help="CPU per closed-loop step over HTTP, service and simulator apart")
    loop.add_argument("--scenario", help="a scenario JSON file (default: paper scenario 3)")
    loop.add_argument("--method", choices=["dwa", "no-vlm", "full"], default="full")
    loop.add_argument("--trials", type=_positive_int, default=4, help="trials driven (default: 4)")
    _loop_arguments(loop, default_jobs=2)  # as the README's aras eval runs
    overload = targets.add_parser("overload", help="2x the highest sustainable rate: shedding, memory, recovery")
    overload.add_argument("--url", help="a running service (its memory is then not reported)")
    overload.add_argument("--endpoint", choices=ENDPOINTS, default="mix")
    overload.add_argument("--rate", type=float, help="the sustainable rate, rps; default: found by a step load")
    overload.add_argument("--duration", type=float, default=60.0, help="seconds at twice that rate (default: 60)")
    overload.add_argument("--target-ms", type=float, default=500.0, help="p99 a sustainable rate keeps (500)")
    return parser


def _run(args: argparse.Namespace) -> int:
    if args.command == "demo":
        from pathlib import Path

        from clients.sim.demo import run_demo

        return run_demo(Path(args.out), max(1, args.trials))
    if args.command == "tour":
        from service.tour import main as tour

        api_key = credentials.from_args(args, starts_service=True).api_key
        assert api_key is not None  # generated when not given
        return tour(api_key)
    if args.command == "serve":
        from service.server import serve

        return serve(host=args.host, port=args.port)
    if args.command == "sim":
        from clients.sim.run import print_summary, run_sim

        report = run_sim(
            args.scenario,
            args.method,
            args.trials,
            args.seed,
            args.url,
            _loop_settings(args, _keys(args)),
            progress=not args.json,
            publish=args.publish,
            jobs=args.jobs,
            replicas=_replicas(args),
        )
        print_summary(report, args.json)
        return 0
    if args.command == "train":
        from clients.train.command import train_command

        return train_command(args)
    if args.command == "scenarios":
        from pathlib import Path

        from clients.sim.generate import generate_scenarios, write_scenarios

        paths = write_scenarios(generate_scenarios(args.count, args.seed), Path(args.out))
        print(f"wrote {len(paths)} scenarios to {args.out}")
        return 0
    if args.command == "vlm-stub":
        from service.bench.vlm_stub import Behaviour, running_stub

        with running_stub(Behaviour(args.mode, args.delay), args.host, args.port) as running:
            print(f"stub VLM at {running.url} (model stub-vlm-7b), {args.mode} after {args.delay:g} s; Ctrl-C stops it")
            with contextlib.suppress(KeyboardInterrupt):
                threading.Event().wait()
        return 0
    if args.command == "eval":
        return _eval_with_slow_reasoner(args) if args.reasoner_latency is not None else _evaluate(args)
    if args.command == "perception":
        from clients.sim.perception import perception_command

        return perception_command(args)
    if args.command == "carla":
        from clients.carla_bridge.run import carla_command

        return carla_command(args)
    if args.command == "loadtest":
        from clients.loadtest.command import main as loadtest

        return loadtest(args)
    if args.command == "openapi":
        from service.server import write_openapi

        return write_openapi(args.out)
    if args.target == "budget":
        from service.bench.budget import print_budget, run_budget

        print_budget(run_budget(url=args.url, requests=max(1, args.requests), device=args.device), args.json)
        return 0
    if args.target == "overload":
        from service.bench.overload import run_overload

        print(json.dumps(run_overload(args.url, args.endpoint, args.rate, args.duration, args.target_ms)))
        return 0
    if args.target == "reasoner":
        from service.bench.slow_reasoner import run_slow_reasoner_benchmark

        if not args.delay >= 0:
            raise CommandError("--delay must be >= 0 seconds")
        print(json.dumps(run_slow_reasoner_benchmark(args.delay, args.requests)))
        return 0
    if args.target == "step":
        from service.bench.step import run_step_benchmark

        print(json.dumps(run_step_benchmark(max(1, args.frames))))
        return 0
    if args.target == "loop":
        from service.bench.loop import DEFAULT_SCENARIO, run_loop_benchmark

        scenario = args.scenario or DEFAULT_SCENARIO
        print(
            json.dumps(
                run_loop_benchmark(scenario, args.method, args.trials, args.jobs, _loop_settings(args), _replicas(args))
            )
        )
        return 0
    if args.target == "http":
        from service.bench.http import run_http_benchmark

        print(json.dumps(run_http_benchmark(url=args.url, requests=max(1, args.requests))))
        return 0
    from service.bench.planner import run_planner_benchmark

    report = run_planner_benchmark(device=args.device, repeats=max(1, args.repeats))
    if args.json:
        print(json.dumps(report))
    else:
        for case in report["cases"]:
            print(
                f"{case['rollouts']:>6} rollouts x {case['steps']} steps: {case['median_ms']:.3f} ms median, "
                f"{case['us_per_rollout']:.3f} us/rollout; with the corridor search "
                f"{case['with_corridor_median_ms']:.3f} ms ({case['corridor_ratio']:.2f}x)"
            )
        reference = report["reference"]
        print(
            f"reference loop: {reference['us_per_rollout']:.1f} us/rollout; "
            f"speed-up {report['speedup_vs_reference']:.0f}x; fusion of 8 hazards "
            f"{report['fusion']['median_ms']:.3f} ms; device {report['device']}"
        )
    return 0


def _eval_with_slow_reasoner(args: argparse.Namespace) -> int:
    """``aras eval`` with the services it starts asking the stub VLM, which answers after --reasoner-latency."""
    from service.bench.vlm_stub import Behaviour, openai_env, running_stub

    if args.url:
        raise CommandError("--reasoner-latency configures the services the eval starts; not with --url")
    if not args.reasoner_latency >= 0:
        raise CommandError("--reasoner-latency must be >= 0 seconds")
    with running_stub(Behaviour("good", args.reasoner_latency)) as stub:
        # The replicas are processes started from this environment (service.server.serving_replicas).
        os.environ.update(openai_env(stub, timeout_s=args.reasoner_latency + 10.0))
        return _evaluate(args)


def _evaluate(args: argparse.Namespace) -> int:
    """``aras eval``: the held-out benchmark, or the paper's Table I."""
    from pathlib import Path

    if args.benchmark:
        from clients.sim.benchmark import benchmark_table, run_benchmark

        report = run_benchmark(
            args.count,
            methods=args.methods,
            trials=args.trials or 1,
            urls=args.url,
            settings=_loop_settings(args, _keys(args)),
            progress=not args.json,
            jobs=args.jobs,
            replicas=_replicas(args),
        )
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / f"benchmark-{args.depth}.json").write_text(json.dumps(report, indent=2))
        print(json.dumps(report) if args.json else benchmark_table(report))
        return 0
    from clients.sim.evaluate import PAPER_SCENARIOS, evaluate_and_write, table

    report, written = evaluate_and_write(
        Path(args.out),
        scenarios=args.scenarios or PAPER_SCENARIOS,
        trials=args.trials,
        urls=args.url,
        settings=_loop_settings(args, _keys(args)),
        progress=not args.json,
        jobs=args.jobs,
        replicas=_replicas(args),
    )
    if args.json:
        print(
            json.dumps(
                {
                    "entries": [
                        {k: v for k, v in e.items() if k not in ("paths", "trials_detail")} for e in report["entries"]
                    ],
                    "written": [str(p) for p in written],
                }
            )
        )
    else:
        print(table(report))
        print("wrote " + ", ".join(str(p) for p in written))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
