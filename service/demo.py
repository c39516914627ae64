"""``aras demo``: the core engine end to end on a synthetic road, for the paper's three planning set-ups.

A ray-cast road with one 8 cm pothole in the lane: its depth is measured from the depth image with the RANSAC
road plane, fused into a risk map, and planned against as plain DWA, without the VLM term, and in full.
No reasoner runs here: the contextual risk is the scenario's own stated value, not a VLM's answer.
"""

from __future__ import annotations

import json

import torch

from service.core.fusion import FusionWeights, Hazard, fuse_risk_map
from service.core.planner import BikeState, Planner, PlanRequest
from service.core.road_plane import estimate_hazard_depths
from service.runtime import tune_allocator
from service.synthetic import Pothole, road_scene

SCENARIO_CONTEXTUAL_RISK = 0.8
POTHOLE = Pothole(x=22.0, y=0.0, semi_x=0.9, semi_y=0.6, depth=0.08)


def run_demo() -> dict[str, object]:
    tune_allocator()
    scene = road_scene([POTHOLE], noise_m=0.003)
    (estimate,) = estimate_hazard_depths(scene.depth, scene.masks, scene.intrinsics)
    hazard = Hazard("pothole", scene.masks[0], SCENARIO_CONTEXTUAL_RISK, confidence=0.9, depth_m=estimate.depth_m)
    height, width = scene.depth.shape
    maps = {
        "dwa": None,
        "no-vlm": fuse_risk_map([hazard], height, width, FusionWeights().without_vlm()),
        "full": fuse_risk_map([hazard], height, width),
    }
    planner = Planner()
    state = BikeState(x=0.0, y=0.0, yaw=0.0, v=10.0, steer=0.0)
    setups = {}
    for name, risk_map in maps.items():
        request = PlanRequest(
            state, 60.0, 0.0, scene.intrinsics, scene.extrinsics, None if risk_map is None else risk_map.cost
        )
        result = planner.plan(request)
        end = result.trajectory[-1]
        setups[name] = {
            "a": round(result.accel, 3),
            "delta_dot": round(result.steer_rate, 4),
            "risk_along_path": round(result.terms["risk"], 4),
            "closest_to_pothole_m": round(_closest(result.trajectory), 3),
            "end": {"x": round(end.x, 2), "y": round(end.y, 2)},
            "feasible_rollouts": result.feasible_rollouts,
            "max_cost": None if risk_map is None else round(float(risk_map.cost.max()), 3),
        }
    return {
        "scene": {"pothole": POTHOLE.__dict__, "frame": [width, height]},
        "measured_depth_m": estimate.depth_m,
        "depth_status": estimate.status,
        "contextual_risk": {"value": SCENARIO_CONTEXTUAL_RISK, "source": "scenario (no reasoner in this demo)"},
        "plans": setups,
        "torch": torch.__version__,
    }


def _closest(trajectory: list) -> float:
    """Closest approach of the body's centre line to the pothole's centre, metres."""
    return min(((p.x - POTHOLE.x) ** 2 + (p.y - POTHOLE.y) ** 2) ** 0.5 for p in trajectory)


def main() -> int:
    print(json.dumps(run_demo(), indent=2))
    return 0
