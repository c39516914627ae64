"""Scale-out, proven on loopback: two `aras serve` processes on their own ports share one real redis-server and one
(stub) VLM, as replicas behind a load balancer do. A miss on one is a hit on the other, risk maps made on one plan
on the other, a crowd of identical misses over both makes one VLM call, and a Redis outage degrades each replica to
its own memory, visibly, until Redis is back."""

from __future__ import annotations

import asyncio
import json
import os
import subprocess
import sys
import threading
import time
from collections.abc import Awaitable, Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import httpx
import numpy as np
import pytest
from fastapi import FastAPI, Request, Response

from service.bench.served import metric_sample
from service.bench.vlm_stub import MODEL, Stub, answer, stub_app
from service.core.camera import CameraMount, extrinsics_from_mount
from service.server import free_port, serving_in_thread
from service.synthetic import road_frame, road_scene
from tests.service.conftest import RedisServer, Sample, running_redis
from tests.service.test_hazard_memory_api import PAST_THE_POTHOLE_X

POTHOLE = answer({"hazards": [{"label": "pothole", "reasoning": "in my lane", "risk": 0.9}], "summary": "a pothole"})
GATE_TIMEOUT_S = 30.0
"""The longest the VLM holds an answer back: a test that never opens the gate still ends."""
START_TIMEOUT_S = 120.0
"""Starting a replica imports torch and loads a worker; on a busy 2-core machine that can take a while."""


class GatedVlm:
    """The stub VLM server behind a gate: while the gate is closed, calls arrive (and are counted) but are not
    answered, so a test can hold the one computation open until every request of a crowd is waiting on it."""

    def __init__(self) -> None:
        self.stub = Stub(url="")
        self.gate = threading.Event()
        self.gate.set()
        self.arrived = 0

    def app(self) -> FastAPI:
        app = stub_app(self.stub)

        @app.middleware("http")
        async def hold(request: Request, call_next: Callable[[Request], Awaitable[Response]]) -> Response:
            self.arrived += 1
            await asyncio.to_thread(self.gate.wait, GATE_TIMEOUT_S)
            return await call_next(request)

        return app


@dataclass
class Replica:
    url: str
    log: Path
    process: subprocess.Popen[bytes]

    def log_entries(self) -> list[dict[str, object]]:
        """The replica's JSON log lines (it logs one object a line on stderr)."""
        lines = self.log.read_text().splitlines()
        return [json.loads(line) for line in lines if line.startswith("{")]


@dataclass
class Cluster:
    redis: RedisServer
    vlm: GatedVlm
    a: Replica
    b: Replica


def start_replica(log: Path, redis_url: str, vlm_url: str) -> Replica:
    port = free_port()
    env = {name: value for name, value in os.environ.items() if not name.startswith("ARAS_")}
    env.update(
        ARAS_HOST="127.0.0.1",
        ARAS_PORT=str(port),
        ARAS_DEVICES="cpu",
        ARAS_REDIS_URL=redis_url,
        ARAS_REDIS_RETRY_S="0.2",
        ARAS_REASONER="openai",
        ARAS_OPENAI_BASE_URL=vlm_url,
        ARAS_OPENAI_MODEL=MODEL,
        ARAS_OPENAI_TIMEOUT_S="30",
        ARAS_SEGMENTER="classical",  # the frames of service/synthetic.py are drawn for the classical cues
        ARAS_REQUEST_TIMEOUT_S="30",
        ARAS_LOG_LEVEL="info",
    )
    aras = Path(sys.executable).with_name("aras")
    with log.open("wb") as log_file:
        process = subprocess.Popen([str(aras), "serve"], env=env, stdout=log_file, stderr=subprocess.STDOUT)
    return Replica(f"http://127.0.0.1:{port}", log, process)


def wait_until_ready(replica: Replica) -> None:
    deadline = time.monotonic() + START_TIMEOUT_S
    with httpx.Client(base_url=replica.url, timeout=5.0) as client:
        while True:
            if replica.process.poll() is not None:
                pytest.fail(f"aras serve exited with {replica.process.returncode}:\n{replica.log.read_text()}")
            try:
                if client.get("/readyz").status_code == 200:
                    return
            except httpx.TransportError:
                pass
            if time.monotonic() > deadline:
                pytest.fail(f"aras serve was not ready within {START_TIMEOUT_S} s:\n{replica.log.read_text()}")
            time.sleep(0.1)  # polling a starting process, bounded by the deadline above


def stop_replica(replica: Replica) -> None:
    replica.process.terminate()
    try:
        replica.process.wait(timeout=20)
    except subprocess.TimeoutExpired:
        replica.process.kill()
        replica.process.wait()


@pytest.fixture(scope="module")
def cluster(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Cluster]:
    folder = tmp_path_factory.mktemp("scaleout")
    vlm = GatedVlm()
    with running_redis(folder / "redis.log") as redis_server, serving_in_thread(vlm.app()) as vlm_url:
        replicas = [start_replica(folder / f"{name}.log", redis_server.url, vlm_url + "/v1") for name in "ab"]
        try:
            for replica in replicas:
                wait_until_ready(replica)
            yield Cluster(redis_server, vlm, *replicas)
        finally:
            for replica in replicas:
                stop_replica(replica)


@pytest.fixture
def vlm(cluster: Cluster) -> GatedVlm:
    cluster.vlm.stub.script.clear()
    cluster.vlm.stub.bodies.clear()
    cluster.vlm.gate.set()
    return cluster.vlm


def form(sample: Sample, scene_id: str) -> dict[str, object]:
    return {"files": {"image": ("frame.jpg", sample.jpeg, "image/jpeg")}, "data": {"speed": "10", "scene_id": scene_id}}


def plan_body(sample: Sample, riskmap_id: str) -> dict[str, object]:
    return {
        "state": {"x": 0.0, "y": 0.0, "yaw": 0.0, "v": 8.0, "steer": 0.0},
        "goal": {"x": 60.0, "y": 0.0},
        "intrinsics": sample.intrinsics,
        "extrinsics": sample.extrinsics,
        "riskmap_id": riskmap_id,
    }


def fallback_metrics(client: httpx.Client) -> tuple[float, float]:
    """(aras_cache_fallback, aras_cache_fallbacks_total) of one replica."""
    text = client.get("/metrics").text
    return metric_sample(text, "aras_cache_fallback"), metric_sample(text, "aras_cache_fallbacks_total")


async def scene_misses(client: httpx.AsyncClient) -> float:
    return metric_sample((await client.get("/metrics")).text, "aras_cache_total", cache="scene", result="miss")


def test_a_miss_on_one_replica_is_a_hit_on_the_other_and_risk_maps_plan_anywhere(
    cluster: Cluster, vlm: GatedVlm, sample: Sample
) -> None:
    vlm.stub.script.append(POTHOLE)
    with httpx.Client(base_url=cluster.a.url, timeout=30) as a, httpx.Client(base_url=cluster.b.url, timeout=30) as b:
        assert a.get("/readyz").json()["cache"] == b.get("/readyz").json()["cache"] == "redis"
        first = a.post("/reason", **form(sample, "shared-scene")).json()
        second = b.post("/reason", **form(sample, "shared-scene")).json()
        assert (first["cached"], second["cached"]) == (False, True)
        assert second["hazards"] == first["hazards"] and first["hazards"][0]["label"] == "pothole"

        made_on_a = a.post("/riskmap", **form(sample, "shared-scene")).json()
        assert made_on_a["reason"]["cached"] is True
        planned_on_b = b.post("/plan", json=plan_body(sample, made_on_a["riskmap_id"]))
        # Planned on A's map: its pothole turns the plan off the straight line, and its range holds the speed.
        assert planned_on_b.status_code == 200 and planned_on_b.json()["delta_dot"] != 0
        assert planned_on_b.json()["sight_limit"]["range_m"] > 0
        assert b.get(f"/riskmap/{made_on_a['riskmap_id']}.png").status_code == 200
    assert len(vlm.stub.bodies) == 1


def test_32_concurrent_misses_over_both_replicas_make_one_vlm_call(
    cluster: Cluster, vlm: GatedVlm, sample: Sample
) -> None:
    vlm.stub.script.append(POTHOLE)

    async def crowd() -> tuple[list[httpx.Response], list[float]]:
        async with (
            httpx.AsyncClient(base_url=cluster.a.url, timeout=60) as a,
            httpx.AsyncClient(base_url=cluster.b.url, timeout=60) as b,
        ):
            replicas = [a, b]
            misses_before = [await scene_misses(client) for client in replicas]
            arrived_before = vlm.arrived
            vlm.gate.clear()
            try:
                requests = [
                    asyncio.create_task(client.post("/reason", **form(sample, "crowd-scene")))
                    for client in replicas * 16
                ]
                # Hold the one VLM call open until all 32 have missed (each then waits on a computation).
                deadline = time.monotonic() + 60.0
                while True:
                    misses = [await scene_misses(c) - before for c, before in zip(replicas, misses_before)]
                    if sum(misses) == 32 and vlm.arrived - arrived_before == 1:
                        break
                    assert time.monotonic() < deadline, f"misses {misses}, VLM calls {vlm.arrived - arrived_before}"
                    await asyncio.sleep(0.02)
            finally:
                vlm.gate.set()
            return list(await asyncio.gather(*requests)), misses

    answers, misses = asyncio.run(crowd())
    assert misses == [16, 16]  # the crowd really was spread over both replicas
    assert [response.status_code for response in answers] == [200] * 32
    bodies = [response.json() for response in answers]
    assert all(not body["cached"] and not body["degraded"] for body in bodies)
    assert {json.dumps(body["hazards"]) for body in bodies} == {json.dumps(bodies[0]["hazards"])}
    assert len(vlm.stub.bodies) == 1  # one backend call for the 32


def test_a_redis_outage_degrades_to_memory_visibly_and_recovery_is_picked_up(
    cluster: Cluster, vlm: GatedVlm, sample: Sample
) -> None:
    vlm.stub.script.extend([POTHOLE, POTHOLE, POTHOLE])
    with httpx.Client(base_url=cluster.a.url, timeout=30) as a, httpx.Client(base_url=cluster.b.url, timeout=30) as b:
        cluster.redis.kill()

        # Requests keep succeeding, cached in each replica's own memory.
        first = a.post("/reason", **form(sample, "outage-scene"))
        again = a.post("/reason", **form(sample, "outage-scene"))
        assert (first.status_code, again.status_code) == (200, 200)
        assert (first.json()["cached"], again.json()["cached"]) == (False, True)
        riskmap_id = a.post("/riskmap", **form(sample, "outage-scene")).json()["riskmap_id"]
        assert a.post("/plan", json=plan_body(sample, riskmap_id)).status_code == 200
        # Nothing is shared while Redis is away: B computes its own answer, and A's risk map is A's alone.
        assert b.post("/reason", **form(sample, "outage-scene")).json()["cached"] is False
        assert b.post("/plan", json=plan_body(sample, riskmap_id)).status_code == 404

        # Visible: /readyz (still 200: the replica serves), a metric, and one warning in the log.
        for replica in (a, b):
            ready = replica.get("/readyz")
            assert ready.status_code == 200
            assert ready.json()["cache"] == "memory (fallback: redis unreachable)"
            assert fallback_metrics(replica) == (1.0, 1.0)
        lost = [e for e in cluster.a.log_entries() if e["logger"] == "service.cache.fallback"]
        assert [entry["level"] for entry in lost] == ["warning"]
        assert f"redis at redis://127.0.0.1:{cluster.redis.port}/0" in str(lost[0]["message"])

        cluster.redis.start()  # the same port, empty
        deadline = time.monotonic() + 30.0
        while {replica.get("/readyz").json()["cache"] for replica in (a, b)} != {"redis"}:
            assert time.monotonic() < deadline, "the replicas did not take Redis back"
            time.sleep(0.1)  # polling the replicas' recovery, bounded by the deadline above
        assert fallback_metrics(a) == fallback_metrics(b) == (0.0, 1.0)
        back = [e for e in cluster.a.log_entries() if e["logger"] == "service.cache.fallback"][1:]
        assert [entry["level"] for entry in back] == ["info"]

        # Shared again.
        assert a.post("/reason", **form(sample, "after-outage")).json()["cached"] is False
        assert b.post("/reason", **form(sample, "after-outage")).json()["cached"] is True
    assert len(vlm.stub.bodies) == 3  # A and B during the outage, A after it


def test_a_stream_memory_is_shared_by_replicas_on_one_redis(cluster: Cluster, vlm: GatedVlm, sample: Sample) -> None:
    vlm.stub.script.append(POTHOLE)
    past = PAST_THE_POTHOLE_X
    pose = {
        x: json.dumps(np.asarray(extrinsics_from_mount(CameraMount(), x, 0.0, 0.0).matrix).tolist()) for x in (0, past)
    }
    fields = {"speed": "8", "png": "false", "stream_id": "shared-bike", **sample.intrinsics}
    empty = cv2.imencode(".jpg", road_frame(road_scene([])))[1].tobytes()
    with httpx.Client(base_url=cluster.a.url, timeout=30) as a, httpx.Client(base_url=cluster.b.url, timeout=30) as b:
        seen_on_a = a.post("/riskmap", files=form(sample, "mem-1")["files"], data=fields | {"extrinsics": pose[0]})
        assert seen_on_a.status_code == 200 and seen_on_a.json()["memory"]["frames"] == 1
        later = {"files": {"image": ("frame.jpg", empty, "image/jpeg")}}
        on_b = b.post("/riskmap", **later, data=fields | {"extrinsics": pose[past]}).json()
        assert on_b["memory"]["frames"] == 2  # B fused into what A remembered
        forgetful = b.post("/riskmap", **later, data={k: v for k, v in fields.items() if k != "stream_id"}).json()
        body = plan_body(sample, on_b["riskmap_id"]) | {"extrinsics": json.loads(pose[past])}
        body["state"] = body["state"] | {"x": past}
        remembered = a.post("/plan", json=body).json()["terms"]["risk"]
        blind = a.post("/plan", json=body | {"riskmap_id": forgetful["riskmap_id"]}).json()["terms"]["risk"]
        assert remembered > blind + 0.01
