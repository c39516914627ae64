"""A scripted OpenAI-compatible chat-completions server for tests: it records every request and answers in order."""

from __future__ import annotations

import asyncio
import json
import threading
from dataclasses import dataclass, field
from typing import Any

from fastapi import FastAPI, Request, Response

MODEL = "stub-vlm-7b"
HOLD_LIMIT_S = 30.0


@dataclass(frozen=True)
class Reply:
    """One scripted answer: ``content`` is wrapped in a chat.completion, ``body`` is sent as it is."""

    status: int = 200
    content: str | None = None
    body: object = None
    headers: dict[str, str] = field(default_factory=dict)
    held: threading.Event | None = None
    """When given, the answer waits until the test sets it (at most ``HOLD_LIMIT_S``): a reply that never comes
    in time, with no clock in the test."""


def answer(content: object) -> Reply:
    """A completion whose message content is ``content`` (serialised unless it already is a string)."""
    return Reply(content=content if isinstance(content, str) else json.dumps(content))


def error(status: int, **headers: str) -> Reply:
    return Reply(status=status, body={"error": {"message": "scripted failure"}}, headers=headers)


@dataclass
class Stub:
    """What the stub server hands out, in order, and every request it received."""

    url: str
    script: list[Reply] = field(default_factory=list)
    bodies: list[dict[str, Any]] = field(default_factory=list)
    headers: list[dict[str, str]] = field(default_factory=list)


def stub_app(stub: Stub) -> FastAPI:
    app = FastAPI()

    @app.post("/v1/chat/completions")
    async def complete(request: Request) -> Response:
        stub.bodies.append(await request.json())
        stub.headers.append(dict(request.headers))
        if not stub.script:
            return Response(status_code=599, content="the test's script has run out")
        reply = stub.script.pop(0)
        if reply.held is not None:
            await asyncio.to_thread(reply.held.wait, HOLD_LIMIT_S)
        body = reply.body
        if reply.content is not None:
            message = {"role": "assistant", "content": reply.content}
            body = {
                "id": "c1",
                "object": "chat.completion",
                "model": MODEL,
                "choices": [{"index": 0, "message": message}],
            }
        return Response(json.dumps(body), reply.status, reply.headers, media_type="application/json")

    return app
