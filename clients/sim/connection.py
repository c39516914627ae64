"""A keep-alive HTTP/1.1 connection to the service for the closed loop's per-step requests.

The loop makes two requests a step on a machine it may share with the service, so what a request costs the
client is CPU the service does not get. Through ``http.client`` the simulator spends 1.5 ms less CPU a step than
through httpx (``aras bench loop``'s client_cpu_ms_per_step: 16.8 and 17.2 through httpx, 15.4 and 15.4 here, in
alternate runs on this 2-core machine). Multipart bodies are still built by httpx, so they are encoded exactly as
any httpx client encodes them.

A request is sent at once and its answer read when asked for (``send_json``, ``send_form`` and ``Pending``), so
one thread can have the service work on two requests, on two connections, while it renders the next frame."""

from __future__ import annotations

import http.client
import json
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any
from urllib.parse import urlsplit

import httpx

Uploads = dict[str, tuple[str, bytes, str]]
"""Multipart files: field name → (file name, content, media type)."""

_STALE = (http.client.RemoteDisconnected, BrokenPipeError, ConnectionResetError)
"""What a request on a kept-alive connection meets when the server has closed it while idle (uvicorn does after
five seconds)."""


class ServiceError(Exception):
    """The service answered an error status; the message names the request, the status and the service's own
    error body."""

    def __init__(self, method: str, path: str, status: int, body: bytes) -> None:
        self.status = status
        super().__init__(f"{method} {path} answered {status}: {body[:500].decode(errors='replace')}")


@dataclass(frozen=True, eq=False)
class Pending:
    """A request sent whose answer has not been read yet; ``result()`` reads it (once)."""

    connection: ServiceConnection
    path: str
    content: bytes
    content_type: str

    def result(self) -> Any:
        """The answer's JSON; raises ServiceError on an error status."""
        return self.connection.answer(self)


class ServiceConnection:
    """One connection, one request at a time (give each thread that makes requests its own): a request's answer is
    read before the next request is sent. A connection the server closed while idle is opened again, once, for the
    next request. It goes straight to the service: unlike httpx, it takes no proxy from the environment (a bike's
    computer talks to its service directly)."""

    def __init__(self, base_url: str, timeout_s: float = 60.0, headers: Mapping[str, str] | None = None) -> None:
        """``headers`` go with every request (the API key's)."""
        parts = urlsplit(base_url)
        if parts.scheme not in ("http", "https") or not parts.hostname:
            raise ValueError(f"the service URL must be http(s)://host[:port][/prefix], got {base_url!r}")
        connection = http.client.HTTPSConnection if parts.scheme == "https" else http.client.HTTPConnection
        self._connection = connection(parts.hostname, parts.port, timeout=timeout_s)
        self._prefix = parts.path.rstrip("/")
        self._base_url = base_url.rstrip("/")
        self._waiting: Pending | None = None
        self._headers = dict(headers or {})

    def post_json(self, path: str, body: object) -> Any:
        return self.send_json(path, body).result()

    def post_form(self, path: str, fields: Mapping[str, str], files: Uploads) -> Any:
        return self.send_form(path, fields, files).result()

    def send_json(self, path: str, body: object) -> Pending:
        return self._send(path, json.dumps(body, allow_nan=False).encode(), "application/json")

    def send_form(self, path: str, fields: Mapping[str, str], files: Uploads) -> Pending:
        request = httpx.Request("POST", self._base_url + path, data=fields, files=files)
        return self._send(path, request.read(), request.headers["content-type"])

    def _send(self, path: str, content: bytes, content_type: str) -> Pending:
        if self._waiting is not None:
            raise RuntimeError(f"POST {self._waiting.path}'s answer must be read before another request is sent")
        pending = Pending(self, path, content, content_type)
        try:
            self._request(pending)
        except _STALE:  # the server closed the idle connection before this request went out
            self._connection.close()
            self._request(pending)
        self._waiting = pending
        return pending

    def _request(self, pending: Pending) -> None:
        headers = {**self._headers, "Content-Type": pending.content_type}
        self._connection.request("POST", self._prefix + pending.path, pending.content, headers)

    def answer(self, pending: Pending) -> Any:
        """The answer to ``pending``, the request this connection sent last."""
        if pending is not self._waiting:
            raise RuntimeError(f"POST {pending.path}'s answer was read or discarded already")
        self._waiting = None
        try:
            response = self._connection.getresponse()
        except _STALE:  # closed while idle, as the request went out: it never reached the service, so send it again
            self._connection.close()
            self._request(pending)
            response = self._connection.getresponse()
        body = response.read()
        if response.status >= 400:
            raise ServiceError("POST", pending.path, response.status, body)
        return json.loads(body)

    def discard(self) -> None:
        """Drop the answer of a request sent and not read (a caller that failed before reading it), by closing the
        connection: the next request opens it again. Nothing to do when no answer is unread."""
        if self._waiting is not None:
            self._waiting = None
            self._connection.close()

    def close(self) -> None:
        self._connection.close()
