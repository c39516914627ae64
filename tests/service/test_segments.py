"""/riskmap's bring-your-own segmentation: a label PNG whose ids the hazards JSON names, over real HTTP."""

from __future__ import annotations

import base64
import json

import cv2
import numpy as np

from service.imaging import decode_png16
from tests.service.conftest import LiveServer, Sample


def _size(sample: Sample) -> tuple[int, int]:
    return cv2.imdecode(np.frombuffer(sample.png, np.uint8), cv2.IMREAD_COLOR).shape[:2]


def _labels(sample: Sample, boxes: dict[int, tuple[int, int, int, int]], dtype: type = np.uint16) -> bytes:
    height, width = _size(sample)
    labels = np.zeros((height, width), dtype)
    for label, (u0, v0, u1, v1) in boxes.items():
        labels[v0:v1, u0:u1] = label
    return cv2.imencode(".png", labels)[1].tobytes()


def _post(server: LiveServer, sample: Sample, segments: bytes | None, hazards: object, **files: tuple) -> object:
    uploads = {"image": ("frame.jpg", sample.jpeg, "image/jpeg"), **files}
    if segments is not None:
        uploads["segments"] = ("segments.png", segments, "image/png")
    data = {"speed": "8", "mode": "full"}
    if hazards is not None:
        data["hazards"] = json.dumps(hazards)
    return server.client.post("/riskmap", files=uploads, data=data)


def test_the_client_masks_are_fused_as_given(live_server: LiveServer, sample: Sample):
    boxes = {3: (100, 250, 180, 300), 7: (400, 260, 420, 280)}
    hazards = [
        {"label": "pothole", "risk": 0.8, "id": 3, "confidence": 0.9},
        {"label": "my own hazard", "risk": 0.2, "id": 7},
        {"label": "puddle", "risk": 0.5, "id": 9},
    ]
    answer = _post(live_server, sample, _labels(sample, boxes), hazards)
    assert answer.status_code == 200, answer.text
    body = answer.json()
    assert body["segmenter"] == "request"
    found = {h["label"]: h for h in body["hazards"]}
    assert found["pothole"]["pixels"] == 80 * 50 and found["pothole"]["confidence_score"] == 0.9
    assert found["my own hazard"]["pixels"] == 20 * 20 and found["my own hazard"]["confidence_score"] == 1.0
    assert body["reason"]["unlocalized"] == ["puddle"]  # id 9 is named but has no pixels
    cost = decode_png16(base64.b64decode(body["png"]), body["max_cost"])
    assert cost[260:290, 110:170].min() > 0 and cost[270, 410] > 0
    assert found["pothole"]["total"] > found["my own hazard"]["total"]  # its c_vlm and confidence are higher


def test_an_8_bit_label_png_is_accepted(live_server: LiveServer, sample: Sample):
    segments = _labels(sample, {1: (100, 250, 180, 300)}, np.uint8)
    answer = _post(live_server, sample, segments, [{"label": "gravel", "risk": 0.4, "id": 1}])
    assert answer.status_code == 200 and answer.json()["hazards"][0]["pixels"] == 80 * 50


def _error(answer: object) -> tuple[int, str, str]:
    error = answer.json()["error"]  # type: ignore[attr-defined]
    return answer.status_code, error["code"], error["field"]  # type: ignore[attr-defined]


def test_bad_segment_uploads_are_4xx_naming_the_field(live_server: LiveServer, sample: Sample):
    square = _labels(sample, {1: (10, 10, 20, 20)})
    named = [{"label": "pothole", "risk": 0.5, "id": 1}]
    wrong_size = cv2.imencode(".png", np.zeros((10, 10), np.uint16))[1].tobytes()
    colour = cv2.imencode(".png", np.zeros((*_size(sample), 3), np.uint8))[1].tobytes()
    cases = [
        (_post(live_server, sample, wrong_size, named), (400, "bad_segments", "segments")),
        (_post(live_server, sample, colour, named), (400, "bad_segments", "segments")),
        (_post(live_server, sample, sample.jpeg, named), (400, "bad_segments", "segments")),
        (_post(live_server, sample, b"not a png", named), (400, "not_an_image", "segments")),
        (_post(live_server, sample, square, None), (422, "missing_hazards", "hazards")),
        (_post(live_server, sample, square, [{"label": "pothole", "risk": 0.5}]), (422, "invalid_hazards", "hazards")),
        (_post(live_server, sample, square, named * 2), (422, "invalid_hazards", "hazards")),
        (_post(live_server, sample, square, [{**named[0], "id": 2}]), (422, "unknown_segment_ids", "segments")),
        (_post(live_server, sample, None, named), (422, "invalid_hazards", "hazards")),  # an id without segments
        (_post(live_server, sample, square, [{**named[0], "id": 0}]), (422, "invalid_hazards", "hazards")),
    ]
    for answer, expected in cases:
        assert _error(answer) == expected, answer.text  # type: ignore[attr-defined]
    assert live_server.client.get("/livez").status_code == 200
