"""A keep-alive HTTP/1.1 connection to the service for the closed loop's per-step requests.

The loop makes two requests a step on a machine it may share with the service, so what a request costs the
client is CPU the service does not get. Through ``http.client`` the simulator spends 1.5 ms less CPU a step than
through httpx (``aras bench loop``'s client_cpu_ms_per_step: 16.8 and 17.2 through httpx, 15.4 and 15.4 here, in
alternate runs on this 2-core machine). Multipart bodies are still built by httpx, so they are encoded exactly as
any httpx client encodes them."""

from __future__ import annotations

import http.client
import json
from collections.abc import Mapping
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


class ServiceConnection:
    """One connection, one request at a time (give each thread that makes requests its own). A connection the
    server closed while idle is opened again, once, for the next request. It goes straight to the service: unlike
    httpx, it takes no proxy from the environment (a bike's computer talks to its service directly)."""

    def __init__(self, base_url: str, timeout_s: float = 60.0) -> None:
        parts = urlsplit(base_url)
        if parts.scheme not in ("http", "https") or not parts.hostname:
            raise ValueError(f"the service URL must be http(s)://host[:port][/prefix], got {base_url!r}")
        connection = http.client.HTTPSConnection if parts.scheme == "https" else http.client.HTTPConnection
        self._connection = connection(parts.hostname, parts.port, timeout=timeout_s)
        self._prefix = parts.path.rstrip("/")
        self._base_url = base_url.rstrip("/")

    def post_json(self, path: str, body: object) -> Any:
        return self._post(path, json.dumps(body, allow_nan=False).encode(), "application/json")

    def post_form(self, path: str, fields: Mapping[str, str], files: Uploads) -> Any:
        request = httpx.Request("POST", self._base_url + path, data=fields, files=files)
        return self._post(path, request.read(), request.headers["content-type"])

    def _post(self, path: str, content: bytes, content_type: str) -> Any:
        headers = {"Content-Type": content_type}
        try:
            self._connection.request("POST", self._prefix + path, content, headers)
            response = self._connection.getresponse()
        except _STALE:
            self._connection.close()
            self._connection.request("POST", self._prefix + path, content, headers)
            response = self._connection.getresponse()
        body = response.read()
        if response.status >= 400:
            raise ServiceError("POST", path, response.status, body)
        return json.loads(body)

    def close(self) -> None:
        self._connection.close()
