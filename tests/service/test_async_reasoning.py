"""/riskmap never waits for a slow reasoner (service/serving/reasoning.py): a miss maps at once while one
background call runs, the next map uses its answer, a new scene borrows the stream's latest, the contextual term
fades with age and follows the ride state, and a reasoner that is down leaves maps degraded, never 5xx."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator

import httpx
import pytest

from service.app import create_app
from service.bench.served import metric_sample
from service.bench.vlm_stub import MODEL, Stub, answer, error
from service.server import serving_in_thread
from service.settings import Settings
from tests.service.conftest import Sample

POTHOLE = {"hazards": [{"label": "pothole", "reasoning": "in my lane", "risk": 0.6}], "summary": "a pothole"}
EVENT_TIMEOUT_S = 30.0
"""How long a test waits for a background call to finish before it fails (it normally takes milliseconds)."""


@pytest.fixture
def service(stub: Stub) -> Iterator[tuple[httpx.Client, object]]:
    """The service with the openai reasoner on the stub, waiting for it 0 ms: every miss is answered at once."""
    settings = Settings(
        reasoner="openai",
        openai_base_url=stub.url,
        openai_model=MODEL,
        openai_timeout_s=5.0,
        reason_wait_ms=0.0,
        devices="cpu",
        segmenter="classical",  # the frames of service/synthetic.py are drawn for the classical cues
    )
    app = create_app(settings)
    with serving_in_thread(app) as url, httpx.Client(base_url=url, timeout=30) as client:
        yield client, app


def _map(client: httpx.Client, sample: Sample, scene: str, speed: float = 10.0, **fields: str) -> dict:
    files = {"image": ("frame.jpg", sample.jpeg, "image/jpeg")}
    data = {"speed": repr(speed), "scene_id": scene, "stream_id": "bike-1", "png": "false", **fields}
    response = client.post("/riskmap", files=files, data=data)
    assert response.status_code == 200, response.text
    return response.json()


def _background(client: httpx.Client, outcome: str) -> float:
    return metric_sample(client.get("/metrics").text, "aras_reason_background_total", outcome=outcome)


def _until_background(client: httpx.Client, outcome: str, count: float) -> None:
    """Wait (polling /metrics) until ``count`` background calls ended with ``outcome``."""
    deadline = time.monotonic() + EVENT_TIMEOUT_S
    while _background(client, outcome) < count:
        assert time.monotonic() < deadline, f"no background call ended {outcome!r}"
        time.sleep(0.01)


def test_a_miss_maps_at_once_and_the_next_map_uses_the_background_answer(service, stub: Stub, sample: Sample):
    client, _ = service
    gate = threading.Event()
    stub.script.append(answer(POTHOLE, gate=gate))  # the VLM holds its answer until the gate opens
    first = _map(client, sample, "scene-1")
    reason = first["reason"]
    assert (reason["source"], reason["pending"], reason["weight"], reason["age_ms"]) == ("vocabulary", True, 0.0, None)
    (pothole,) = first["hazards"]  # the known vocabulary still maps the pothole, without the contextual term
    assert pothole["vlm_score"] == 0.0
    again = _map(client, sample, "scene-1")  # still pending: it joins the call in flight, it starts none
    assert again["reason"]["pending"] is True and _background(client, "started") == 1
    gate.set()
    _until_background(client, "answered", 1)
    answered = _map(client, sample, "scene-1")
    reason = answered["reason"]
    assert (reason["source"], reason["pending"], reason["cached"], reason["weight"]) == ("reasoner", False, True, 1.0)
    assert answered["hazards"][0]["vlm_score"] == pytest.approx(0.6)
    assert answered["hazards"][0]["total"] > pothole["total"]
    assert len(stub.bodies) == 1
    metrics = client.get("/metrics").text
    assert metric_sample(metrics, "aras_reason_wait_seconds_count") == 2  # the two misses, none longer than 0 ms
    assert metric_sample(metrics, "aras_reason_age_seconds_count", source="reasoner") == 1


def test_a_new_scene_borrows_the_streams_latest_answer_while_its_own_is_pending(service, stub: Stub, sample: Sample):
    client, app = service
    reasoning = app.state.services.reasoning
    reasoning.clock = lambda: 1000.0  # a virtual wall clock: answers are given at 1000 s
    stub.script.append(answer(POTHOLE))
    _map(client, sample, "scene-a")
    _until_background(client, "answered", 1)
    gate = threading.Event()
    stub.script.append(answer(POTHOLE, gate=gate))
    try:
        borrowed = _map(client, sample, "scene-b")
        reason = borrowed["reason"]
        assert (reason["source"], reason["pending"], reason["weight"]) == ("stream", True, 1.0)
        # 17 s later the same answer counts 0.5 ** ((17 - 2) / 10); past 30 s nothing.
        reasoning.clock = lambda: 1017.0
        faded = _map(client, sample, "scene-b")
        assert faded["reason"]["source"] == "stream" and faded["reason"]["age_ms"] == pytest.approx(17_000)
        assert faded["reason"]["weight"] == pytest.approx(0.5**1.5)
        # The contextual term α_vlm·c_vlm (1 · 0.6) is what fades; the factors measured on the frame stay.
        lost = borrowed["hazards"][0]["total"] - faded["hazards"][0]["total"]
        assert lost == pytest.approx(0.6 * (1 - 0.5**1.5))
        reasoning.clock = lambda: 1031.0
        assert _map(client, sample, "scene-b")["reason"]["weight"] == 0.0
    finally:
        gate.set()


def test_a_kind_the_scenes_answer_does_not_name_keeps_the_streams_earlier_risk(service, stub: Stub, sample: Sample):
    """service/serving/stream_reasoning.py: scene b's answer names a puddle only; the pothole the segmenter still
    maps keeps the risk scene a's answer gave it, fading with that answer's age."""
    client, app = service
    reasoning = app.state.services.reasoning
    reasoning.clock = lambda: 1000.0
    stub.script.append(answer(POTHOLE))
    _map(client, sample, "scene-a")
    _until_background(client, "answered", 1)
    reasoning.clock = lambda: 1012.0
    stub.script.append(answer({"hazards": [{"label": "puddle", "reasoning": "ahead", "risk": 0.5}], "summary": "-"}))
    assert _map(client, sample, "scene-b")["reason"]["source"] == "stream"
    _until_background(client, "answered", 2)
    mapped = _map(client, sample, "scene-b")
    reason = mapped["reason"]
    assert (reason["source"], reason["weight"]) == ("reasoner", 1.0)
    by_label = {hazard["label"]: hazard for hazard in reason["hazards"]}
    assert by_label["puddle"]["risk"] == 0.5
    # 12 s old, scene a's answer counts 0.5 ** ((12 - 2) / 10) of scene b's fresh one.
    assert by_label["pothole"]["risk"] == pytest.approx(0.6 * 0.5)
    assert "named by this stream's answer of 12.0 s ago" in by_label["pothole"]["reasoning"]
    (pothole,) = [hazard for hazard in mapped["hazards"] if hazard["label"] == "pothole"]
    assert pothole["vlm_score"] == pytest.approx(0.3)
    other_stream = _map(client, sample, "scene-b", stream_id="bike-2")["reason"]["hazards"]
    assert [hazard["label"] for hazard in other_stream] == ["puddle"]  # a stream carries only its own kinds


def test_speed_conditions_the_answer_without_asking_again(service, stub: Stub, sample: Sample):
    client, _ = service
    stub.script.append(answer(POTHOLE))
    _map(client, sample, "scene-speed", speed=10.0)
    _until_background(client, "answered", 1)
    slow = _map(client, sample, "scene-speed", speed=10.0)["hazards"][0]["vlm_score"]
    fast = _map(client, sample, "scene-speed", speed=20.0)["hazards"][0]["vlm_score"]
    assert slow == pytest.approx(0.6) and fast == pytest.approx(0.6 + 0.30 * 0.5)  # service/core/context.py
    assert len(stub.bodies) == 1  # one VLM call for both speed buckets


def test_a_reasoner_that_is_down_leaves_maps_degraded_and_is_not_called_every_frame(
    service, stub: Stub, sample: Sample
):
    client, _ = service
    stub.script.extend([error(503)] * 4)  # every attempt of one call
    first = _map(client, sample, "scene-down")
    assert first["reason"]["source"] == "vocabulary"
    _until_background(client, "degraded", 1)
    calls = len(stub.bodies)
    for _ in range(3):
        later = _map(client, sample, "scene-down")["reason"]
        assert (later["source"], later["degraded"], later["pending"]) == ("vocabulary", True, False)
    assert len(stub.bodies) == calls  # ARAS_REASON_RETRY_S: the scene is left alone for a while
    plan = client.post(
        "/plan",
        json={
            "state": {"x": 0, "y": 0, "yaw": 0, "v": 8, "steer": 0},
            "goal": {"x": 30, "y": 0},
            "intrinsics": sample.intrinsics,
            "extrinsics": sample.extrinsics,
            "riskmap_id": first["riskmap_id"],
        },
    )
    assert plan.status_code == 200


@pytest.mark.parametrize("stream_id", ["", "a" * 65, "bike 1", "bike/1"])
def test_a_bad_stream_id_is_a_422_naming_it(service, sample: Sample, stream_id: str):
    client, _ = service
    files = {"image": ("frame.jpg", sample.jpeg, "image/jpeg")}
    response = client.post("/riskmap", files=files, data={"speed": "8", "stream_id": stream_id})
    assert response.status_code == 422 and response.json()["error"]["field"] == "stream_id"


def test_only_the_maps_within_the_wait_of_a_calls_start_wait_for_it(stub: Stub, sample: Sample):
    """ARAS_REASON_WAIT_MS is the call's: the map that started it waits that long; a map of the same scene once
    it has passed does not wait again."""
    settings = Settings(
        reasoner="openai", openai_base_url=stub.url, openai_model=MODEL, reason_wait_ms=1000.0, devices="cpu"
    )
    gate = threading.Event()
    stub.script.append(answer(POTHOLE, gate=gate))
    with serving_in_thread(create_app(settings)) as url, httpx.Client(base_url=url, timeout=30) as client:
        try:
            assert _map(client, sample, "scene-wait")["reason"]["pending"] is True  # waited its 1 s in full
            assert _map(client, sample, "scene-wait")["reason"]["pending"] is True
            metrics = client.get("/metrics").text
        finally:
            gate.set()
    assert metric_sample(metrics, "aras_reason_wait_seconds_count") == 2
    # Bounds, not timings: the first wait ran out its second; the other did not wait for it (well under 0.5 s).
    assert metric_sample(metrics, "aras_reason_wait_seconds_bucket", le="0.5") == 1
