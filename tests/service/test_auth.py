"""API keys and the feed's publish key, over real HTTP: every operation the OpenAPI document lists is either open
by name (health) or refuses a request without a known key, so a new route cannot slip through unprotected."""

from __future__ import annotations

import http.client
import json
import logging
import re
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from urllib.parse import urlsplit

import httpx
import numpy as np
import pytest
from fastapi.testclient import TestClient
from starlette.websockets import WebSocketDisconnect

from service.api.keys import KeyConfigError
from service.app import create_app
from service.logs import JsonFormatter
from service.server import exposure_warning, serving_in_thread
from service.settings import Settings
from tests.service.conftest import API_KEY, FEED_KEY, LiveServer, bearer

SPEC = json.loads((Path(__file__).parents[2] / "openapi" / "openapi.json").read_text())
OPEN = {("get", "/livez"), ("get", "/readyz")}
OPERATIONS = sorted((method, path) for path, operations in SPEC["paths"].items() for method in operations)
PROTECTED = [operation for operation in OPERATIONS if operation not in OPEN]
WRONG = "wrong-key-" + uuid.uuid4().hex
PLAN = {
    "state": {"x": 0.0, "y": 0.0, "yaw": 0.0, "v": 5.0, "steer": 0.0},
    "goal": {"x": 30.0, "y": 0.0},
    "intrinsics": {"fx": 400.0, "fy": 400.0, "cx": 320.0, "cy": 180.0},
    "extrinsics": [[0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.0, 1.2], [1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]],
}
FEED_POST = {
    "run": "auth",
    "step": 1,
    "state": {"x": 0.0, "y": 0.0, "yaw": 0.0, "v": 5.0, "steer": 0.0, "lean": 0.0},
    "intrinsics": PLAN["intrinsics"],
    "extrinsics": np.eye(4).tolist(),
    "riskmap_id": "abc",
    "plan": {"a": 0.0, "delta_dot": 0.0, "trajectory": [{"x": 1.0, "y": 0.0}], "feasible": True},
}


def _url(path: str) -> str:
    return re.sub(r"\{[^}]+\}", "x", path)  # any value: the key is checked before the route is looked at


def _assert_refused(response: httpx.Response, status: int = 401) -> None:
    assert response.status_code == status, response.text
    error = response.json()["error"]
    assert set(error) == {"code", "message", "field"} and error["field"] == "authorization"
    if status == 401:
        assert response.headers["www-authenticate"].startswith("Bearer")
    assert API_KEY not in response.text and FEED_KEY not in response.text and WRONG not in response.text


def test_the_document_declares_a_scheme_on_every_operation_but_health():
    declared = {(method, path) for method, path in OPERATIONS if SPEC["paths"][path][method].get("security")}
    assert declared == set(PROTECTED)
    assert set(SPEC["components"]["securitySchemes"]) == {"apiKey", "feedKey"}
    for method, path in PROTECTED:
        assert SPEC["paths"][path][method]["responses"]["401"]["content"]["application/json"]


@pytest.mark.parametrize(("method", "path"), PROTECTED)
def test_every_protected_operation_refuses_no_key_and_a_wrong_key(live_server: LiveServer, method: str, path: str):
    with httpx.Client(base_url=live_server.url, timeout=30.0) as anonymous:
        _assert_refused(anonymous.request(method, _url(path)))
        _assert_refused(anonymous.request(method, _url(path), headers=bearer(WRONG)))


@pytest.mark.parametrize("path", ["/livez", "/readyz", "/dashboard/", "/dashboard/app.js"])
def test_health_and_the_dashboards_page_stay_open(live_server: LiveServer, path: str):
    assert httpx.get(live_server.url + path).status_code == 200


@pytest.mark.parametrize(
    ("method", "path", "body"),
    [
        ("get", "/metrics", None),
        ("get", "/openapi.json", None),
        ("get", "/dashboard/camera?width=64&height=36", None),
        ("get", "/dashboard/feed/latest", None),
        ("post", "/plan", PLAN),
    ],
)
def test_the_right_key_is_served(live_server: LiveServer, method: str, path: str, body: object):
    assert live_server.client.request(method, path, json=body).status_code == 200


@pytest.mark.parametrize(
    "authorization",
    [
        b"",
        b"Bearer",
        b"Basic dXNlcjpwYXNz",
        b"bearer" + API_KEY.encode(),
        b"Bearer \xff\xfe",
        API_KEY.encode(),
    ],
    ids=["empty", "no-key", "basic", "no-space", "not-text", "no-scheme"],
)
def test_a_malformed_authorization_header_is_a_401(live_server: LiveServer, authorization: bytes):
    with httpx.Client(base_url=live_server.url, timeout=30.0) as anonymous:
        _assert_refused(anonymous.get("/metrics", headers={"Authorization": authorization}))


def test_the_scheme_is_case_insensitive(live_server: LiveServer):
    response = httpx.get(live_server.url + "/metrics", headers={"Authorization": f"bearer {API_KEY}"})
    assert response.status_code == 200


def test_a_caller_without_a_key_is_refused_before_its_body_is_read(live_server: LiveServer):
    # 64 MiB announced and one byte sent: the 401 comes without waiting for the rest (or a 413 for its size).
    parts = urlsplit(live_server.url)
    connection = http.client.HTTPConnection(parts.hostname, parts.port, timeout=30.0)
    try:
        connection.putrequest("POST", "/plan")
        connection.putheader("Content-Type", "application/json")
        connection.putheader("Content-Length", str(64 * 1024 * 1024))
        connection.endheaders(b"{")
        response = connection.getresponse()
        assert response.status == 401 and json.loads(response.read())["error"]["field"] == "authorization"
    finally:
        connection.close()
    _assert_refused(httpx.post(live_server.url + "/plan", content=b"not json", headers={"content-type": "text/plain"}))


def test_an_unknown_path_without_a_key_is_a_401_not_a_404(live_server: LiveServer):
    _assert_refused(httpx.get(live_server.url + "/no-such-route"))
    assert live_server.client.get("/no-such-route").status_code == 404


def test_a_websocket_without_a_key_is_closed():
    # In process: uvicorn here has no websocket library to upgrade a real connection with.
    app = create_app(Settings(devices="cpu", api_keys=API_KEY))
    with TestClient(app) as client, pytest.raises(WebSocketDisconnect) as closed, client.websocket_connect("/x"):
        pass
    assert closed.value.code == 1008


def test_the_feed_takes_the_publish_key_and_refuses_an_api_key(live_server: LiveServer):
    with httpx.Client(base_url=live_server.url, timeout=30.0) as client:
        _assert_refused(client.post("/dashboard/feed", json=FEED_POST))
        _assert_refused(client.post("/dashboard/feed", json=FEED_POST, headers=bearer(API_KEY)), 403)
        published = client.post("/dashboard/feed", json=FEED_POST, headers=bearer(FEED_KEY))
        assert published.status_code == 200
        _assert_refused(client.get("/dashboard/feed/latest", headers=bearer(FEED_KEY)))  # a feed key reads nothing
        latest = client.get("/dashboard/feed/latest", headers=bearer(API_KEY)).json()
        assert latest["entry"]["seq"] == published.json()["seq"]


@contextmanager
def _serving(**settings: object) -> Iterator[httpx.Client]:
    app = create_app(Settings(devices="cpu", **settings))  # type: ignore[arg-type]
    with serving_in_thread(app) as url, httpx.Client(base_url=url, timeout=30.0) as client:
        yield client


def test_keys_from_a_file_one_a_line(tmp_path: Path):
    keys = tmp_path / "api-keys"
    keys.write_text(f"first-{WRONG}\n\n  {API_KEY}  \n")
    with _serving(api_keys=f"@{keys}") as client:
        assert client.get("/metrics", headers=bearer(API_KEY)).status_code == 200
        assert client.get("/metrics", headers=bearer(f"first-{WRONG}")).status_code == 200
        _assert_refused(client.get("/metrics", headers=bearer(WRONG)))


@pytest.mark.parametrize("content", [None, "", "\n  \n"], ids=["missing", "empty", "blank"])
def test_a_key_file_without_keys_stops_the_service(tmp_path: Path, content: str | None):
    keys = tmp_path / "api-keys"
    if content is not None:
        keys.write_text(content)
    with pytest.raises(KeyConfigError, match=f"ARAS_API_KEYS.*{re.escape(str(keys))}"):
        create_app(Settings(devices="cpu", api_keys=f"@{keys}"))


def test_public_metrics_need_no_key_and_are_declared_so():
    with _serving(api_keys=API_KEY, metrics_public=True) as client:
        assert client.get("/metrics").status_code == 200
        _assert_refused(client.get("/dashboard/feed/latest"))
        document = client.get("/openapi.json", headers=bearer(API_KEY)).json()
        assert "security" not in document["paths"]["/metrics"]["get"]


def test_without_keys_the_service_is_open_for_development():
    with _serving() as client:
        assert client.get("/metrics").status_code == 200
        assert client.post("/plan", json=PLAN).status_code == 200
        assert client.post("/dashboard/feed", json=FEED_POST).status_code == 200


def test_api_keys_without_feed_keys_let_nobody_publish():
    with _serving(api_keys=API_KEY) as client:
        _assert_refused(client.post("/dashboard/feed", json=FEED_POST, headers=bearer(API_KEY)), 403)


def test_feed_keys_alone_guard_the_feed_only():
    with _serving(feed_keys=FEED_KEY) as client:
        assert client.post("/plan", json=PLAN).status_code == 200
        _assert_refused(client.post("/dashboard/feed", json=FEED_POST))
        assert client.post("/dashboard/feed", json=FEED_POST, headers=bearer(FEED_KEY)).status_code == 200


def test_serve_warns_when_open_beyond_loopback():
    for loopback in ("127.0.0.1", "::1", "localhost"):
        assert exposure_warning(Settings(host=loopback)) is None
    for exposed in ("0.0.0.0", "10.1.2.3", "aras.example.com"):
        assert "ARAS_API_KEYS" in (exposure_warning(Settings(host=exposed)) or "")
        assert exposure_warning(Settings(host=exposed, api_keys=API_KEY)) is None


def test_no_key_appears_in_the_logs(live_server: LiveServer, caplog: pytest.LogCaptureFixture):
    with caplog.at_level(logging.DEBUG):
        live_server.client.get("/metrics")
        live_server.client.post("/plan", json=PLAN)
        live_server.client.post("/dashboard/feed", json=FEED_POST, headers=bearer(FEED_KEY))
        httpx.get(live_server.url + "/metrics", headers=bearer(WRONG))
    assert len(caplog.records) >= 4, "the access log was not captured"
    logged = "\n".join(JsonFormatter().format(record) for record in caplog.records)
    for key in (API_KEY, FEED_KEY, WRONG):
        assert key not in logged and key not in caplog.text
