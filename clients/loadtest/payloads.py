"""Realistic request bodies: camera frames, depth and bike states rendered by the simulator, encoded by the closed
loop's own body builders (``clients.sim.loop``), and the order in which each endpoint's traffic uses them."""

from __future__ import annotations

import math
import uuid
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from clients.loadtest import Endpoint
from clients.sim.bike import BikeState
from clients.sim.loop import plan_body, riskmap_fields, riskmap_files
from clients.sim.render import Renderer
from clients.sim.scenario import load_scenario

DEFAULT_SCENARIO = Path(__file__).resolve().parent.parent / "sim" / "scenarios" / "paper-1-small-pothole-in-lane.json"
MIX_CYCLE = ("reason", *(("riskmap", "plan") * 20))
"""The closed loop per scene: one /reason, then a /riskmap and a /plan per control step (1 : 20 : 20)."""
SHOT_SPACING_M = 2.0
"""Distance between consecutive shots along the road, so frames differ as they do from a moving bike."""
REASON_FIELDS = ("speed", "lean")
"""The /riskmap form fields /reason takes too (besides the scene id)."""


@dataclass(frozen=True)
class LoadRequest:
    endpoint: str
    """What the report files it under: reason, riskmap, plan (or livez in the benchmarks)."""
    method: str
    path: str
    files: dict[str, tuple[str, bytes, str]] | None = None
    data: dict[str, str] | None = None
    json: dict[str, Any] | None = None


RequestSource = Callable[[int], LoadRequest]
"""The request to send as the index-th arrival of a run."""


@dataclass(frozen=True)
class Shot:
    """One rendered frame, encoded once: its /riskmap uploads and form fields (scene id left to the request), and
    the /plan body of the bike that took it (riskmap id left to the request)."""

    files: dict[str, tuple[str, bytes, str]]
    fields: dict[str, str]
    plan: dict[str, object]


def render_shots(count: int = 16, scenario_path: str | Path = DEFAULT_SCENARIO, seed: int = 0) -> list[Shot]:
    """``count`` frames of a scenario: shot i from trial i (its own appearance and jitter), ``i`` x 2 m (mod 40 m)
    down the road from the trial's start, with the trial's sensor noise and JPEG quality."""
    scenario = load_scenario(scenario_path)
    shots = []
    for index in range(count):
        trial = scenario.trial(index)
        x0, y0, yaw, speed = trial.start
        ahead = (index * SHOT_SPACING_M) % 40.0
        state = BikeState(x0 + ahead * math.cos(yaw), y0 + ahead * math.sin(yaw), yaw, speed, 0.0, 0.0)
        rng = np.random.default_rng([seed, index])
        renderer = Renderer(trial.intrinsics, trial.mount)
        frame = renderer.render(trial.world, trial.appearance, state.x, state.y, state.yaw, state.lean, rng)
        shots.append(
            Shot(
                files=riskmap_files(frame, trial.appearance.jpeg_quality),
                fields=riskmap_fields(frame, state, "full", ""),
                plan=plan_body(state, trial.goal, frame.camera, None, max(speed, 1.0)),
            )
        )
    return shots


class Payloads:
    """Request builders over a fixed set of shots. ``tag`` prefixes every scene id, so a fresh tag starts with a
    cold scene cache even against a server that has seen an earlier run."""

    def __init__(self, shots: Sequence[Shot], tag: str | None = None) -> None:
        if not shots:
            raise ValueError("at least one shot is needed")
        self.shots = list(shots)
        self.tag = tag or uuid.uuid4().hex[:8]

    def shot(self, index: int) -> Shot:
        return self.shots[index % len(self.shots)]

    def scene_id(self, scene: int) -> str:
        return f"load-{self.tag}-{scene}"

    def reason(self, index: int, scene_id: str | None) -> LoadRequest:
        """Without a scene id the service matches the frame by its perceptual hash."""
        shot = self.shot(index)
        data = {name: shot.fields[name] for name in REASON_FIELDS} | (
            {} if scene_id is None else {"scene_id": scene_id}
        )
        return LoadRequest("reason", "POST", "/reason", files={"image": shot.files["image"]}, data=data)

    def riskmap(self, index: int, scene_id: str) -> LoadRequest:
        shot = self.shot(index)
        return LoadRequest("riskmap", "POST", "/riskmap", files=shot.files, data=shot.fields | {"scene_id": scene_id})

    def plan(self, index: int, riskmap_id: str | None) -> LoadRequest:
        """A /plan for shot ``index``'s bike in its camera; ``riskmap_id`` should be the map of that shot."""
        body = self.shot(index).plan
        return LoadRequest(
            "plan", "POST", "/plan", json=body if riskmap_id is None else body | {"riskmap_id": riskmap_id}
        )


def request_source(
    endpoint: Endpoint, payloads: Payloads, riskmap_ids: Sequence[str], scene_every: int = 20
) -> RequestSource:
    """The index-th request of a run on ``endpoint``. Scene ids change every ``scene_every`` requests (reason,
    riskmap) or every mix cycle, as the closed loop's do; /plan uses ``riskmap_ids[i]``, the map of shot ``i``,
    obtained before the run (an open loop cannot wait for a map made during it)."""
    if endpoint in ("plan", "mix") and len(riskmap_ids) != len(payloads.shots):
        raise ValueError(f"{endpoint} needs one riskmap id per shot ({len(payloads.shots)}), got {len(riskmap_ids)}")

    def plan(index: int) -> LoadRequest:
        return payloads.plan(index, riskmap_ids[index % len(riskmap_ids)])

    def mix(index: int) -> LoadRequest:
        cycle, position = divmod(index, len(MIX_CYCLE))
        kind, scene = MIX_CYCLE[position], payloads.scene_id(cycle)
        if kind == "plan":
            return plan(index)
        return payloads.reason(index, scene) if kind == "reason" else payloads.riskmap(index, scene)

    sources: dict[str, RequestSource] = {
        "reason": lambda index: payloads.reason(index, payloads.scene_id(index // scene_every)),
        "riskmap": lambda index: payloads.riskmap(index, payloads.scene_id(index // scene_every)),
        "plan": plan,
        "mix": mix,
    }
    return sources[endpoint]
