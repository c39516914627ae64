"""A real service on a loopback port (uvicorn in a thread, two CPU workers), and sample inputs for it."""

from __future__ import annotations

import shutil
import subprocess
import time
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import cv2
import httpx
import pytest
import redis
from fastapi import FastAPI

from service.app import create_app
from service.bench.vlm_stub import Stub, stub_app
from service.server import free_port, serving_in_thread
from service.settings import Settings
from service.synthetic import Pothole, RoadScene, road_frame, road_scene

POTHOLE = Pothole(x=12.0, y=0.0, semi_x=1.0, semi_y=0.7, depth=0.08)
API_KEY = "test-api-key-" + uuid.uuid4().hex
FEED_KEY = "test-feed-key-" + uuid.uuid4().hex


def bearer(key: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {key}"}


@dataclass
class LiveServer:
    url: str
    app: FastAPI
    client: httpx.Client
    """Sends ``API_KEY``."""


@pytest.fixture(scope="session")
def live_server() -> Iterator[LiveServer]:
    """The service as deployed: keys set (``API_KEY``, and ``FEED_KEY`` to publish)."""
    settings = Settings(
        devices="cpu,cpu",
        segmenter="classical",  # the frames of service/synthetic.py are drawn for the classical cues
        max_body_bytes=2 * 1024 * 1024,
        max_image_pixels=4_000_000,
        api_keys=API_KEY,
        feed_keys=FEED_KEY,
    )
    app = create_app(settings)
    with serving_in_thread(app) as url, httpx.Client(base_url=url, timeout=30.0, headers=bearer(API_KEY)) as client:
        yield LiveServer(url, app, client)


@dataclass(frozen=True)
class Sample:
    scene: RoadScene
    jpeg: bytes
    png: bytes

    @property
    def intrinsics(self) -> dict[str, float]:
        k = self.scene.intrinsics
        return {"fx": k.fx, "fy": k.fy, "cx": k.cx, "cy": k.cy}

    @property
    def extrinsics(self) -> list[list[float]]:
        return self.scene.extrinsics.matrix.tolist()


@pytest.fixture(scope="session")
def sample() -> Sample:
    scene = road_scene([POTHOLE])
    frame = road_frame(scene)
    return Sample(scene, cv2.imencode(".jpg", frame)[1].tobytes(), cv2.imencode(".png", frame)[1].tobytes())


def wait_for_ping(process: subprocess.Popen[bytes], url: str, log: Path, deadline_s: float = 10.0) -> None:
    client = redis.Redis.from_url(url, socket_timeout=0.5, socket_connect_timeout=0.5)
    deadline = time.monotonic() + deadline_s
    try:
        while True:
            if process.poll() is not None:
                pytest.fail(f"redis-server exited with {process.returncode}:\n{log.read_text()}")
            try:
                if client.ping():
                    return
            except redis.exceptions.ConnectionError:
                pass
            if time.monotonic() > deadline:
                pytest.fail(f"redis-server did not answer PING within {deadline_s} s:\n{log.read_text()}")
            time.sleep(0.02)  # polling a starting server, bounded by the deadline above
    finally:
        client.close()


class RedisServer:
    """A throwaway redis-server on a loopback port, without persistence, that a test may kill and start again on
    the same port (as a Redis outage and its recovery look to the service). With ``password`` it asks for one
    (requirepass); with ``tls`` (a certificate and its key, the certificate also the CA) it speaks TLS only."""

    def __init__(self, log: Path, password: str | None = None, tls: tuple[Path, Path] | None = None) -> None:
        self.port = free_port()
        self.log = log
        self.password, self.tls = password, tls
        self.process: subprocess.Popen[bytes] | None = None

    def url_with(self, password: str | None) -> str:
        """The URL of this server, with ``password`` in it (if any)."""
        scheme = "rediss" if self.tls else "redis"
        credentials = f":{password}@" if password is not None else ""
        query = f"?ssl_ca_certs={self.tls[0]}" if self.tls else ""
        return f"{scheme}://{credentials}127.0.0.1:{self.port}/0{query}"

    @property
    def url(self) -> str:
        return self.url_with(self.password)

    def _options(self) -> list[str]:
        options = ["--requirepass", self.password] if self.password is not None else []
        if self.tls is None:
            return ["--port", str(self.port), *options]
        cert, key = (str(path) for path in self.tls)
        tls = ["--tls-cert-file", cert, "--tls-key-file", key, "--tls-ca-cert-file", cert, "--tls-auth-clients", "no"]
        return ["--port", "0", "--tls-port", str(self.port), *tls, *options]

    def start(self) -> None:
        server = shutil.which("redis-server")
        if server is None:
            pytest.fail("redis-server is required: apt-get install redis-server")
        with self.log.open("ab") as log_file:
            self.process = subprocess.Popen(
                [server, *self._options(), "--bind", "127.0.0.1", "--save", "", "--appendonly", "no"],
                stdout=log_file,
                stderr=subprocess.STDOUT,
            )
        wait_for_ping(self.process, self.url, self.log)

    def kill(self) -> None:
        """SIGKILL: gone the way a crashed server or a lost network is, with no goodbye to its clients."""
        assert self.process is not None
        self.process.kill()
        self.process.wait(timeout=10)

    def stop(self) -> None:
        if self.process is None or self.process.poll() is not None:
            return
        self.process.terminate()
        try:
            self.process.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.kill()


@contextmanager
def running_redis(
    log: Path, password: str | None = None, tls: tuple[Path, Path] | None = None
) -> Iterator[RedisServer]:
    server = RedisServer(log, password, tls)
    try:
        server.start()
        yield server
    finally:
        server.stop()


@pytest.fixture(scope="session")
def redis_url(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """A redis-server the whole session shares; tests keep apart by key prefix."""
    with running_redis(tmp_path_factory.mktemp("redis") / "redis.log") as server:
        yield server.url


@pytest.fixture(scope="session")
def vlm_server() -> Iterator[Stub]:
    stub = Stub(url="")
    with serving_in_thread(stub_app(stub)) as url:
        stub.url = url + "/v1"
        yield stub


@pytest.fixture
def stub(vlm_server: Stub) -> Stub:
    """The stub VLM server, its script and records emptied for the test."""
    vlm_server.script.clear()
    vlm_server.bodies.clear()
    vlm_server.headers.clear()
    return vlm_server
