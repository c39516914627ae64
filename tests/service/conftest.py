"""A real service on a loopback port (uvicorn in a thread, two CPU workers), and sample inputs for it."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import cv2
import httpx
import pytest
from fastapi import FastAPI

from service.app import create_app
from service.server import serving_in_thread
from service.settings import Settings
from service.synthetic import Pothole, RoadScene, road_frame, road_scene

POTHOLE = Pothole(x=12.0, y=0.0, semi_x=1.0, semi_y=0.7, depth=0.08)


@dataclass
class LiveServer:
    url: str
    app: FastAPI
    client: httpx.Client


@pytest.fixture(scope="session")
def live_server() -> Iterator[LiveServer]:
    settings = Settings(devices="cpu,cpu", max_body_bytes=2 * 1024 * 1024, max_image_pixels=4_000_000)
    app = create_app(settings)
    with serving_in_thread(app) as url, httpx.Client(base_url=url, timeout=30.0) as client:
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
