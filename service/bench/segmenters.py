"""The budget's segmenter figures: the learned segmenter beside the classical one, in the same run.

In this process, on 640x360 simulator frames with their depth: the network alone at its internal size (inputs
resized to it, no depth, so no road-plane fit), at the served precision and in float32, and each segmenter's
whole ``segment`` (masks at the frame's size). Over HTTP: /riskmap p50 of a service with each segmenter, both
started side by side and timed in alternating blocks, so that load from elsewhere on the machine falls on both
alike.
"""

from __future__ import annotations

import itertools
import statistics
import time
from collections.abc import Callable

import httpx
import numpy as np
import torch

from clients.loadtest.payloads import DEFAULT_SCENARIO, Payloads
from clients.sim.perception import LABELS
from clients.sim.render import Renderer
from clients.sim.scenario import load_scenario
from service.backends.base import MetricDepth, Segmenter
from service.backends.classical import ClassicalSegmenter
from service.backends.learned import LearnedSegmenter
from service.bench.http import median_ms
from service.core.camera import Intrinsics
from service.server import serving_replicas

ROUNDS = 3


def _frames(count: int) -> list[tuple[np.ndarray, np.ndarray, Intrinsics]]:
    scenario = load_scenario(DEFAULT_SCENARIO)
    frames = []
    for index in range(count):
        trial = scenario.trial(index)
        x, y, yaw, _ = trial.start
        frame = Renderer(trial.intrinsics, trial.mount).render(trial.world, trial.appearance, x, y, yaw)
        frames.append((frame.image, frame.depth, frame.intrinsics))
    return frames


def _median_ms(call: Callable[[int], object], repeats: int, count: int) -> float:
    for index in range(min(repeats, 5)):
        call(index % count)
    times = []
    for index in range(repeats):
        started = time.perf_counter()
        call(index % count)
        times.append(time.perf_counter() - started)
    return statistics.median(times) * 1e3


def segmenter_timings(repeats: int = 50) -> dict[str, float | str]:
    """Median ms on one thread (as a CPU worker runs) of the network alone and of each whole ``segment``."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        frames = _frames(4)
        learned, classical = LearnedSegmenter(), ClassicalSegmenter()
        reference = LearnedSegmenter(precision="float32")  # what auto precision is measured against

        def whole(segmenter: Segmenter) -> Callable[[int], object]:
            # A new MetricDepth per call: its road plane is fitted once per request, as on the service.
            return lambda i: segmenter.segment(frames[i][0], LABELS, MetricDepth(frames[i][1], frames[i][2]))

        with torch.inference_mode():
            return {
                "network_ms": _median_ms(lambda i: learned.probabilities([(frames[i][0], None)]), repeats, len(frames)),
                "network_precision": str(learned.dtype).removeprefix("torch."),
                "network_float32_ms": _median_ms(
                    lambda i: reference.probabilities([(frames[i][0], None)]), repeats, len(frames)
                ),
                "learned_segment_ms": _median_ms(whole(learned), repeats, len(frames)),
                "classical_segment_ms": _median_ms(whole(classical), repeats, len(frames)),
                "frame": f"{frames[0][0].shape[1]}x{frames[0][0].shape[0]}",
                "internal_size": "x".join(map(str, learned.input_size)),
            }
    finally:
        torch.set_num_threads(threads)


def riskmap_p50s(payloads: Payloads, requests: int) -> dict[str, float]:
    """/riskmap p50 (ms) of a service per segmenter, on the payloads' simulator frames with depth, reasoning cached."""
    envs = {"classical": {"ARAS_SEGMENTER": "classical"}, "learned": {"ARAS_SEGMENTER": "learned"}}
    times: dict[str, list[float]] = {name: [] for name in envs}
    with serving_replicas(1, envs["classical"]) as (classical,), serving_replicas(1, envs["learned"]) as (learned,):
        for _ in range(ROUNDS):
            for name, service in (("classical", classical), ("learned", learned)):
                with httpx.Client(base_url=service.url, timeout=60.0) as client:
                    counter = itertools.count()

                    def call(client: httpx.Client = client, counter: itertools.count[int] = counter) -> httpx.Response:
                        request = payloads.riskmap(next(counter), "budget-segmenters")
                        return client.request(request.method, request.path, files=request.files, data=request.data)

                    times[name].append(median_ms(call, max(5, requests // ROUNDS)))
    return {name: statistics.median(values) for name, values in times.items()}
