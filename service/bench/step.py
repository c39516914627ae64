"""``aras bench step``: what one closed-loop step costs on the CPU, stage by stage, on simulator frames.

Frames of the paper's three scenarios are rendered along each road, and every stage of a step is timed in turn
on each of them in this process: the client's render and uploads, the service's decoding, the risk map with
every hazard kind asked for (whole, then the stages inside it), and the answer's cost PNG. Medians in
milliseconds. The engine is built first, so everything runs on one OpenCV and one torch thread, as on a CPU
worker.
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable
from functools import partial
from operator import attrgetter
from pathlib import Path
from typing import TypeVar

from clients.sim.loop import SimEnvironment, trial_rng
from clients.sim.scenario import load_scenario
from service.backends.base import MetricDepth
from service.backends.cues import KINDS, find_cues
from service.backends.relief import find_depressions
from service.backends.road_surface import off_road_mask
from service.core.fusion import FusionWeights
from service.engine import DeviceEngine, LabelledRisk, RiskmapJob
from service.imaging import decode_depth, decode_image, encode_depth_pgm, encode_jpeg, encode_png16
from service.settings import Settings

SCENARIOS = Path(__file__).resolve().parents[2] / "clients" / "sim" / "scenarios"
PAPER_SCENARIOS = tuple(sorted(SCENARIOS.glob("paper-*.json")))
STEPS_BETWEEN_FRAMES = 2
"""Simulator steps (50 ms each) between two timed frames: 0.8 m at 8 m/s, so the frames cover the approach."""
_MAX_PIXELS = 640 * 360 * 4

T = TypeVar("T")


def run_step_benchmark(frames_per_scenario: int = 40) -> dict[str, object]:
    """Median milliseconds of every stage, over ``frames_per_scenario`` frames of each paper scenario."""
    engine = DeviceEngine("cpu", Settings())
    hazards = [LabelledRisk(kind, 0.8) for kind in KINDS]  # every kind the embedded segmenter finds
    times: dict[str, list[float]] = {}

    def timed(stage: str, work: Callable[..., T], *args: object) -> T:
        started = time.perf_counter()
        result = work(*args)
        times.setdefault(stage, []).append(1e3 * (time.perf_counter() - started))
        return result

    for path in PAPER_SCENARIOS:
        scenario = load_scenario(path)
        environment = SimEnvironment(scenario.trial(0), trial_rng(scenario, 0))
        for _ in range(frames_per_scenario):
            frame = timed("render", environment.observe)
            jpeg = timed("encode_jpeg", encode_jpeg, frame.image, environment.jpeg_quality)
            depth_pgm = timed("encode_depth", encode_depth_pgm, frame.depth)
            image = timed("decode_image", decode_image, jpeg, "image", _MAX_PIXELS)
            depth = timed("decode_depth", decode_depth, depth_pgm, "depth", _MAX_PIXELS)
            job = RiskmapJob(image, hazards, FusionWeights(), depth, frame.intrinsics)
            (outcome,) = timed("riskmap_engine", engine.riskmap, [job])
            # The stages inside it, each on its own (a MetricDepth fits its geometry once, on first use).
            timed("cues", partial(find_cues, potholes=False), image)
            metric = MetricDepth(depth, frame.intrinsics)
            geometry = timed("road_plane", attrgetter("geometry"), metric)
            if geometry is not None:
                timed("heights", attrgetter("height"), geometry)
            timed("relief", find_depressions, metric)
            timed("road_surface", off_road_mask, image)
            timed("encode_cost_png", encode_png16, outcome.cost, outcome.max_cost)
            for _ in range(STEPS_BETWEEN_FRAMES):
                environment.step(0.0, 0.0, 0.05)
    return {
        "frames": frames_per_scenario * len(PAPER_SCENARIOS),
        "median_ms": {stage: round(statistics.median(values), 3) for stage, values in times.items()},
    }
