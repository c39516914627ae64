"""``aras bench planner``: the vectorized planner against a per-rollout Python loop of the same cost.

Every case runs on one 640×360 risk map fused from 8 hazards, 30 steps: the planner as the service runs it
(``footprint="auto"``, the corridor searched and tracked), and beside it the DWA alone (no corridor: what the
corridor search and its critic cost, as a ratio), the same planner always reading the footprint-inflated ground
grid once a waypoint (``grid``; its build is in every plan's time) and always sampling every body point in the image
(``exact``, as the reference loop does). Medians over repeated runs in one process; on CUDA every run is
synchronized.
"""

from __future__ import annotations

import math
import statistics
import time
from collections.abc import Callable

import cv2
import numpy as np
import torch

from service.bench.reference import reference_score
from service.core.camera import CameraMount, Intrinsics, extrinsics_from_mount
from service.core.fusion import Hazard, fuse_risk_map
from service.core.planner import BikeState, Planner, PlannerConfig, PlanRequest, held_speed, sight_limit

WIDTH, HEIGHT = 640, 360
CASES = ((21, 21), (40, 50), (100, 100))
"""Grid shapes of the cases: 441, 2,000 and 10,000 rollouts."""
GPU_CASE = (128, 128)
"""16,384 rollouts, the GPU target's size."""
REFERENCE_GRID = (21, 21)


def benchmark_hazards(count: int = 8, seed: int = 0) -> list[Hazard]:
    """``count`` elliptic hazards scattered over the road part of the frame."""
    rng = np.random.default_rng(seed)
    hazards = []
    for index in range(count):
        mask = np.zeros((HEIGHT, WIDTH), dtype=np.uint8)
        center = (int(rng.integers(80, WIDTH - 80)), int(rng.integers(HEIGHT // 2, HEIGHT - 20)))
        axes = (int(rng.integers(15, 70)), int(rng.integers(6, 25)))
        cv2.ellipse(mask, center, axes, 0.0, 0.0, 360.0, 1, thickness=-1)
        hazards.append(
            Hazard(
                f"hazard-{index}",
                mask.astype(bool),
                float(rng.uniform(0.2, 1.0)),
                float(rng.uniform(0.3, 1.0)),
                float(rng.uniform(0.0, 0.15)),
            )
        )
    return hazards


def _median_ms(run: Callable[[], object], repeats: int, synchronize: Callable[[], None]) -> float:
    for _ in range(3):
        run()
    synchronize()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        run()
        synchronize()
        times.append(time.perf_counter() - start)
    return statistics.median(times) * 1e3


def _synchronizer(device: torch.device) -> Callable[[], None]:
    return torch.cuda.synchronize if device.type == "cuda" else (lambda: None)


def fusion_benchmark(device: str = "cpu", repeats: int = 30) -> dict[str, object]:
    """Risk fusion alone: the 8 benchmark hazards into one 640×360 map, median over ``repeats`` runs."""
    torch_device = torch.device(device)
    hazards = benchmark_hazards()
    median = _median_ms(
        lambda: fuse_risk_map(hazards, HEIGHT, WIDTH, device=torch_device), repeats, _synchronizer(torch_device)
    )
    return {"hazards": len(hazards), "height": HEIGHT, "width": WIDTH, "median_ms": median}


def run_planner_benchmark(device: str = "cpu", repeats: int = 30) -> dict[str, object]:
    torch_device = torch.device(device)
    synchronize = _synchronizer(torch_device)
    fusion = fusion_benchmark(device, repeats)
    risk = fuse_risk_map(benchmark_hazards(), HEIGHT, WIDTH, device=torch_device).cost
    intrinsics = Intrinsics.from_fov(WIDTH, HEIGHT, math.radians(70.0))
    extrinsics = extrinsics_from_mount(CameraMount(), 0.0, 0.0, 0.0)
    state = BikeState(x=0.0, y=0.0, yaw=0.0, v=10.0, steer=0.0)
    planner = Planner(device=torch_device)  # the service's default: the DWA alone
    with_corridor = Planner(device=torch_device, corridors=True)  # ARAS_CORRIDOR=true: the search, then tracking
    gridded = Planner(device=torch_device, footprint="grid")  # one read a waypoint, whatever the case's size
    exact = Planner(device=torch_device, footprint="exact")  # every body point sampled: the footprint before

    def request(grid: tuple[int, int]) -> PlanRequest:
        config = PlannerConfig(accel_samples=grid[0], steer_rate_samples=grid[1])
        return PlanRequest(state, 60.0, 0.0, intrinsics, extrinsics, risk, config=config)

    grids = [*CASES, GPU_CASE] if torch_device.type == "cuda" else list(CASES)
    cases = []
    for grid in grids:
        plan_request = request(grid)
        median = _median_ms(lambda plan_request=plan_request: planner.plan(plan_request), repeats, synchronize)
        corridor_ms = _median_ms(
            lambda plan_request=plan_request: with_corridor.plan(plan_request), repeats, synchronize
        )
        grid_ms = _median_ms(lambda plan_request=plan_request: gridded.plan(plan_request), repeats, synchronize)
        exact_ms = _median_ms(lambda plan_request=plan_request: exact.plan(plan_request), repeats, synchronize)
        rollouts = plan_request.config.rollouts
        steps = plan_request.config.steps
        cases.append(
            {
                "rollouts": rollouts,
                "steps": steps,
                "median_ms": median,
                "us_per_rollout": median * 1e3 / rollouts,
                "with_corridor_median_ms": corridor_ms,
                "corridor_ratio": corridor_ms / median,
                "grid_median_ms": grid_ms,
                "exact_footprint_median_ms": exact_ms,
                "speedup_vs_exact_footprint": exact_ms / median,
            }
        )

    reference_request = request(REFERENCE_GRID)
    reference_cpu = PlanRequest(state, 60.0, 0.0, intrinsics, extrinsics, risk.cpu(), config=reference_request.config)
    accel, steer_rate = planner.candidate_controls([reference_request])
    controls = list(zip(accel[0, :-1].tolist(), steer_rate[0, :-1].tolist()))
    v_max = held_speed(reference_cpu, sight_limit(reference_cpu, planner.bike))

    def reference_run() -> None:
        for a, rate in controls:
            reference_score(planner.bike, reference_cpu, a, rate, v_max)

    reference_ms = _median_ms(reference_run, max(3, repeats // 10), lambda: None)
    reference_us = reference_ms * 1e3 / len(controls)
    largest = cases[len(CASES) - 1]
    return {
        "cases": cases,
        "reference": {"rollouts": len(controls), "median_ms": reference_ms, "us_per_rollout": reference_us},
        "speedup_vs_reference": reference_us / largest["us_per_rollout"],
        "speedup_basis": f"per rollout, reference vs the {largest['rollouts']}-rollout case",
        "fusion": fusion,
        "device": str(torch_device) if torch_device.type == "cpu" else torch.cuda.get_device_name(torch_device),
        "threads": torch.get_num_threads(),
        "torch": torch.__version__,
    }
