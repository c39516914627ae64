"""A catalogue of malformed requests: each gets its 4xx with the one error body, and the service stays up."""

from __future__ import annotations

import json
import struct
import zlib

import cv2
import numpy as np
import pytest

from service.api.errors import ErrorBody
from service.imaging import encode_depth_png
from tests.service.conftest import LiveServer, Sample


def _png_header(width: int, height: int) -> bytes:
    """A PNG that claims a size in its header, with no pixel data worth decoding (a decompression bomb's shape)."""
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    chunk = b"IHDR" + ihdr
    return b"\x89PNG\r\n\x1a\n" + struct.pack(">I", len(ihdr)) + chunk + struct.pack(">I", zlib.crc32(chunk))


def _plan(sample: Sample, **changes: object) -> dict:
    body = {
        "state": {"x": 0.0, "y": 0.0, "yaw": 0.0, "v": 8.0, "steer": 0.0},
        "goal": {"x": 60.0, "y": 0.0},
        "intrinsics": sample.intrinsics,
        "extrinsics": sample.extrinsics,
    }
    for path, value in changes.items():
        target = body
        *parents, leaf = path.split("__")
        for key in parents:
            target = target[key]
        target[leaf] = value
    return body


def _image(data: bytes, **fields: str) -> dict:
    return {"files": {"image": ("frame.jpg", data, "image/jpeg")}, "data": {"speed": "10", **fields}}


def _cases(sample: Sample) -> list[tuple[str, str, str, dict, int, str | None]]:
    jpeg = sample.jpeg
    singular = [[0.0] * 4 for _ in range(4)]
    depth_small = encode_depth_png(np.ones((10, 10), np.float32))
    k = {key: repr(value) for key, value in sample.intrinsics.items()}
    frame = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
    big_jpeg = cv2.imencode(".png", np.tile(frame, (4, 4, 1)))[1].tobytes()  # > 2 MiB body limit
    return [
        ("not an image", "POST", "/reason", _image(b"hello, this is text"), 400, "image"),
        ("truncated jpeg", "POST", "/reason", _image(jpeg[: len(jpeg) // 2]), 400, "image"),
        ("zero-size png", "POST", "/reason", _image(_png_header(0, 10)), 400, "image"),
        ("decompression bomb", "POST", "/reason", _image(_png_header(50_000, 50_000)), 413, "image"),
        ("gif", "POST", "/reason", _image(b"GIF89a" + b"\x00" * 64), 415, "image"),
        ("body too large", "POST", "/riskmap", _image(big_jpeg), 413, None),
        ("json to a form endpoint", "POST", "/reason", {"json": {"speed": 1}}, 415, "content-type"),
        ("form to /plan", "POST", "/plan", {"data": {"state": "x"}}, 415, "content-type"),
        ("missing image", "POST", "/reason", {"data": {"speed": "1"}, "files": {"other": ("a", b"a")}}, 422, None),
        ("nan speed", "POST", "/reason", _image(jpeg, speed="nan"), 422, "speed"),
        ("infinite lean", "POST", "/reason", _image(jpeg, lean="inf"), 422, "lean"),
        ("boolean speed", "POST", "/reason", _image(jpeg, speed="false"), 422, "speed"),
        ("negative speed", "POST", "/reason", _image(jpeg, speed="-1"), 422, "speed"),
        ("unknown form field", "POST", "/reason", _image(jpeg, sped="3"), 422, "sped"),
        ("unknown mode", "POST", "/riskmap", _image(jpeg, mode="fast"), 422, "mode"),
        ("half the intrinsics", "POST", "/riskmap", _image(jpeg, fx="400"), 422, "fy"),
        ("zero focal length", "POST", "/riskmap", _image(jpeg, fx="0", fy="1", cx="1", cy="1"), 422, "fx"),
        ("hazards not json", "POST", "/riskmap", _image(jpeg, hazards="[{"), 422, "hazards"),
        (
            "hazard risk above 1",
            "POST",
            "/riskmap",
            _image(jpeg, hazards='[{"label": "pothole", "risk": 2}]'),
            422,
            "hazards",
        ),
        (
            "depth without intrinsics",
            "POST",
            "/riskmap",
            {**_image(jpeg), "files": {"image": ("f.jpg", jpeg), "depth": ("d.png", depth_small)}},
            422,
            "fx",
        ),
        (
            "depth of the wrong size",
            "POST",
            "/riskmap",
            {"files": {"image": ("f.jpg", jpeg), "depth": ("d.png", depth_small)}, "data": {"speed": "1", **k}},
            400,
            "depth",
        ),
        (
            "8-bit depth",
            "POST",
            "/riskmap",
            {
                "files": {
                    "image": ("f.jpg", jpeg),
                    "depth": ("d.png", cv2.imencode(".png", frame[..., 0])[1].tobytes()),
                },
                "data": {"speed": "1", **k},
            },
            400,
            "depth",
        ),
        (
            "plan: not json",
            "POST",
            "/plan",
            {"content": b"{", "headers": {"content-type": "application/json"}},
            422,
            None,
        ),
        (
            "plan: NaN",
            "POST",
            "/plan",
            {"content": b'{"state": NaN}', "headers": {"content-type": "application/json"}},
            422,
            None,
        ),
        ("plan: false for a number", "POST", "/plan", {"json": _plan(sample, state__v=False)}, 422, "state.v"),
        ("plan: string for a number", "POST", "/plan", {"json": _plan(sample, state__x="1")}, 422, "state.x"),
        ("plan: unknown field", "POST", "/plan", {"json": _plan(sample, goall={"x": 1})}, 422, "goall"),
        ("plan: unknown state field", "POST", "/plan", {"json": _plan(sample, state__speed=3)}, 422, "state.speed"),
        ("plan: lean past 90 degrees", "POST", "/plan", {"json": _plan(sample, state__lean=2.0)}, 422, "state.lean"),
        (
            "plan: singular intrinsics",
            "POST",
            "/plan",
            {"json": _plan(sample, intrinsics__fx=0.0)},
            422,
            "intrinsics.fx",
        ),
        (
            "plan: non-rigid extrinsics",
            "POST",
            "/plan",
            {"json": _plan(sample, extrinsics=singular)},
            422,
            "extrinsics",
        ),
        ("plan: 3x4 extrinsics", "POST", "/plan", {"json": _plan(sample, extrinsics=singular[:3])}, 422, "extrinsics"),
        (
            "plan: huge goal",
            "POST",
            "/plan",
            {"content": b'{"goal": {"x": 1e999, "y": 0}}', "headers": {"content-type": "application/json"}},
            422,
            None,
        ),
        (
            "plan: override out of bounds",
            "POST",
            "/plan",
            {"json": _plan(sample, planner={"accel_samples": 1000})},
            422,
            "planner.accel_samples",
        ),
        (
            "plan: even lateral samples",
            "POST",
            "/plan",
            {"json": _plan(sample, planner={"lateral_samples": 2})},
            422,
            "planner.lateral_samples",
        ),
        (
            "plan: negative weight",
            "POST",
            "/plan",
            {"json": _plan(sample, planner={"weights": {"risk": -1}})},
            422,
            "planner.weights.risk",
        ),
        ("plan: unknown riskmap", "POST", "/plan", {"json": _plan(sample, riskmap_id="f" * 32)}, 404, "riskmap_id"),
        (
            "plan: too many obstacles",
            "POST",
            "/plan",
            {"json": _plan(sample, obstacles=[{"x": 1, "y": 1, "radius": 1}] * 65)},
            422,
            "obstacles",
        ),
        (
            "plan: a route of one point",
            "POST",
            "/plan",
            {"json": _plan(sample, route=[{"x": 0, "y": 0}])},
            422,
            "route",
        ),
        (
            "plan: too long a route",
            "POST",
            "/plan",
            {"json": _plan(sample, route=[{"x": 0, "y": 0}] * 513)},
            422,
            "route",
        ),
        (
            "plan: a non-finite route point",
            "POST",
            "/plan",
            {
                "content": json.dumps(_plan(sample, route=[{"x": 0, "y": 0}, {"x": float("inf"), "y": 0}])).encode(),
                "headers": {"content-type": "application/json"},
            },
            422,
            "route.1.x",
        ),
        (
            "plan: a route point without y",
            "POST",
            "/plan",
            {"json": _plan(sample, route=[{"x": 0}] * 2)},
            422,
            "route.0.y",
        ),
        ("plan: a bad stream id", "POST", "/plan", {"json": _plan(sample, stream_id="bike 1")}, 422, "stream_id"),
        ("unknown route", "GET", "/nowhere", {}, 404, None),
        ("wrong method", "GET", "/plan", {}, 405, None),
        ("unknown riskmap view", "GET", "/riskmap/" + "a" * 32 + ".png", {}, 404, "riskmap_id"),
    ]


def test_malformed_requests_get_a_4xx_with_the_error_body(live_server: LiveServer, sample: Sample):
    failures = []
    for name, method, path, kwargs, status, field in _cases(sample):
        response = live_server.client.request(method, path, **kwargs)
        if response.status_code != status:
            failures.append(f"{name}: {response.status_code} {response.text[:200]}")
            continue
        error = ErrorBody.model_validate(response.json()).error
        if field is not None and error.field != field:
            failures.append(f"{name}: field {error.field!r}, expected {field!r} ({error.message})")
        if not error.message:
            failures.append(f"{name}: empty message")
    assert not failures, "\n".join(failures)
    assert live_server.client.get("/livez").status_code == 200
    assert live_server.client.get("/readyz").status_code == 200


@pytest.mark.parametrize("chunks", [1, 40])
def test_a_streamed_body_past_the_limit_is_cut_off_with_413(live_server: LiveServer, chunks: int):
    def body():
        for _ in range(chunks):
            yield b"x" * (3 * 1024 * 1024 // chunks)

    response = live_server.client.post("/plan", content=body(), headers={"content-type": "application/json"})
    assert response.status_code == 413
    assert ErrorBody.model_validate(response.json()).error.code == "body_too_large"
