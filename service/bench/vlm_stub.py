"""A stand-in OpenAI-compatible VLM server: scripted answers for tests, or a behaviour for benchmarks.

No VLM runs on this machine, so the openai reasoner is exercised against this server on loopback. It answers
``POST /v1/chat/completions`` from its script, in order (tests), and once the script is empty by its behaviour:

* ``good``: like a good VLM that happens to see what the embedded rules see. It decodes the frame from the
  request's ``data:`` URL, reads the rider's state from the prompt, and answers the embedded classical-CV
  reasoner's hazards (service/backends/heuristic.py) in the VLM's JSON schema, after ``delay_s``. Against the
  embedded reasoner, the same hazards and risks: only the time differs, which is what ``aras eval
  --reasoner-latency`` measures.
* ``fail``: 503 after ``delay_s``; ``garbage``: a completion whose content is not JSON, after ``delay_s``.

``aras vlm-stub --port 8001 --delay 2`` serves it; point the service at it with
``ARAS_REASONER=openai ARAS_OPENAI_BASE_URL=http://127.0.0.1:8001/v1 ARAS_OPENAI_MODEL=stub-vlm-7b``.
"""

from __future__ import annotations

import asyncio
import base64
import contextlib
import json
import re
import threading
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field
from typing import Any, Literal

import cv2
import numpy as np
from fastapi import FastAPI, Request, Response

MODEL = "stub-vlm-7b"
GATE_TIMEOUT_S = 30.0
"""The longest a gated reply is held back: a test that never opens its gate still ends."""
_STATE = re.compile(r"speed (?P<speed>[0-9.]+) m/s .*?lean angle (?P<lean>[0-9.]+)° (?P<side>to the \w+)?")

Mode = Literal["good", "fail", "garbage"]


@dataclass(frozen=True)
class Reply:
    """One scripted answer: ``content`` is wrapped in a chat.completion, ``body`` is sent as it is."""

    status: int = 200
    content: str | None = None
    body: object = None
    headers: dict[str, str] = field(default_factory=dict)
    delay_s: float = 0.0
    gate: threading.Event | None = None
    """Held until this is set (a test's deterministic 'slow' answer); at most GATE_TIMEOUT_S."""


def answer(content: object, gate: threading.Event | None = None) -> Reply:
    """A completion whose message content is ``content`` (serialised unless it already is a string)."""
    return Reply(content=content if isinstance(content, str) else json.dumps(content), gate=gate)


def error(status: int, **headers: str) -> Reply:
    return Reply(status=status, body={"error": {"message": "scripted failure"}}, headers=headers)


@dataclass(frozen=True)
class Behaviour:
    """How the stub answers once its script is empty."""

    mode: Mode = "good"
    delay_s: float = 0.0


@dataclass
class Stub:
    """What the stub server hands out, in order, and every request it received. With no ``behaviour``, a request
    past the end of the script is answered 599 (a test's script ran out)."""

    url: str
    script: list[Reply] = field(default_factory=list)
    bodies: list[dict[str, Any]] = field(default_factory=list)
    headers: list[dict[str, str]] = field(default_factory=list)
    behaviour: Behaviour | None = None


def _completion(content: str) -> dict[str, object]:
    message = {"role": "assistant", "content": content}
    return {"id": "c1", "object": "chat.completion", "model": MODEL, "choices": [{"index": 0, "message": message}]}


def seen_answer(body: dict[str, Any]) -> str:
    """What the ``good`` behaviour answers a chat-completions request: the embedded reasoner's hazards on its
    frame and state, as the VLM's JSON."""
    from service.backends.heuristic import HeuristicReasoner  # the rules load only where this mode is used

    content = body["messages"][-1]["content"]
    url = next(part["image_url"]["url"] for part in content if part.get("type") == "image_url")
    text = next(part["text"] for part in content if part.get("type") == "text")
    frame = cv2.imdecode(np.frombuffer(base64.b64decode(url.partition(",")[2]), np.uint8), cv2.IMREAD_COLOR)
    state = _STATE.search(text)
    speed = float(state["speed"]) if state else 0.0
    lean = float(np.radians(float(state["lean"]))) * (-1.0 if state and state["side"] == "to the right" else 1.0)
    reasoning = HeuristicReasoner().reason(frame, speed, lean if state else 0.0)
    hazards = [asdict(hazard) for hazard in reasoning.hazards]
    return json.dumps({"hazards": hazards, "summary": reasoning.summary})


async def _by_behaviour(behaviour: Behaviour, body: dict[str, Any]) -> Response:
    await asyncio.sleep(behaviour.delay_s)
    if behaviour.mode == "fail":
        return Response(json.dumps({"error": {"message": "stub: down"}}), 503, media_type="application/json")
    content = "this is not JSON {" if behaviour.mode == "garbage" else await asyncio.to_thread(seen_answer, body)
    return Response(json.dumps(_completion(content)), 200, media_type="application/json")


def stub_app(stub: Stub) -> FastAPI:
    app = FastAPI()

    @app.post("/v1/chat/completions")
    async def complete(request: Request) -> Response:
        body = await request.json()
        stub.bodies.append(body)
        stub.headers.append(dict(request.headers))
        if not stub.script:
            if stub.behaviour is not None:
                return await _by_behaviour(stub.behaviour, body)
            return Response(status_code=599, content="the test's script has run out")
        reply = stub.script.pop(0)
        if reply.delay_s:
            await asyncio.sleep(reply.delay_s)  # the timeout test: slower than the reasoner's deadline
        if reply.gate is not None:
            await asyncio.to_thread(reply.gate.wait, GATE_TIMEOUT_S)
        payload = _completion(reply.content) if reply.content is not None else reply.body
        return Response(json.dumps(payload), reply.status, reply.headers, media_type="application/json")

    return app


@contextlib.contextmanager
def running_stub(behaviour: Behaviour, host: str = "127.0.0.1", port: int = 0) -> Iterator[Stub]:
    """The stub served in a thread of this process with ``behaviour`` and no script; its ``url`` ends in /v1."""
    from service.server import serving_in_thread

    stub = Stub(url="", behaviour=behaviour)
    with serving_in_thread(stub_app(stub), host, port) as url:
        stub.url = url + "/v1"
        yield stub


def openai_env(stub: Stub, timeout_s: float) -> dict[str, str]:
    """The settings that point a service's openai reasoner at ``stub``."""
    return {
        "ARAS_REASONER": "openai",
        "ARAS_OPENAI_BASE_URL": stub.url,
        "ARAS_OPENAI_MODEL": MODEL,
        "ARAS_OPENAI_TIMEOUT_S": repr(timeout_s),
    }
