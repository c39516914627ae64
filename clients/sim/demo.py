"""``aras demo`` (``make demo``): the closed loop end to end on the embedded defaults, in about a minute.

Paper scenario 1 (a small pothole in the bike's lane) with each of the three methods: a local service is
started, the simulator drives it over HTTP, and the Table I rows, the trajectory figure and the RGB /
segmentation / risk-map triptych come out. The embedded reasoner and segmenter are classical computer vision,
not a VLM. ``aras eval`` is the full evaluation; ``aras tour`` calls each endpoint once and prints the answers.
"""

from __future__ import annotations

from pathlib import Path

from clients.credentials import generated
from clients.sim.evaluate import PAPER_SCENARIOS, evaluate_and_write, table
from clients.sim.loop import METHODS, LoopSettings
from clients.sim.run import print_summary

DEMO_TRIALS = 2


def run_demo(
    out_dir: Path = Path("demo-output"), trials: int = DEMO_TRIALS, scenario: Path = PAPER_SCENARIOS[0]
) -> int:
    print(
        f"Closed loop on {scenario.stem}, {trials} trials per method, embedded defaults "
        "(heuristic-cv reasoner and classical-cv segmenter: classical computer vision, not a VLM)",
        flush=True,
    )
    settings = LoopSettings(credentials=generated())  # for the service the demo starts for itself
    report, written = evaluate_and_write(out_dir, [scenario], METHODS, trials, settings=settings, progress=True)
    for entry in report["entries"]:  # type: ignore[union-attr]
        print_summary(entry, as_json=False)
    print(table(report))
    print("wrote " + ", ".join(str(path) for path in written))
    return 0
