"""The three endpoints end to end over real HTTP, against a service with two CPU workers."""

from __future__ import annotations

import asyncio
import base64
import json
import math
import re
import uuid

import cv2
import httpx
import numpy as np
import pytest

from service.app import create_app
from service.backends.classical import ClassicalSegmenter
from service.core.dynamics import BikeParams
from service.core.planner import PlannerConfig
from service.core.sight import resolved_range_m
from service.imaging import decode_png16, encode_depth_png
from service.server import serving_in_thread
from service.settings import Settings
from tests.service.conftest import API_KEY, POTHOLE, LiveServer, Sample, bearer


def _form(sample: Sample, **fields: str) -> dict:
    return {"files": {"image": ("frame.jpg", sample.jpeg, "image/jpeg")}, "data": {"speed": "10", **fields}}


def _metric(server: LiveServer, name: str, **labels: str) -> float:
    text = server.client.get("/metrics").text
    wanted = ",".join(f'{key}="{value}"' for key, value in sorted(labels.items()))
    for line in text.splitlines():
        match = re.match(rf"^{name}\{{(.*)\}} (\S+)$", line)
        if match and ",".join(sorted(match.group(1).split(","))) == wanted:
            return float(match.group(2))
    return 0.0


def test_health(live_server: LiveServer):
    assert live_server.client.get("/livez").json() == {"status": "ok"}
    ready = live_server.client.get("/readyz")
    assert ready.status_code == 200
    assert ready.json()["alive"] == 2 and ready.json()["cache"] == "memory"


def test_reason_twice_is_a_miss_then_a_hit(live_server: LiveServer, sample: Sample):
    first = live_server.client.post("/reason", **_form(sample, lean="0.05"))
    second = live_server.client.post("/reason", **_form(sample, lean="0.05"))
    assert first.status_code == second.status_code == 200
    assert (first.json()["cached"], second.json()["cached"]) == (False, True)
    assert first.json()["scene_key"] == second.json()["scene_key"]
    body = first.json()
    assert "heuristic" in body["model"] and not body["degraded"]
    assert [h["label"] for h in body["hazards"]] == ["pothole"]
    assert "not a VLM" in body["hazards"][0]["reasoning"]


def test_a_near_duplicate_frame_is_the_same_scene(live_server: LiveServer, sample: Sample):
    frame = cv2.imdecode(np.frombuffer(sample.jpeg, np.uint8), cv2.IMREAD_COLOR)
    recompressed = cv2.imencode(".jpg", frame, [cv2.IMWRITE_JPEG_QUALITY, 95])[1].tobytes()
    live_server.client.post("/reason", **_form(sample, speed="3"))
    again = live_server.client.post(
        "/reason", files={"image": ("f.jpg", recompressed, "image/jpeg")}, data={"speed": "3.5"}
    )
    assert again.json()["cached"] is True


def test_32_concurrent_identical_misses_make_one_backend_call(live_server: LiveServer, sample: Sample):
    scene_id = uuid.uuid4().hex
    before = _metric(live_server, "aras_batch_size_count", kind="reason")

    async def burst() -> list[httpx.Response]:
        async with httpx.AsyncClient(base_url=live_server.url, timeout=30.0, headers=bearer(API_KEY)) as client:
            return await asyncio.gather(
                *(client.post("/reason", **_form(sample, scene_id=scene_id)) for _ in range(32))
            )

    responses = asyncio.run(burst())
    assert all(r.status_code == 200 for r in responses)
    assert len({r.json()["scene_key"] for r in responses}) == 1
    assert _metric(live_server, "aras_batch_size_count", kind="reason") - before == 1


def test_riskmap_png_decodes_to_the_frame_and_marks_the_pothole(live_server: LiveServer, sample: Sample):
    response = live_server.client.post("/riskmap", **_form(sample))
    assert response.status_code == 200
    body = response.json()
    height, width = sample.scene.depth.shape
    assert (body["width"], body["height"]) == (width, height)
    cost = decode_png16(base64.b64decode(body["png"]), body["max_cost"])
    assert cost.shape == (height, width)
    (pothole,) = body["hazards"]
    assert pothole["label"] == "pothole" and pothole["depth_status"] == "no-depth" and pothole["depth_m"] is None
    inside = sample.scene.masks[0]
    assert cost[inside].mean() == pytest.approx(pothole["total"], rel=0.05)
    assert cost[~inside].max() <= cost[inside].max()
    assert body["reason"]["source"] == "reasoner" and body["segmenter"] == "classical-cv"
    assert body["road"] == {"source": "classical-cv", "seen": True, "off_road_ratio": 0.0, "off_road_cost": 1.0}

    raw = live_server.client.post("/riskmap", **_form(sample), headers={"Accept": "image/png"})
    assert raw.headers["content-type"] == "image/png" and raw.headers["x-riskmap-id"]
    assert decode_png16(raw.content, float(raw.headers["x-max-cost"])).shape == (height, width)

    view = live_server.client.get(f"/riskmap/{body['riskmap_id']}.png")
    assert view.status_code == 200 and view.headers["content-type"] == "image/png"
    assert cv2.imdecode(np.frombuffer(view.content, np.uint8), cv2.IMREAD_UNCHANGED).shape == (height, width, 3)


def test_riskmap_without_its_png_is_the_same_map_by_id(live_server: LiveServer, sample: Sample):
    with_png = live_server.client.post("/riskmap", **_form(sample)).json()
    without = live_server.client.post("/riskmap", **_form(sample, png="false")).json()
    assert without["png"] is None and with_png["png"]
    assert without["hazards"] == with_png["hazards"] and without["max_cost"] == with_png["max_cost"]
    assert live_server.client.get(f"/riskmap/{without['riskmap_id']}.png").status_code == 200  # stored all the same
    refused = live_server.client.post("/riskmap", **_form(sample, png="maybe"))
    assert refused.status_code == 422 and refused.json()["error"]["field"] == "png"


def test_riskmap_measures_the_depth_it_is_given(live_server: LiveServer, sample: Sample):
    form = _form(sample, **{key: repr(value) for key, value in sample.intrinsics.items()})
    form["files"]["depth"] = ("depth.png", encode_depth_png(sample.scene.depth), "image/png")
    body = live_server.client.post("/riskmap", **form).json()
    (pothole,) = body["hazards"]
    assert pothole["depth_status"] == "ok"
    assert pothole["depth_m"] == pytest.approx(POTHOLE.depth, abs=0.015)
    assert pothole["depth_score"] > 0.5


def test_given_hazards_skip_the_reasoner_and_no_vlm_drops_the_contextual_term(live_server: LiveServer, sample):
    hazards = json.dumps([{"label": "pothole", "risk": 1.0, "reasoning": "from an earlier /reason"}])
    full = live_server.client.post("/riskmap", **_form(sample, hazards=hazards)).json()
    ablated = live_server.client.post("/riskmap", **_form(sample, hazards=hazards, mode="no-vlm")).json()
    assert full["reason"]["source"] == "request" and full["hazards"][0]["vlm_score"] == 1.0
    assert full["hazards"][0]["total"] - ablated["hazards"][0]["total"] == pytest.approx(1.0)
    no_vlm = live_server.client.post("/riskmap", **_form(sample, mode="no-vlm")).json()
    assert no_vlm["reason"]["source"] == "none" and [h["label"] for h in no_vlm["hazards"]] == ["pothole"]


def _plan_body(sample: Sample, **extra: object) -> dict:
    return {
        "state": {"x": 0.0, "y": 0.0, "yaw": 0.0, "v": 8.0, "steer": 0.0},
        "goal": {"x": 60.0, "y": 0.0},
        "intrinsics": sample.intrinsics,
        "extrinsics": sample.extrinsics,
        **extra,
    }


def test_plan_with_a_riskmap_id_returns_controls_within_the_bikes_limits(live_server: LiveServer, sample: Sample):
    riskmap_id = live_server.client.post("/riskmap", **_form(sample)).json()["riskmap_id"]
    risk_aware = live_server.client.post("/plan", json=_plan_body(sample, riskmap_id=riskmap_id))
    plain = live_server.client.post("/plan", json=_plan_body(sample))
    assert risk_aware.status_code == plain.status_code == 200
    bike = BikeParams()
    for body in (risk_aware.json(), plain.json()):
        assert math.isfinite(body["a"]) and math.isfinite(body["delta_dot"])
        assert -bike.max_brake - 1e-4 <= body["a"] <= bike.max_accel + 1e-4
        assert abs(body["delta_dot"]) <= bike.max_steer_rate + 1e-4
        assert body["feasible"] and body["rollouts"] == 441 and len(body["trajectory"]) == 30
    # The map is the one planned against: its pothole, 12 m ahead on the path, turns the risk-aware plan off plain
    # DWA's straight line (how is the planner's business, tested in tests/core), and its range holds the speed.
    assert plain.json()["terms"]["risk"] == 0.0 and plain.json()["riskmap_id"] is None
    assert plain.json()["delta_dot"] == 0.0 and plain.json()["sight_limit"] is None
    assert risk_aware.json()["delta_dot"] != 0.0 and risk_aware.json()["riskmap_id"] == riskmap_id
    assert 0.0 < risk_aware.json()["sight_limit"]["speed"] < PlannerConfig().desired_speed
    # The range is the one the classical segmenter's scale gives, carried with the map from /riskmap to /plan.
    shape = sample.scene.depth.shape
    expected = resolved_range_m(
        sample.scene.intrinsics, sample.scene.extrinsics, (0.0, 0.0, 0.0), shape, ClassicalSegmenter().row_scale(shape)
    )
    assert risk_aware.json()["sight_limit"]["range_m"] == expected

    overridden = live_server.client.post(
        "/plan", json=_plan_body(sample, planner={"accel_samples": 5, "steer_rate_samples": 7, "weights": {"goal": 2}})
    )
    assert overridden.json()["rollouts"] == 35
    # A client that acts on (a, δ̇) only is spared the trajectory; the plan is the same.
    bare = live_server.client.post("/plan", json=_plan_body(sample, riskmap_id=riskmap_id, trajectory=False)).json()
    assert bare["trajectory"] == [] and (bare["a"], bare["delta_dot"]) == (
        risk_aware.json()["a"],
        risk_aware.json()["delta_dot"],
    )


def test_plan_follows_a_corridor_along_the_route_and_keeps_it_for_its_stream(live_server: LiveServer, sample: Sample):
    route = [{"x": float(x), "y": 0.0} for x in range(-2, 80, 4)]
    by_default = live_server.client.post("/riskmap", **_form(sample)).json()["riskmap_id"]
    assert (
        live_server.client.post("/plan", json=_plan_body(sample, riskmap_id=by_default, route=route)).json()["corridor"]
        is None
    )  # ARAS_CORRIDOR is off by default
    with (
        serving_in_thread(create_app(Settings(devices="cpu", corridor=True))) as url,
        httpx.Client(base_url=url, timeout=30.0) as client,
    ):
        riskmap_id = client.post("/riskmap", **_form(sample)).json()["riskmap_id"]
        stream = f"bike-{uuid.uuid4().hex[:8]}"
        streamed = _plan_body(sample, riskmap_id=riskmap_id, route=route, stream_id=stream)
        first = client.post("/plan", json=streamed).json()["corridor"]
        assert first["committed"] and first["reason"] == "none" and len(first["points"]) >= 40
        assert first["points"][0] == pytest.approx({"x": 0.0, "y": 0.0}, abs=1e-3)
        second = client.post("/plan", json=streamed).json()
        assert second["corridor"]["reason"] == "kept" and second["corridor"]["points"] == first["points"]
        # Without a stream nothing is kept; without the trajectory the corridor's points are left out too.
        once = client.post("/plan", json=_plan_body(sample, riskmap_id=riskmap_id, trajectory=False)).json()
        assert once["corridor"]["points"] == [] and not once["corridor"]["committed"]
        assert once["corridor"]["reason"] == "none"
        # Plain DWA has no corridor, route or not.
        assert client.post("/plan", json=_plan_body(sample, route=route)).json()["corridor"] is None


def test_request_ids_are_echoed_or_made(live_server: LiveServer):
    assert live_server.client.get("/livez", headers={"X-Request-ID": "bike-42"}).headers["x-request-id"] == "bike-42"
    assert re.fullmatch(r"[0-9a-f]{32}", live_server.client.get("/livez").headers["x-request-id"])


def test_metrics_cover_requests_queues_batches_backends_cache_and_restarts(live_server: LiveServer):
    text = live_server.client.get("/metrics").text
    for name in (
        "aras_requests_total",
        "aras_request_seconds_bucket",
        "aras_queue_depth",
        "aras_batch_size_bucket",
        "aras_inference_seconds_bucket",
        "aras_cache_total",
        "aras_worker_restarts",
        "aras_workers_alive",
    ):
        assert name in text, name
