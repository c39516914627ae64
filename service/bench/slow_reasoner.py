"""``aras bench reasoner``: /riskmap's latency with a slow VLM beside the embedded reasoner, in one run.

Two services, each ``aras serve`` in its own process: one with the embedded rules (heuristic-cv, not a VLM), one
with the openai reasoner pointed at the stub VLM (service/bench/vlm_stub.py), which answers a fixed pothole after
``delay_s``: scripted, so that the stub costs this machine no CPU, as a VLM elsewhere would not. Both get the
same /riskmap requests at concurrency 1, a bike's stream of simulator frames whose scene
changes every ``SCENE_EVERY`` frames (a miss, and a background reasoner call, every few frames), taking turns
request by request. The figures are
each one's p50 and p99, the ratio of the p99s beside its target, and what the slow service's metrics say of the
reasoner: the longest /riskmap wait for it (the smallest histogram bucket holding every wait), and the background
calls started and answered.
"""

from __future__ import annotations

import json
import statistics
import time
import uuid
from typing import Any

import httpx

from clients.loadtest.payloads import Payloads, render_shots
from service.bench.served import metric_sample
from service.bench.vlm_stub import Behaviour, Reply, openai_env, running_stub
from service.observability import LATENCY_BUCKETS
from service.server import serving_in_process

SCENE_EVERY = 5
"""Frames a scene: a new scene (a miss) every quarter-second at the simulator's 20 Hz, far more often than a bike
meets one, so that the misses show in the p99."""
P99_RATIO_TARGET = 1.5
POTHOLE = json.dumps({"hazards": [{"label": "pothole", "risk": 0.8, "reasoning": "in the lane"}], "summary": "pothole"})


def _riskmap_times(urls: tuple[str, str], payloads: Payloads, requests: int) -> tuple[list[float], list[float]]:
    """Seconds each /riskmap of one stream took on each service, after a few untimed warm-up calls; the services
    take turns, request by request, so that a change in the machine's load weighs on both alike."""
    stream = f"bench-{payloads.tag}"
    times: tuple[list[float], list[float]] = ([], [])
    with httpx.Client(timeout=60.0) as client:
        for index in range(-3, requests):
            request = payloads.riskmap(index % len(payloads.shots), f"{payloads.tag}-{index // SCENE_EVERY}")
            data = (request.data or {}) | {"stream_id": stream, "png": "false"}
            for url, measured in zip(urls, times):
                started = time.perf_counter()
                client.post(url + request.path, files=request.files, data=data).raise_for_status()
                if index >= 0:
                    measured.append(time.perf_counter() - started)
    return times


def _longest_wait_bound_s(metrics: str) -> float | None:
    """The smallest bucket bound of ``aras_reason_wait_seconds`` that holds every wait (None: none recorded)."""
    count = metric_sample(metrics, "aras_reason_wait_seconds_count")
    if count == 0:
        return None
    for bound in LATENCY_BUCKETS:
        if metric_sample(metrics, "aras_reason_wait_seconds_bucket", le=repr(float(bound))) >= count:
            return bound
    return float("inf")


def _percentiles_ms(times: list[float]) -> dict[str, float]:
    cuts = statistics.quantiles(times, n=100, method="inclusive")
    return {"p50_ms": round(statistics.median(times) * 1e3, 2), "p99_ms": round(cuts[98] * 1e3, 2)}


def run_slow_reasoner_benchmark(delay_s: float = 5.0, requests: int = 200) -> dict[str, Any]:
    payloads = Payloads(render_shots(16), tag=uuid.uuid4().hex[:8])
    with running_stub(Behaviour("good", delay_s)) as stub:
        # One scripted answer for every scene the run can meet; the rules' own answers are the fallback.
        stub.script.extend(Reply(content=POTHOLE, delay_s=delay_s) for _ in range(requests // SCENE_EVERY + 8))
        with (
            serving_in_process() as embedded,
            serving_in_process(env=openai_env(stub, timeout_s=delay_s + 10.0)) as remote,
        ):
            fast_times, slow_times = _riskmap_times((embedded.url, remote.url), payloads, requests)
            metrics = httpx.get(remote.url + "/metrics", timeout=10.0).text
    fast, slow = _percentiles_ms(fast_times), _percentiles_ms(slow_times)
    started = metric_sample(metrics, "aras_reason_background_total", outcome="started")
    answered = metric_sample(metrics, "aras_reason_background_total", outcome="answered")
    ratio = slow["p99_ms"] / fast["p99_ms"]
    return {
        "requests": requests,
        "scene_every": SCENE_EVERY,
        "reasoner_delay_s": delay_s,
        "embedded": fast,
        "slow_vlm": slow,
        "p99_ratio": round(ratio, 3),
        "p99_ratio_target": f"<= {P99_RATIO_TARGET:g}",
        "holds": ratio <= P99_RATIO_TARGET,
        "slow_vlm_reasoner": {
            "longest_wait_within_s": _longest_wait_bound_s(metrics),
            "background_started": started,
            "background_answered": answered,
        },
    }
