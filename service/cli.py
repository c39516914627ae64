"""The ``aras`` command line: ``serve``, ``openapi``, ``demo``, ``sim``, ``eval``, ``bench planner`` and
``bench http``."""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="aras", description="ARAS: rider assistance from a front camera.")
    commands = parser.add_subparsers(dest="command", required=True)
    commands.add_parser("demo", help="run the core engine on a synthetic pothole scene and print the plans")
    serve = commands.add_parser("serve", help="run the HTTP service (settings from ARAS_* environment variables)")
    serve.add_argument("--host", help="overrides ARAS_HOST")
    serve.add_argument("--port", type=int, help="overrides ARAS_PORT")
    sim = commands.add_parser("sim", help="closed-loop trials of a scenario over HTTP (starts a service unless --url)")
    sim.add_argument("--scenario", required=True, help="a scenario JSON file (clients/sim/scenarios/ has some)")
    sim.add_argument("--method", choices=["dwa", "no-vlm", "full"], default="full")
    sim.add_argument("--trials", type=int, help="default: the scenario's own count")
    sim.add_argument("--seed", type=int, help="default: the scenario's own seed")
    sim.add_argument("--url", help="a running service; default: start one on the embedded defaults")
    sim.add_argument("--json", action="store_true", help="print one JSON object")
    evaluation = commands.add_parser("eval", help="the paper's three scenarios x three methods, like its Table I")
    evaluation.add_argument("--trials", type=int, help="per scenario and method; default: each scenario's own")
    evaluation.add_argument("--url", help="a running service; default: start one on the embedded defaults")
    evaluation.add_argument("--out", default="eval-output", help="folder for results.json and the figures")
    evaluation.add_argument("--json", action="store_true", help="print one JSON object")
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
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    if args.command == "demo":
        from service.demo import main as demo

        return demo()
    if args.command == "serve":
        from service.server import serve

        return serve(host=args.host, port=args.port)
    if args.command == "sim":
        from clients.sim.run import print_summary, run_sim

        report = run_sim(args.scenario, args.method, args.trials, args.seed, args.url, progress=not args.json)
        print_summary(report, args.json)
        return 0
    if args.command == "eval":
        from pathlib import Path

        from clients.sim.evaluate import run_eval, table, write_results

        report = run_eval(trials=args.trials, url=args.url, progress=not args.json)
        written = write_results(report, Path(args.out))
        if args.json:
            print(
                json.dumps(
                    {
                        "entries": [
                            {k: v for k, v in e.items() if k not in ("paths", "trials_detail")}
                            for e in report["entries"]
                        ],
                        "written": [str(p) for p in written],
                    }
                )
            )
        else:
            print(table(report))
            print("wrote " + ", ".join(str(p) for p in written))
        return 0
    if args.command == "openapi":
        from service.server import write_openapi

        return write_openapi(args.out)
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
                f"{case['us_per_rollout']:.3f} us/rollout"
            )
        reference = report["reference"]
        print(
            f"reference loop: {reference['us_per_rollout']:.1f} us/rollout; "
            f"speed-up {report['speedup_vs_reference']:.0f}x; fusion of 8 hazards "
            f"{report['fusion']['median_ms']:.3f} ms; device {report['device']}"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
