"""OpenAIReasoner against a scripted OpenAI-compatible stub on 127.0.0.1, and its body against OpenAI's schema."""

from __future__ import annotations

import asyncio
import base64
import json
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from jsonschema import Draft202012Validator
from referencing import Registry, Resource
from referencing.jsonschema import DRAFT202012

from service.backends.base import Reasoning, RemoteReasoner
from service.backends.openai_reasoner import ANSWER_SCHEMA, OpenAIReasoner, build_request, encode_frame
from service.bench.vlm_stub import MODEL, Reply, Stub, answer, error
from service.server import free_port

MAX_SIDE = 768
FRAME = np.random.default_rng(0).integers(0, 256, (720, 1280, 3), dtype=np.uint8)
OPENAI_SPEC = Path(__file__).resolve().parents[3] / "shared" / "reference" / "openai-chat-completions.openapi.json"

GOOD = {
    "hazards": [
        {"label": "pothole", "reasoning": "In my lane at 20 m; at 36 km/h a hard hit.", "risk": 0.7},
        {"label": "puddle", "reasoning": "On the right edge, off my line.", "risk": 0.2},
    ],
    "summary": "A pothole ahead in the lane.",
}


def reasoner(url: str, **options: Any) -> OpenAIReasoner:
    options = {"timeout_s": 2.0, "max_side": MAX_SIDE, "backoff_s": 0.01, **options}
    return OpenAIReasoner(url, MODEL, **options)


def ask(backend: RemoteReasoner, speed: float = 10.0, lean: float = 0.0) -> Reasoning:
    async def run() -> Reasoning:
        try:
            return await backend.reason(FRAME, speed, lean)
        finally:
            await backend.aclose()

    return asyncio.run(run())


def check_request(body: dict[str, Any]) -> None:
    """The shape every request must have, whatever the test."""
    assert body["model"] == MODEL
    assert body["temperature"] == 0
    assert 0 < body["max_tokens"] <= 4096
    user = next(message for message in body["messages"] if message["role"] == "user")
    parts = {part["type"]: part for part in user["content"]}
    assert set(parts) == {"text", "image_url"}
    assert "m/s" in parts["text"]["text"] and "km/h" in parts["text"]["text"]
    url = parts["image_url"]["image_url"]["url"]
    assert url.startswith("data:image/jpeg;base64,")
    image = cv2.imdecode(np.frombuffer(base64.b64decode(url.split(",", 1)[1]), np.uint8), cv2.IMREAD_COLOR)
    assert image is not None and max(image.shape[:2]) <= MAX_SIDE
    response_format = body["response_format"]
    assert response_format["type"] == "json_schema"
    assert response_format["json_schema"]["name"] == "road_hazards"
    assert response_format["json_schema"]["strict"] is True
    schema = response_format["json_schema"]["schema"]
    assert list(schema["properties"]["hazards"]["items"]["properties"]) == ["label", "reasoning", "risk"]


def checked(stub: Stub, calls: int) -> list[dict[str, Any]]:
    assert len(stub.bodies) == calls
    for body in stub.bodies:
        check_request(body)
    return stub.bodies


def test_a_good_answer_is_used(stub: Stub) -> None:
    stub.script = [answer(GOOD)]
    backend: RemoteReasoner = reasoner(stub.url)
    assert (backend.model, backend.prompt_version) == (MODEL, "hazards-v1")
    result = ask(backend)
    assert not result.degraded and result.degraded_reason is None
    assert [(h.label, h.risk, h.reasoning) for h in result.hazards] == [
        (h["label"], h["risk"], h["reasoning"]) for h in GOOD["hazards"]
    ]
    assert result.summary == GOOD["summary"]
    assert result.details == {}
    (body,) = checked(stub, 1)
    assert [message["role"] for message in body["messages"]] == ["system", "user"]
    assert "authorization" not in stub.headers[0]


def test_the_api_key_is_sent_as_a_bearer_token(stub: Stub) -> None:
    stub.script = [answer(GOOD)]
    assert not ask(reasoner(stub.url + "/", api_key="sk-test")).degraded  # a trailing slash is fine too
    checked(stub, 1)
    assert stub.headers[0]["authorization"] == "Bearer sk-test"


def test_the_prompt_states_speed_and_lean() -> None:
    body = build_request(MODEL, encode_frame(FRAME, MAX_SIDE), speed=10.0, lean=-0.2)
    text = next(part["text"] for part in body["messages"][1]["content"] if part["type"] == "text")
    assert "10.0 m/s (36 km/h)" in text
    assert "11.5° to the right" in text
    left = build_request(MODEL, "data:image/jpeg;base64,", speed=0.0, lean=0.3)["messages"][1]["content"]
    assert "17.2° to the left" in next(part["text"] for part in left if part["type"] == "text")


def test_frames_are_downscaled_to_max_side_and_never_upscaled() -> None:
    def sent_size(frame: np.ndarray) -> tuple[int, int]:
        data = base64.b64decode(encode_frame(frame, MAX_SIDE).split(",", 1)[1])
        return cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR).shape[:2]

    assert sent_size(FRAME) == (432, 768)
    assert sent_size(FRAME[:240, :320]) == (240, 320)


def test_empty_hazards_is_a_valid_answer(stub: Stub) -> None:
    stub.script = [answer({"hazards": [], "summary": "Clear road."})]
    result = ask(reasoner(stub.url))
    assert not result.degraded and result.hazards == [] and result.summary == "Clear road."
    checked(stub, 1)


def test_malformed_json_is_repaired_once(stub: Stub) -> None:
    bad = '{"hazards": [{"label": "pothole", "reasoning": "deep", "risk": 0.7}'  # cut off
    stub.script = [answer(bad), answer(GOOD)]
    result = ask(reasoner(stub.url))
    assert not result.degraded
    assert [h.label for h in result.hazards] == ["pothole", "puddle"]
    assert result.details == {"repaired": True}
    first, second = checked(stub, 2)
    assert second["messages"][: len(first["messages"])] == first["messages"]
    assistant, repair = second["messages"][len(first["messages"]) :]
    assert assistant == {"role": "assistant", "content": bad}
    assert repair["role"] == "user" and "JSON" in repair["content"]


def test_malformed_twice_is_degraded(stub: Stub) -> None:
    stub.script = [answer("Sure! Here are the hazards: a pothole."), answer("still not JSON"), answer(GOOD)]
    result = ask(reasoner(stub.url))
    assert result.degraded and result.hazards == []
    assert result.degraded_reason == "malformed JSON after a repair retry"
    checked(stub, 2)


def test_an_answer_off_the_schema_is_repaired_then_degraded(stub: Stub) -> None:
    off_schema = {"hazards": [{"label": "pothole", "risk": "high"}], "summary": "?"}
    stub.script = [answer(off_schema), answer(off_schema)]
    result = ask(reasoner(stub.url))
    assert result.degraded
    assert result.degraded_reason is not None
    assert result.degraded_reason.startswith("an answer off the schema")
    assert result.degraded_reason.endswith("after a repair retry")
    checked(stub, 2)


def test_risks_out_of_range_are_clamped_and_noted(stub: Stub) -> None:
    hazards = [
        {"label": "pothole", "reasoning": "deep", "risk": 1.7},
        {"label": "puddle", "reasoning": "shallow", "risk": -0.2},
    ]
    stub.script = [answer({"hazards": hazards, "summary": "s"})]
    result = ask(reasoner(stub.url))
    assert not result.degraded
    assert [(h.label, h.risk) for h in result.hazards] == [("pothole", 1.0), ("puddle", 0.0)]
    assert result.details == {"clamped": ["pothole", "puddle"]}
    checked(stub, 1)


def test_extra_keys_are_ignored(stub: Stub) -> None:
    extra = {**GOOD, "confidence": 0.9, "hazards": [{**GOOD["hazards"][0], "bbox": [1, 2, 3, 4]}]}
    stub.script = [answer(extra)]
    result = ask(reasoner(stub.url))
    assert not result.degraded
    assert [(h.label, h.risk) for h in result.hazards] == [("pothole", 0.7)]
    checked(stub, 1)


def test_labels_are_normalised_and_deduplicated_keeping_the_highest_risk(stub: Stub) -> None:
    hazards = [
        {"label": "pothole", "reasoning": "small one", "risk": 0.4},
        {"label": "  Pothole ", "reasoning": "deep one in my line", "risk": 0.8},
        {"label": "POTHOLE", "reasoning": "far away", "risk": 0.1},
        {"label": "Traffic  Cone", "reasoning": "roadwork", "risk": 0.5},
    ]
    stub.script = [answer({"hazards": hazards, "summary": "s"})]
    result = ask(reasoner(stub.url))
    assert [(h.label, h.risk, h.reasoning) for h in result.hazards] == [
        ("pothole", 0.8, "deep one in my line"),
        ("traffic cone", 0.5, "roadwork"),
    ]
    checked(stub, 1)


def test_non_finite_risks_and_empty_labels_drop_the_hazard(stub: Stub) -> None:
    content = (
        '{"hazards": [{"label": "oil", "reasoning": "?", "risk": NaN}, {"label": "sand", "reasoning": "?", '
        '"risk": Infinity}, {"label": "  ", "reasoning": "?", "risk": 0.5}, '
        '{"label": "gravel", "reasoning": "on the apex", "risk": 0.6}], "summary": "s"}'
    )
    stub.script = [answer(content)]
    result = ask(reasoner(stub.url))
    assert not result.degraded
    assert [(h.label, h.risk) for h in result.hazards] == [("gravel", 0.6)]
    assert result.details == {"dropped": 3}
    checked(stub, 1)


def test_429_with_retry_after_is_retried(stub: Stub) -> None:
    stub.script = [error(429, **{"Retry-After": "0"}), answer(GOOD)]
    # A backoff past the deadline: only honouring Retry-After: 0 lets the retry happen.
    result = ask(reasoner(stub.url, backoff_s=60.0))
    assert not result.degraded
    assert [h.label for h in result.hazards] == ["pothole", "puddle"]
    checked(stub, 2)


def test_a_retry_after_past_the_deadline_is_not_waited_for(stub: Stub) -> None:
    stub.script = [error(503, **{"Retry-After": "30"}), answer(GOOD)]
    result = ask(reasoner(stub.url, timeout_s=1.0))
    # Had it slept on the Retry-After, the deadline would have cut the sleep short: "timed out after 1 s".
    assert result.degraded
    assert result.degraded_reason == "HTTP 503 after 1 attempt; a retry in 30 s would pass the 1 s deadline"
    checked(stub, 1)


def test_slower_than_the_timeout_is_degraded(stub: Stub) -> None:
    held = threading.Event()
    stub.script = [answer(GOOD, gate=held)]
    try:
        # The stub answers only after this returns. 1 s, not less: on a loaded 2-core host a 0.2 s budget ran out
        # before the request had reached the stub at all.
        result = ask(reasoner(stub.url, timeout_s=1.0))
    finally:
        held.set()
    assert result.degraded and result.hazards == []
    assert result.degraded_reason == "timed out after 1 s"
    checked(stub, 1)


def test_http_500_every_time_is_degraded_after_all_retries(stub: Stub) -> None:
    stub.script = [error(500), error(500), error(500), answer(GOOD)]
    result = ask(reasoner(stub.url, max_retries=2))
    assert result.degraded and result.hazards == []
    assert result.degraded_reason == "HTTP 500 after 3 attempts"
    checked(stub, 3)


def test_a_client_error_is_not_retried(stub: Stub) -> None:
    stub.script = [error(400), answer(GOOD)]
    result = ask(reasoner(stub.url))
    assert result.degraded
    assert result.degraded_reason == "HTTP 400, not retried"
    checked(stub, 1)


def test_a_response_without_content_is_degraded(stub: Stub) -> None:
    stub.script = [Reply(body={"choices": []}), answer(GOOD)]
    result = ask(reasoner(stub.url))
    assert result.degraded
    assert result.degraded_reason == "a response without choices[0].message.content"
    checked(stub, 1)


def test_connection_refused_is_degraded() -> None:
    result = ask(reasoner(f"http://127.0.0.1:{free_port()}/v1", max_retries=1))
    assert result.degraded and result.hazards == []
    assert result.degraded_reason == "connection failed (ConnectError) after 2 attempts"


def test_the_schema_is_strict_mode_compatible() -> None:
    """Strict structured outputs: every object closes its properties and requires all of them."""

    def objects(schema: dict[str, Any]) -> Iterator[dict[str, Any]]:
        if schema.get("type") == "object":
            yield schema
            for child in schema["properties"].values():
                yield from objects(child)
        if schema.get("type") == "array":
            yield from objects(schema["items"])

    found = list(objects(ANSWER_SCHEMA))
    assert len(found) == 2
    for schema in found:
        assert schema["additionalProperties"] is False
        assert schema["required"] == list(schema["properties"])


def _openai_request_validator() -> Draft202012Validator:
    """CreateChatCompletionRequest from OpenAI's published spec, its ``#/components/...`` refs resolved in it.

    The checked-in spec is cut down to the schemas (its ``paths`` are empty), so the request body of
    ``POST /chat/completions`` is looked up by the name the full spec's ``$ref`` gives it.
    """
    spec = json.loads(OPENAI_SPEC.read_text(encoding="utf-8"))
    assert "CreateChatCompletionRequest" in spec["components"]["schemas"]
    uri = "urn:openai:chat-completions"
    registry = Registry().with_resource(uri, Resource.from_contents(spec, default_specification=DRAFT202012))
    return Draft202012Validator({"$ref": f"{uri}#/components/schemas/CreateChatCompletionRequest"}, registry=registry)


def test_the_bodies_sent_match_openais_published_schema(stub: Stub) -> None:
    stub.script = [answer("not JSON"), answer(GOOD)]
    assert not ask(reasoner(stub.url)).degraded
    validator = _openai_request_validator()
    for body in checked(stub, 2):  # the first request and the repair turn, as the stub received them
        assert list(validator.iter_errors(body)) == []
    broken = {key: value for key, value in stub.bodies[0].items() if key != "messages"}
    assert any("'messages' is a required property" in problem.message for problem in validator.iter_errors(broken))
    bad_role = {**stub.bodies[0], "messages": [{"role": "rider", "content": "hi"}]}
    assert list(validator.iter_errors(bad_role)) != []
