"""``aras loadtest``'s arguments and what it prints; service/cli.py only wires them in."""

from __future__ import annotations

import argparse
import json
from collections.abc import Callable

from clients import credentials
from clients.loadtest import DEFAULT_TARGET_MS, ENDPOINTS


def positive(kind: type[float] | type[int]) -> Callable[[str], float | int]:
    """An argparse type that refuses zero and negative values when the command line is read, not mid-run."""

    def parse(text: str) -> float | int:
        value = kind(text)
        if not value > 0:
            raise argparse.ArgumentTypeError(f"must be positive, got {text}")
        return value

    return parse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--url", required=True, help="the running service, e.g. http://127.0.0.1:8000")
    parser.add_argument("--endpoint", choices=ENDPOINTS, default="mix", help="mix = 1 reason : 20 riskmap : 20 plan")
    parser.add_argument("--rate", type=positive(float), default=20.0, help="offered requests/s, Poisson (default 20)")
    parser.add_argument("--duration", type=positive(float), default=10.0, help="seconds per run (default 10)")
    parser.add_argument("--concurrency", type=positive(int), help="cap on requests in flight (default: none)")
    parser.add_argument(
        "--target-ms", type=positive(float), default=DEFAULT_TARGET_MS, help="latency target for goodput (default 50)"
    )
    parser.add_argument("--timeout", type=positive(float), default=10.0, help="per-request timeout, s (an error)")
    parser.add_argument("--seed", type=int, default=0, help="arrival schedule and rendering seed")
    parser.add_argument("--shots", type=positive(int), default=16, help="distinct simulator frames sent (16)")
    parser.add_argument("--step", action="store_true", help="step load: raise --rate until the p99 target breaks")
    parser.add_argument("--step-factor", type=positive(float), default=1.25, help="rate multiplier per step")
    parser.add_argument("--max-rate", type=positive(float), default=2000.0, help="the step load's last rate")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    credentials.add_arguments(parser)


def main(args: argparse.Namespace) -> int:
    from clients.loadtest.report import text
    from clients.loadtest.session import LoadOptions, run_loadtest

    options = LoadOptions(
        endpoint=args.endpoint,
        rate_rps=args.rate,
        duration_s=args.duration,
        concurrency=args.concurrency,
        target_ms=args.target_ms,
        timeout_s=args.timeout,
        seed=args.seed,
        shots=args.shots,
        credentials=credentials.from_args(args),
    )
    step = (args.step_factor, args.max_rate) if args.step else None
    report = run_loadtest(args.url, options, step)
    if args.json:
        print(json.dumps(report))
    elif step is None:
        print(text(report))
    else:
        for entry in report["steps"]:
            print(
                f"{entry['offered_rps']:>9.1f} rps: p50 {entry['p50_ms']:.2f} ms, p99 {entry['p99_ms']:.2f} ms, "
                f"errors {100 * entry['error_rate']:.2f} % -> {'held' if entry['held'] else 'broke'}"
            )
        print(f"highest rate that held ({report['criterion']}): {report['highest_held_rps']}")
    return 0
