"""``aras bench http``: per-request latency over real HTTP at concurrency 1, medians, one JSON object.

Unless ``--url`` names a running service, it starts ``aras serve`` as a separate process on a loopback port, so
the client's own work does not share the server's interpreter. ``/livez`` is measured alongside as the floor
that the HTTP stack alone costs.
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable

import httpx

from service.imaging import encode_jpeg
from service.server import serving_in_process
from service.synthetic import Pothole, road_frame, road_scene


def median_ms(call: Callable[[], httpx.Response], requests: int) -> float:
    """Median latency of ``requests`` sequential calls (after up to 20 untimed warm-up calls), in ms."""
    for _ in range(min(20, requests)):
        call().raise_for_status()
    times = []
    for _ in range(requests):
        start = time.perf_counter()
        call().raise_for_status()
        times.append(time.perf_counter() - start)
    return statistics.median(times) * 1e3


def run_http_benchmark(url: str | None = None, requests: int = 300) -> dict[str, object]:
    scene = road_scene([Pothole(x=11.0, y=0.0, semi_x=0.8, semi_y=0.6, depth=0.08)])
    jpeg = encode_jpeg(road_frame(scene))
    k = scene.intrinsics
    with serving_in_process(url) as service, httpx.Client(base_url=service.url, timeout=30.0) as client:

        def post_frame(path: str, **fields: str) -> httpx.Response:
            return client.post(path, files={"image": ("frame.jpg", jpeg, "image/jpeg")}, data={"speed": "10", **fields})

        riskmap_id = post_frame("/riskmap").json()["riskmap_id"]
        plan = {
            "state": {"x": 0.0, "y": 0.0, "yaw": 0.0, "v": 10.0, "steer": 0.0},
            "goal": {"x": 60.0, "y": 0.0},
            "intrinsics": {"fx": k.fx, "fy": k.fy, "cx": k.cx, "cy": k.cy},
            "extrinsics": scene.extrinsics.matrix.tolist(),
        }
        figures = {
            "livez_p50_ms": median_ms(lambda: client.get("/livez"), requests),
            "plan_p50_ms": median_ms(lambda: client.post("/plan", json={**plan, "riskmap_id": riskmap_id}), requests),
            "plan_dwa_p50_ms": median_ms(lambda: client.post("/plan", json=plan), requests),
            "reason_cache_hit_p50_ms": median_ms(lambda: post_frame("/reason"), requests),
            "reason_cache_hit_scene_id_p50_ms": median_ms(lambda: post_frame("/reason", scene_id="bench"), requests),
            "riskmap_p50_ms": median_ms(lambda: post_frame("/riskmap"), max(10, requests // 5)),
        }
        rollouts = client.post("/plan", json=plan).json()["rollouts"]
    return {
        **{name: round(value, 3) for name, value in figures.items()},
        "plan_rollouts": rollouts,
        "frame": [int(scene.depth.shape[1]), int(scene.depth.shape[0])],
        "requests": requests,
        "concurrency": 1,
        "server": url or "aras serve (started by the benchmark)",
    }
