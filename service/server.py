"""Running the app: ``aras serve`` under uvicorn, in a background thread (demo, tests), and ``aras openapi`` to
regenerate the checked-in spec."""

from __future__ import annotations

import json
import socket
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from fastapi import FastAPI

from service.app import create_app
from service.logs import configure_logging
from service.runtime import tune_allocator
from service.settings import Settings


def serve(host: str | None = None, port: int | None = None) -> int:
    import uvicorn

    overrides = {key: value for key, value in (("host", host), ("port", port)) if value is not None}
    settings = Settings(**overrides)
    configure_logging(settings.log_level)
    tune_allocator()
    # Our middleware writes the access log as JSON with the request id; uvicorn's own would repeat it.
    uvicorn.run(
        create_app(settings),
        host=settings.host,
        port=settings.port,
        log_config=None,
        access_log=False,
        log_level=settings.log_level,
    )
    return 0


def openapi_document() -> dict[str, object]:
    return create_app(Settings()).openapi()


def write_openapi(out: str) -> int:
    text = json.dumps(openapi_document(), indent=2, ensure_ascii=False) + "\n"
    if out == "-":
        sys.stdout.write(text)
    else:
        Path(out).parent.mkdir(parents=True, exist_ok=True)
        Path(out).write_text(text, encoding="utf-8")
    return 0


class _ThreadServer:
    """uvicorn in a background thread of this process, for the demo and the tests."""

    def __init__(self, app: FastAPI, host: str, port: int) -> None:
        import uvicorn

        class Server(uvicorn.Server):
            def install_signal_handlers(self) -> None:  # the process keeps its own signal handling
                pass

        self.server = Server(uvicorn.Config(app, host=host, port=port, log_config=None, access_log=False))
        self.thread = threading.Thread(target=self.server.run, name="uvicorn", daemon=True)


@contextmanager
def serving_in_thread(app: FastAPI, host: str = "127.0.0.1", port: int = 0, timeout_s: float = 60.0) -> Iterator[str]:
    """Serve ``app`` until the block ends; yields its base URL once the workers are loaded. ``port=0``: a free one."""
    port = port or free_port(host)
    running = _ThreadServer(app, host, port)
    running.thread.start()
    deadline = time.monotonic() + timeout_s
    while not running.server.started:
        if not running.thread.is_alive() or time.monotonic() > deadline:
            raise RuntimeError(f"the service did not start on {host}:{port}")
        running.thread.join(0.05)
    try:
        yield f"http://{host}:{port}"
    finally:
        running.server.should_exit = True
        running.thread.join(timeout=10)


def free_port(host: str = "127.0.0.1") -> int:
    with socket.socket() as sock:
        sock.bind((host, 0))
        return sock.getsockname()[1]
