"""A real service on a loopback port (uvicorn in a thread, two CPU workers), and sample inputs for it."""

from __future__ import annotations

import socket
import threading
from collections.abc import Iterator
from dataclasses import dataclass

import cv2
import httpx
import pytest
import uvicorn
from fastapi import FastAPI

from service.app import create_app
from service.settings import Settings
from service.synthetic import Pothole, RoadScene, road_frame, road_scene

POTHOLE = Pothole(x=12.0, y=0.0, semi_x=1.0, semi_y=0.7, depth=0.08)


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


@dataclass
class LiveServer:
    url: str
    app: FastAPI
    client: httpx.Client


class _Server(uvicorn.Server):
    def install_signal_handlers(self) -> None:  # it runs in a thread; the test process keeps its signals
        pass


@pytest.fixture(scope="session")
def live_server() -> Iterator[LiveServer]:
    port = free_port()
    settings = Settings(port=port, devices="cpu,cpu", max_body_bytes=2 * 1024 * 1024, max_image_pixels=4_000_000)
    app = create_app(settings)
    server = _Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_config=None, access_log=False))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    url = f"http://127.0.0.1:{port}"
    with httpx.Client(base_url=url, timeout=30.0) as client:
        for _ in range(300):  # bounded: at most ~30 s for the workers to load
            if server.started:
                break
            threading.Event().wait(0.1)
        assert server.started, "the service did not start"
        yield LiveServer(url, app, client)
    server.should_exit = True
    thread.join(timeout=10)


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
