"""/riskmap's stream memory over real HTTP: a hazard seen in one frame is read by /plan on a later frame that
no longer shows it; bad poses and streams are 4xx naming the field; unreadable memories start afresh."""

from __future__ import annotations

import asyncio
import json

import cv2
import numpy as np
import pytest

from service.cache.hazard_memories import HazardMemoryStore
from service.cache.stores import MemoryStore
from service.core.camera import CameraMount, extrinsics_from_mount
from service.core.hazard_memory import remember
from service.synthetic import road_frame, road_scene
from tests.service.conftest import LiveServer, Sample

PAST_THE_POTHOLE_X = 11.5
"""The conftest's pothole lies 11–13 m ahead of the first frame: from here it is below the lower image edge."""


def _empty_road_jpeg() -> bytes:
    return cv2.imencode(".jpg", road_frame(road_scene([])))[1].tobytes()


def _pose(x: float) -> list[list[float]]:
    return np.asarray(extrinsics_from_mount(CameraMount(), x, 0.0, 0.0).matrix).tolist()


def post_frame(server: LiveServer, sample: Sample, jpeg: bytes, **fields: str):
    data = {"speed": "8", "png": "false", **sample.intrinsics, **fields}
    return server.client.post("/riskmap", files={"image": ("frame.jpg", jpeg, "image/jpeg")}, data=data)


def plan_risk(server: LiveServer, sample: Sample, riskmap_id: str, x: float) -> float:
    body = {
        "state": {"x": x, "y": 0.0, "yaw": 0.0, "v": 6.0, "steer": 0.0},
        "goal": {"x": x + 40.0, "y": 0.0},
        "intrinsics": sample.intrinsics,
        "extrinsics": _pose(x),
        "riskmap_id": riskmap_id,
        "trajectory": False,
    }
    answer = server.client.post("/plan", json=body)
    assert answer.status_code == 200, answer.text
    return answer.json()["terms"]["risk"]


def test_a_hazard_out_of_view_is_read_from_the_stream_memory(live_server: LiveServer, sample: Sample) -> None:
    stream = {"stream_id": "memory-test-bike"}
    first = post_frame(live_server, sample, sample.jpeg, extrinsics=json.dumps(_pose(0.0)), **stream)
    assert first.status_code == 200, first.text
    assert first.json()["memory"]["frames"] == 1 and first.json()["memory"]["stream_id"] == "memory-test-bike"
    later = _empty_road_jpeg()
    pose = json.dumps(_pose(PAST_THE_POTHOLE_X))
    remembered = post_frame(live_server, sample, later, extrinsics=pose, **stream).json()
    forgetful = post_frame(live_server, sample, later).json()
    assert remembered["memory"]["frames"] == 2 and forgetful["memory"] is None
    assert remembered["hazards"] == forgetful["hazards"] == []  # the frame itself shows no hazard
    blind = plan_risk(live_server, sample, forgetful["riskmap_id"], PAST_THE_POTHOLE_X)
    # How much depends on the reasoning the session's scene cache holds for the frame; that it counts does not.
    assert plan_risk(live_server, sample, remembered["riskmap_id"], PAST_THE_POTHOLE_X) > blind + 0.01


@pytest.mark.parametrize(
    ("fields", "field"),
    [
        ({"extrinsics": json.dumps(np.eye(4).tolist())}, "stream_id"),
        ({"extrinsics": "[[1, 0, 0, 0]", "stream_id": "s"}, "extrinsics"),
        ({"extrinsics": json.dumps([[1, 0, 0], [0, 1, 0], [0, 0, 1]]), "stream_id": "s"}, "extrinsics"),
        ({"extrinsics": json.dumps((2 * np.eye(4)).tolist()), "stream_id": "s"}, "extrinsics"),
        ({"extrinsics": "[[NaN, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]", "stream_id": "s"}, "extrinsics"),
        ({"extrinsics": json.dumps([["1", 0, 0, 0]] * 4), "stream_id": "s"}, "extrinsics"),
        ({"extrinsics": json.dumps(np.eye(4).tolist()), "stream_id": "no spaces"}, "stream_id"),
    ],
)
def test_bad_poses_and_streams_are_422_naming_the_field(
    live_server: LiveServer, sample: Sample, fields: dict[str, str], field: str
) -> None:
    answer = post_frame(live_server, sample, sample.jpeg, **fields)
    assert answer.status_code == 422, answer.text
    assert answer.json()["error"]["field"] == field


def test_extrinsics_without_intrinsics_are_422(live_server: LiveServer, sample: Sample) -> None:
    data = {"speed": "8", "stream_id": "s", "extrinsics": json.dumps(np.eye(4).tolist())}
    answer = live_server.client.post("/riskmap", files={"image": ("f.jpg", sample.jpeg, "image/jpeg")}, data=data)
    assert answer.status_code == 422 and answer.json()["error"]["field"] == "fx"


def test_an_unreadable_memory_record_starts_afresh() -> None:
    store = MemoryStore()
    memories = HazardMemoryStore(store, ttl_s=30.0)

    async def scenario() -> tuple[object, object]:
        await store.set("memory:bike", b"\x00\x00\x00\x05{not json", 30.0)
        garbage = await memories.get("bike")
        frame = np.zeros((360, 640), np.float32)
        frame[300:320, 300:340] = 1.0
        K = np.array([[400.0, 0, 320], [0, 400.0, 180], [0, 0, 1]])
        await memories.put("bike", remember(None, frame, K, np.asarray(_pose(0.0))))
        return garbage, await memories.get("bike")

    garbage, kept = asyncio.run(scenario())
    assert garbage is None
    assert kept is not None and kept.frames == 1 and float(kept.grid.cost.max()) == 1.0
