"""``aras tour``: start the service, exercise /reason, /riskmap and /plan on a sample frame, print what came back.

The frame is a ray-cast road with one 8 cm pothole 11 m ahead in the lane, sent with its metric depth, while the
bike rides at 18 km/h. It is drawn by ``service.synthetic`` for the classical cues, so the tour's service runs the
classical segmenter (classical-cv) under the embedded rules (heuristic-cv), neither of them a VLM: the default
learned segmenter, trained on the simulator's frames only, reads this plainer drawing as gravel and a sign. The
three planning set-ups of the paper are compared: the full risk map, the map without the contextual term (mode
no-vlm), and plain DWA (no map). The colour heat view is written next to the output.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import httpx

from service.app import create_app
from service.core.dynamics import BikeParams
from service.imaging import encode_depth_png, encode_jpeg
from service.server import serving_in_thread
from service.settings import Settings
from service.synthetic import Pothole, road_frame, road_scene

POTHOLE = Pothole(x=11.0, y=0.0, semi_x=0.8, semi_y=0.6, depth=0.08)
SPEED = 5.0
OUTPUT = Path("demo-output")


def _touches(trajectory: list[dict[str, float]]) -> bool:
    """Whether the body (half the bike's width either side of the path) overlaps the pothole's ellipse."""
    half = BikeParams().width / 2
    return any(
        ((p["x"] - POTHOLE.x) / (POTHOLE.semi_x + half)) ** 2 + ((p["y"] - POTHOLE.y) / (POTHOLE.semi_y + half)) ** 2
        <= 1.0
        for p in trajectory
    )


def _plan_summary(answer: dict[str, Any]) -> dict[str, Any]:
    closest = min(math.hypot(p["x"] - POTHOLE.x, p["y"] - POTHOLE.y) for p in answer["trajectory"])
    return {
        "a": round(answer["a"], 3),
        "delta_dot": round(answer["delta_dot"], 4),
        "risk_term": round(answer["terms"]["risk"], 4),
        "closest_to_pothole_centre_m": round(closest, 2),
        "body_touches_pothole": _touches(answer["trajectory"]),
        "feasible_rollouts": answer["feasible_rollouts"],
        "latency_ms": round(answer["latency_ms"], 2),
    }


def run_demo(api_key: str) -> dict[str, Any]:
    """The tour against a service of its own that takes ``api_key``."""
    scene = road_scene([POTHOLE], noise_m=0.003)
    jpeg = encode_jpeg(road_frame(scene))
    intrinsics = {
        "fx": scene.intrinsics.fx,
        "fy": scene.intrinsics.fy,
        "cx": scene.intrinsics.cx,
        "cy": scene.intrinsics.cy,
    }
    form = {"speed": str(SPEED), "lean": "0", **{key: repr(value) for key, value in intrinsics.items()}}

    def files() -> dict[str, tuple[str, bytes, str]]:
        return {
            "image": ("frame.jpg", jpeg, "image/jpeg"),
            "depth": ("depth.png", encode_depth_png(scene.depth), "image/png"),
        }

    headers = {"Authorization": f"Bearer {api_key}"}
    with (
        serving_in_thread(create_app(Settings(api_keys=api_key, segmenter="classical"))) as url,
        httpx.Client(base_url=url, timeout=60.0, headers=headers) as client,
    ):
        reason_form = {"speed": form["speed"], "lean": form["lean"]}
        first = client.post("/reason", files={"image": files()["image"]}, data=reason_form).json()
        second = client.post("/reason", files={"image": files()["image"]}, data=reason_form).json()
        full = client.post("/riskmap", files=files(), data=form).json()
        ablated = client.post("/riskmap", files=files(), data={**form, "mode": "no-vlm"}).json()
        OUTPUT.mkdir(exist_ok=True)
        view = OUTPUT / "riskmap.png"
        view.write_bytes(client.get(f"/riskmap/{full['riskmap_id']}.png").content)
        plan_body = {
            "state": {"x": 0.0, "y": 0.0, "yaw": 0.0, "v": SPEED, "steer": 0.0},
            "goal": {"x": 60.0, "y": 0.0},
            "intrinsics": intrinsics,
            "extrinsics": scene.extrinsics.matrix.tolist(),
            "planner": {"desired_speed": 6.0},
        }
        plans = {
            "full": client.post("/plan", json={**plan_body, "riskmap_id": full["riskmap_id"]}).json(),
            "no-vlm": client.post("/plan", json={**plan_body, "riskmap_id": ablated["riskmap_id"]}).json(),
            "dwa": client.post("/plan", json=plan_body).json(),
        }
        ready = client.get("/readyz").json()
    return {
        "service": {"url": url, "workers": ready["alive"], "reasoner": first["model"]},
        "scene": {"pothole": POTHOLE.__dict__, "speed_mps": SPEED},
        "reason": {
            "hazards": first["hazards"],
            "cached_first_then_second": [first["cached"], second["cached"]],
            "latency_ms": [round(first["latency_ms"], 2), round(second["latency_ms"], 2)],
        },
        "riskmap": {
            "riskmap_id": full["riskmap_id"],
            "size": [full["width"], full["height"]],
            "hazards": [
                {
                    key: h[key]
                    for key in (
                        "label",
                        "vlm_score",
                        "area_score",
                        "confidence_score",
                        "depth_m",
                        "depth_status",
                        "total",
                        "bbox",
                    )
                }
                for h in full["hazards"]
            ],
            "no_vlm_totals": [h["total"] for h in ablated["hazards"]],
            "heat_view": str(view),
            "latency_ms": round(full["latency_ms"], 2),
        },
        "plans": {name: _plan_summary(answer) for name, answer in plans.items()},
    }


def main(api_key: str) -> int:
    print(json.dumps(run_demo(api_key), indent=2))
    return 0
