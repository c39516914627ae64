"""ASGI middleware: request ids, access logs and metrics, the request body size limit, and the cap on requests in
progress.

Plain ASGI rather than BaseHTTPMiddleware: it adds no task or body copy to the hot path.
"""

from __future__ import annotations

import json
import logging
import re
import time
import uuid
from typing import Any

from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.logs import request_id
from service.observability import Metrics

log = logging.getLogger("aras.access")
_REQUEST_ID = re.compile(r"^[A-Za-z0-9._:-]{1,128}$")


class _BodyTooLargeError(Exception):
    pass


def _error_message(
    status: int, code: str, message: str, headers: tuple[tuple[bytes, bytes], ...] = ()
) -> tuple[dict[str, Any], bytes]:
    body = json.dumps({"error": {"code": code, "message": message, "field": None}}).encode()
    start = {
        "type": "http.response.start",
        "status": status,
        "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode()), *headers],
    }
    return start, body


class BodyLimitMiddleware:
    """Refuses bodies over ``max_bytes`` with 413: at once from Content-Length, or as soon as a streamed body
    (chunked, or lying about its length) passes the limit, so no client can make the service buffer more."""

    def __init__(self, app: ASGIApp, max_bytes: int) -> None:
        self.app, self.max_bytes = app, max_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        declared = dict(scope["headers"]).get(b"content-length")
        if declared is not None and declared.isdigit() and int(declared) > self.max_bytes:
            await self._refuse(send)
            return
        seen = 0
        exceeded = started = False

        async def limited_receive() -> Message:
            nonlocal seen, exceeded
            message = await receive()
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
                if seen > self.max_bytes:
                    exceeded = True
                    raise _BodyTooLargeError
            return message

        async def guarded_send(message: Message) -> None:
            # The app may catch the exception and answer something else (FastAPI: 400 "error parsing the body");
            # once the limit was passed, the answer is 413 whatever the app says.
            nonlocal started
            if exceeded:
                if message["type"] == "http.response.start" and not started:
                    started = True
                    await self._refuse(send)
                return
            started = started or message["type"] == "http.response.start"
            await send(message)

        try:
            await self.app(scope, limited_receive, guarded_send)
        except _BodyTooLargeError:
            if not started:
                await self._refuse(send)

    async def _refuse(self, send: Send) -> None:
        start, body = _error_message(
            413, "body_too_large", f"the request body is larger than {self.max_bytes} bytes (ARAS_MAX_BODY_BYTES)"
        )
        await send(start)
        await send({"type": "http.response.body", "body": body})


class InFlightLimitMiddleware:
    """Answers 503 with ``Retry-After`` at once, before reading the body, while ``max_in_flight`` requests are in
    progress. When the event loop itself is the bottleneck (parsing uploads, decoding frames, encoding answers),
    requests otherwise queue on it without bound, where the worker pool's own admission (429) cannot see them.
    Health and metrics are never refused: an orchestrator must tell a busy replica from a dead one."""

    EXEMPT = frozenset({"/livez", "/readyz", "/metrics"})

    def __init__(self, app: ASGIApp, max_in_flight: int) -> None:
        self.app, self.max_in_flight = app, max_in_flight
        self.in_flight = 0  # the event loop's thread only: no lock

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope["path"] in self.EXEMPT:
            await self.app(scope, receive, send)
            return
        if self.in_flight >= self.max_in_flight:
            start, body = _error_message(
                503,
                "server_busy",
                f"{self.in_flight} requests are in progress (ARAS_MAX_IN_FLIGHT); retry after the Retry-After header",
                ((b"retry-after", b"1"),),
            )
            await send(start)
            await send({"type": "http.response.body", "body": body})
            return
        self.in_flight += 1
        try:
            await self.app(scope, receive, send)
        finally:
            self.in_flight -= 1


class ObservabilityMiddleware:
    """``X-Request-ID`` on every response (the client's when it sent a sane one), a JSON access log line,
    request counts and latency per route template and status, and the catch-all 500.

    The catch-all is here rather than an exception handler: Starlette runs a handler for ``Exception`` outside
    every middleware, so its answer would lack the request id, and it re-raises to the server, which then drops
    the client's keep-alive connection."""

    def __init__(self, app: ASGIApp, metrics: Metrics) -> None:
        self.app, self.metrics = app, metrics

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        sent = dict(scope["headers"]).get(b"x-request-id", b"").decode("latin-1")
        rid = sent if _REQUEST_ID.match(sent) else uuid.uuid4().hex
        token = request_id.set(rid)
        started = time.perf_counter()
        status = 500
        started_response = False

        async def send_with_id(message: Message) -> None:
            nonlocal status, started_response
            if message["type"] == "http.response.start":
                status = message["status"]
                started_response = True
                message["headers"] = [*message.get("headers", []), (b"x-request-id", rid.encode())]
            await send(message)

        try:
            await self.app(scope, receive, send_with_id)
        except Exception:
            if started_response:
                raise  # too late to answer: the server ends the connection
            log.exception("unexpected error")
            start, body = _error_message(
                500, "internal_error", "internal error; the request id in X-Request-ID finds it in the logs"
            )
            await send_with_id(start)
            await send_with_id({"type": "http.response.body", "body": body})
        finally:
            elapsed = time.perf_counter() - started
            route = scope.get("route")
            template = getattr(route, "path", "unmatched")
            labels = (template, scope["method"], str(status))
            self.metrics.requests.labels(*labels).inc()
            self.metrics.request_seconds.labels(*labels).observe(elapsed)
            log.info(
                "request",
                extra={
                    "fields": {
                        "method": scope["method"],
                        "path": scope["path"],
                        "route": template,
                        "status": status,
                        "latency_ms": round(elapsed * 1e3, 3),
                    }
                },
            )
            request_id.reset(token)
