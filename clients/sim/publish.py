"""``aras sim --publish``: every control step posted to the service's POST /dashboard/feed, for /dashboard/.

A post carries what the dashboard shows and nothing it would have to recompute: the camera the plan was given
(to draw the trajectory into the frame), the risk map's id (its heat view at GET /riskmap/{id}.png is the frame
and the overlay in one; plain DWA has no map, so its frame goes along as JPEG), the hazards' factors, the
reasoning, and the plan.
"""

from __future__ import annotations

import base64
from typing import Any

import httpx

from clients.sim.loop import StepView
from service.imaging import encode_jpeg

FEED_JPEG_QUALITY = 80


def _reason(riskmap: dict[str, Any]) -> dict[str, Any]:
    reason = riskmap["reason"]
    return {key: reason[key] for key in ("model", "cached", "degraded", "hazards")}


def feed_post(view: StepView) -> dict[str, object]:
    """The POST /dashboard/feed body for one step (dashboard_schemas.FeedPost)."""
    request, plan, riskmap = view.plan_request, view.plan, view.riskmap
    post: dict[str, object] = {
        "run": view.run,
        "step": view.step,
        "state": {key: value for key, value in request["state"].items() if key != "steer_rate"},  # type: ignore[union-attr]
        "intrinsics": request["intrinsics"],
        "extrinsics": request["extrinsics"],
        "plan": {
            "a": plan["a"],
            "delta_dot": plan["delta_dot"],
            "trajectory": [{"x": point["x"], "y": point["y"]} for point in plan["trajectory"]],
            "feasible": plan["feasible"],
            "message": plan["message"],
        },
    }
    if riskmap is None:
        post["frame_jpeg"] = base64.b64encode(encode_jpeg(view.frame.image, FEED_JPEG_QUALITY)).decode()
    else:
        post["riskmap_id"] = riskmap["riskmap_id"]
        post["hazards"] = [
            {key: hazard[key] for key in ("label", "total", "vlm_score", "area_score", "confidence_score", "depth_m")}
            for hazard in riskmap["hazards"]
        ]
        post["reason"] = _reason(riskmap)
        post["road"] = riskmap["road"]
    return post


class FeedPublisher:
    """A ``ClosedLoop`` step hook that posts each step; a refused post stops the run, as any failed request does."""

    def __init__(self, client: httpx.Client) -> None:
        self.client = client

    def __call__(self, view: StepView) -> None:
        self.client.post("/dashboard/feed", json=feed_post(view)).raise_for_status()
