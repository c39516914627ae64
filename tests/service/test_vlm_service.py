"""The service with ARAS_REASONER=openai, against the stub VLM server: answers used, failures degraded, never 500."""

from __future__ import annotations

import httpx

from service.app import create_app
from service.bench.vlm_stub import MODEL, Stub, answer, error
from service.server import serving_in_thread
from service.settings import Settings
from tests.service.conftest import Sample


def _post(client: httpx.Client, path: str, sample: Sample, **fields: str) -> httpx.Response:
    files = {"image": ("frame.jpg", sample.jpeg, "image/jpeg")}
    return client.post(path, files=files, data={"speed": "10", **fields})


def test_the_vlm_answers_reason_and_riskmap_and_its_failures_degrade(stub: Stub, sample: Sample):
    settings = Settings(
        reasoner="openai", openai_base_url=stub.url, openai_model=MODEL, openai_timeout_s=2.0, segmenter="classical"
    )
    with serving_in_thread(create_app(settings)) as url, httpx.Client(base_url=url, timeout=30) as client:
        stub.script.append(
            answer(
                {
                    "hazards": [{"label": "pothole", "reasoning": "in my lane", "risk": 0.9}],
                    "summary": "a pothole ahead",
                }
            )
        )
        first = _post(client, "/reason", sample, scene_id="vlm-scene").json()
        second = _post(client, "/reason", sample, scene_id="vlm-scene").json()
        assert (first["model"], first["prompt_version"]) == (MODEL, "hazards-v1")
        assert [(h["label"], h["risk"]) for h in first["hazards"]] == [("pothole", 0.9)]
        assert (first["cached"], second["cached"], len(stub.bodies)) == (False, True, 1)

        riskmap = _post(client, "/riskmap", sample, scene_id="vlm-scene").json()
        assert riskmap["reason"]["model"] == MODEL and riskmap["reason"]["cached"] is True
        assert riskmap["hazards"][0]["vlm_score"] == 0.9

        stub.script.extend([error(500)] * 6)  # every attempt of two requests fails
        failed = _post(client, "/reason", sample, scene_id="down-scene")
        assert failed.status_code == 200
        assert failed.json()["degraded"] is True and "500" in failed.json()["degraded_reason"]
        carried_on = _post(client, "/riskmap", sample, scene_id="down-scene")
        assert carried_on.status_code == 200
        body = carried_on.json()
        assert body["reason"]["degraded"] is True and body["reason"]["cached"] is False  # degraded: not cached
        (pothole,) = body["hazards"]  # the segmenter still maps it, without the contextual term
        assert pothole["total"] < riskmap["hazards"][0]["total"]
