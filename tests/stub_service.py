"""A stand-in for the service over real HTTP on 127.0.0.1, for clients tested without the service itself."""

from __future__ import annotations

import json
import threading
from collections.abc import Callable
from dataclasses import dataclass
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer


@dataclass(frozen=True)
class StubRequest:
    path: str
    content_type: str
    body: bytes
    authorization: str | None = None

    def json(self) -> object:
        return json.loads(self.body)


Answer = Callable[[StubRequest], tuple[int, object]]
"""A request's status and JSON body."""


class StubService:
    """Answers every POST by ``answer``, recording the requests, on keep-alive HTTP/1.1 connections; with
    ``drop_idle``, it closes each connection after one answer without saying so, as a server does with an idle
    keep-alive connection. A context manager: the server runs while it is entered."""

    def __init__(self, answer: Answer, drop_idle: bool = False) -> None:
        self.requests: list[StubRequest] = []
        stub = self

        class Handler(BaseHTTPRequestHandler):
            protocol_version = "HTTP/1.1"

            def do_POST(self) -> None:
                length = int(self.headers.get("Content-Length", "0"))
                content, kind = self.rfile.read(length), self.headers.get("Content-Type", "")
                request = StubRequest(self.path, kind, content, self.headers["Authorization"])
                stub.requests.append(request)
                status, body = answer(request)
                content = json.dumps(body).encode()
                self.send_response(status)
                self.send_header("Content-Type", "application/json")
                self.send_header("Content-Length", str(len(content)))
                self.end_headers()
                self.wfile.write(content)
                self.close_connection = drop_idle

            def log_message(self, *args: object) -> None:  # quiet in test output
                pass

        self._server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self._server.daemon_threads = True
        self.url = f"http://127.0.0.1:{self._server.server_address[1]}"
        self._thread = threading.Thread(target=self._server.serve_forever, daemon=True)

    def __enter__(self) -> StubService:
        self._thread.start()
        return self

    def __exit__(self, *exc_info: object) -> None:
        self._server.shutdown()
        self._server.server_close()
        self._thread.join()
