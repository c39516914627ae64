"""The dashboard's endpoints over HTTP, without a browser: the default camera, the feed's bounds and refusals,
the page's files, and CORS when ARAS_CORS_ORIGINS is set."""

from __future__ import annotations

import math
import re

import httpx
import numpy as np
import pytest
from fastapi.testclient import TestClient

from service.app import create_app
from service.core.camera import CameraMount, Intrinsics, extrinsics_from_mount
from service.settings import Settings
from tests.service.conftest import FEED_KEY, bearer

PUBLISH = bearer(FEED_KEY)


def _post(**changes: object) -> dict[str, object]:
    post: dict[str, object] = {
        "run": "test",
        "step": 3,
        "state": {"x": 1.0, "y": 0.0, "yaw": 0.0, "v": 8.0, "steer": 0.0, "lean": 0.0},
        "intrinsics": {"fx": 457.0, "fy": 457.0, "cx": 319.5, "cy": 179.5},
        "extrinsics": np.eye(4).tolist(),
        "riskmap_id": "abc",
        "plan": {"a": -0.5, "delta_dot": 0.1, "trajectory": [{"x": 2.0, "y": 0.1}], "feasible": True},
    }
    return post | changes


def test_the_default_camera_is_70_degrees_on_the_default_mount(api: httpx.Client):
    camera = api.get("/dashboard/camera", params={"width": 640, "height": 360, "lean": 0.1}).json()
    expected = Intrinsics.from_fov(640, 360, math.radians(70.0))
    assert camera["intrinsics"] == pytest.approx({"fx": expected.fx, "fy": expected.fy, "cx": 319.5, "cy": 179.5})
    assert np.allclose(camera["extrinsics"], extrinsics_from_mount(CameraMount(), 0.0, 0.0, 0.0, 0.1).matrix)


@pytest.mark.parametrize(
    "params", [{"width": 0, "height": 360}, {"width": 640}, {"width": 64, "height": 64, "lean": 2}]
)
def test_the_default_camera_refuses_bad_sizes(api: httpx.Client, params: dict[str, object]):
    response = api.get("/dashboard/camera", params=params)
    assert response.status_code == 422 and response.json()["error"]["field"]


def test_the_feed_keeps_the_latest_post_only(api: httpx.Client):
    first = api.post("/dashboard/feed", json=_post(step=1), headers=PUBLISH).json()["seq"]
    second = api.post("/dashboard/feed", json=_post(step=2), headers=PUBLISH).json()["seq"]
    latest = api.get("/dashboard/feed/latest").json()
    assert second == first + 1 and latest["published"] >= second
    assert latest["entry"]["seq"] == second and latest["entry"]["step"] == 2


@pytest.mark.parametrize(
    ("changes", "field"),
    [
        ({"step": -1}, "step"),
        ({"step": False}, "step"),
        ({"plan": {"a": "1", "delta_dot": 0.0, "trajectory": [], "feasible": True}}, "plan.a"),
        ({"plan": {"a": 0.0, "delta_dot": 0.0, "trajectory": [{"x": 0.0, "y": 0.0}] * 513, "feasible": True}}, None),
        ({"frame_jpeg": "not base64!"}, "frame_jpeg"),
        ({"frames": []}, "frames"),
        (
            {"road": {"source": "classical-cv", "seen": True, "off_road_ratio": 1.5, "off_road_cost": 1.0}},
            "road.off_road_ratio",
        ),
    ],
)
def test_the_feed_refuses_bad_posts(api: httpx.Client, changes: dict[str, object], field: str | None):
    response = api.post("/dashboard/feed", json=_post(**changes), headers=PUBLISH)
    assert response.status_code == 422
    assert field is None or response.json()["error"]["field"] == field


def test_the_feed_wants_json(api: httpx.Client):
    headers = PUBLISH | {"content-type": "text/plain"}
    assert api.post("/dashboard/feed", content=b"step=1", headers=headers).status_code == 415


def test_the_page_and_its_files_are_served(api: httpx.Client):
    assert api.get("/dashboard").headers["location"] == "dashboard/"
    for path, kind in (
        ("/dashboard/", "text/html"),
        ("/dashboard/app.js", "text/javascript"),
        ("/dashboard/style.css", "text/css"),
    ):
        response = api.get(path)
        assert response.status_code == 200 and response.headers["content-type"].startswith(kind)
    assert not re.search(r'(src|href)="(https?:)?//', api.get("/dashboard/").text)  # no CDN: nothing from elsewhere


def test_cors_headers_only_for_the_configured_origins():
    settings = Settings(devices="cpu", cors_origins="http://dash.example, http://other.example")
    with TestClient(create_app(settings)) as client:
        allowed = client.get("/livez", headers={"Origin": "http://dash.example"})
        assert allowed.headers["access-control-allow-origin"] == "http://dash.example"
        preflight = client.options(
            "/plan", headers={"Origin": "http://other.example", "Access-Control-Request-Method": "POST"}
        )
        assert preflight.status_code == 200
        assert (
            "access-control-allow-origin" not in client.get("/livez", headers={"Origin": "http://evil.example"}).headers
        )
    with TestClient(create_app(Settings(devices="cpu"))) as client:
        assert (
            "access-control-allow-origin" not in client.get("/livez", headers={"Origin": "http://dash.example"}).headers
        )
