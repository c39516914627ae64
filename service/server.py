"""Running the app: ``aras serve`` under uvicorn, in a background thread (tests) or its own process (the
simulator, benchmarks), and ``aras openapi`` to regenerate the checked-in spec."""

from __future__ import annotations

import contextlib
import ipaddress
import json
import logging
import os
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import httpx
from fastapi import FastAPI

from service.app import create_app
from service.logs import configure_logging
from service.settings import Settings

log = logging.getLogger(__name__)


def _loopback(host: str) -> bool:
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:  # a name: only localhost is sure to stay on this machine
        return host == "localhost"


def exposure_warning(settings: Settings) -> str | None:
    """What ``aras serve`` warns of when it listens beyond loopback with no API keys; None when it does not."""
    if settings.api_keys is not None or _loopback(settings.host):
        return None
    return (
        f"ARAS_API_KEYS is not set and the service listens on {settings.host}: anyone who can reach the port may "
        "call every endpoint and post to the dashboard feed"
    )


def serve(host: str | None = None, port: int | None = None) -> int:
    import uvicorn

    overrides = {key: value for key, value in (("host", host), ("port", port)) if value is not None}
    settings = Settings(**overrides)
    configure_logging(settings.log_level)
    warning = exposure_warning(settings)
    if warning is not None:
        log.warning(warning)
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
    (port,) = free_ports(1, host)
    return port


def free_ports(count: int, host: str = "127.0.0.1") -> list[int]:
    """``count`` distinct ports free now (all held open while they are picked, so none is picked twice)."""
    with contextlib.ExitStack() as stack:
        sockets = [stack.enter_context(socket.socket()) for _ in range(count)]
        for sock in sockets:
            sock.bind((host, 0))
        return [sock.getsockname()[1] for sock in sockets]


STARTUP_TIMEOUT_S = 120.0


@dataclass(frozen=True)
class Served:
    url: str
    pid: int | None
    """The server's process id when ``serving_in_process`` or ``serving_replicas`` started it (its memory can then
    be read), else None."""


@contextmanager
def serving_in_process(url: str | None = None, env: Mapping[str, str] | None = None, nice: int = 0) -> Iterator[Served]:
    """``aras serve`` in its own process on a loopback port (so that a client's work does not share the server's
    interpreter), or the service already running at ``url``. Yields once ``/readyz`` answers 200; a process it
    started is terminated on exit. ``env`` adds ARAS_* settings for that process; ``nice`` lowers its CPU priority,
    so that a load generator sharing the machine is not the one starved when the server saturates it."""
    if url is not None:
        yield Served(url.rstrip("/"), None)
        return
    with serving_replicas(1, env, nice) as (served,):
        yield served


@contextmanager
def serving_replicas(count: int, env: Mapping[str, str] | None = None, nice: int = 0) -> Iterator[list[Served]]:
    """``count`` processes of ``aras serve``, as ``serving_in_process`` starts one, each on its own port: replicas
    that share no interpreter lock. They start side by side; yields once every one is ready."""
    # Keys exported in the caller's shell are not inherited: a service started for a run takes the keys it is given.
    inherited = {name: value for name, value in os.environ.items() if name not in ("ARAS_API_KEYS", "ARAS_FEED_KEYS")}
    environment = {**inherited, "ARAS_LOG_LEVEL": "warning", **(env or {})}
    lower = (lambda: os.nice(nice)) if nice else None
    started: list[tuple[subprocess.Popen[bytes], str]] = []
    try:
        for port in free_ports(count):
            command = [sys.executable, "-m", "service.cli", "serve"]
            process = subprocess.Popen(command, env={**environment, "ARAS_PORT": str(port)}, preexec_fn=lower)
            started.append((process, f"http://127.0.0.1:{port}"))
        deadline = time.monotonic() + STARTUP_TIMEOUT_S
        for process, base in started:
            _await_ready(process, base, deadline)
        yield [Served(base, process.pid) for process, base in started]
    finally:
        for process, _ in started:
            process.terminate()
        for process, _ in started:
            process.wait(timeout=30)


def _await_ready(process: subprocess.Popen[bytes], base: str, deadline: float) -> None:
    with httpx.Client(base_url=base) as client:
        while True:
            try:
                if client.get("/readyz").status_code == 200:
                    return
            except httpx.TransportError:
                pass
            if process.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError("aras serve did not become ready")
            time.sleep(0.1)
