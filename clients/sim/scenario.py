"""Scenarios: JSON data files that set up a road, the bike's start and goal, hazards, and how trials vary.

Schema (every object rejects unknown fields; lengths in metres, speeds in m/s, angles as named):

* ``name``, ``description``: strings.
* ``road``: ``kind`` ("straight" or "arc"), ``length_m``, ``lane_width_m`` (3.5), ``lanes`` (2), ``shoulder_m``
  (1.0), ``radius_m`` (arc only; > 0 bends left, < 0 right).
* ``ego``: ``s_m``, ``offset_m`` (road coordinates, below), ``speed_mps``, ``speed_jitter_mps`` (0),
  ``offset_jitter_m`` (0): the start, each trial drawn uniformly within ± the jitters.
* ``goal``: ``s_m`` (ahead of the start's), ``offset_m``.
* ``hazards``: list of ``kind`` ("pothole", "puddle", "gravel", "cone", "sign"), ``s_m``, ``offset_m``,
  ``semi_x_m`` (half-length along the road), ``semi_y_m`` (half-width across it), ``yaw_rad`` (0, relative to
  the road's heading at ``s_m``), ``depth_m`` (0; potholes, the bowl's depth at its centre), ``water_filled``
  (false), ``height_m`` (0; cones and signs), ``jitter`` {``position_m`` (0): ± in s and offset, ``size_frac``
  (0): ± fraction of both half-axes}, ``outline`` ([]: an ellipse; else ``[[a_k, φ_k], …]`` for k = 2, 3, …, the
  irregular outline of clients/sim/world.py), ``rim`` (0.3; potholes: the broken rim's reach past the outline, in
  squared elliptic radius).
* ``distractors`` ([]): marks that are no hazard and hard shadows, each ``kind`` ("manhole", "patch", "tar-seam",
  "oil-stain", "arrow", "text", "tyre-marks", "shadow"), ``s_m``, ``offset_m``, ``semi_x_m``, ``semi_y_m``,
  ``yaw_rad`` (0, relative to the road's heading).
* ``trials`` (50), ``seed`` (0).
* ``camera``: ``width`` (640), ``height`` (360), ``fov_deg`` (70, horizontal), ``height_m`` (1.2), ``pitch_deg``
  (7, down), ``forward_m`` (0).

Road coordinates: ``s_m`` along the centre of lane 0 (the bike's, right-hand lane) from the road's start at the
world origin, ``offset_m`` from it, > 0 to the left; lane 1's centre is at ``lane_width_m``.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from clients.sim.render import Appearance
from clients.sim.world import VERTICAL_KINDS, Distractor, DistractorKind, Hazard, HazardKind, Road, World
from service.core.camera import CameraMount, Intrinsics

SCENARIO_DIR = Path(__file__).parent / "scenarios"
"""The scenario files shipped with the package: the paper's three and our own."""


class ScenarioError(ValueError):
    """A scenario file that cannot be used; the message names the file and the field."""


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class RoadSpec(_Strict):
    kind: Literal["straight", "arc"]
    length_m: float = Field(gt=0)
    lane_width_m: float = Field(3.5, gt=0)
    lanes: int = Field(2, ge=1)
    shoulder_m: float = Field(1.0, ge=0)
    radius_m: float | None = None

    @model_validator(mode="after")
    def _buildable(self) -> RoadSpec:
        self.road()
        return self

    def road(self) -> Road:
        return Road(**self.model_dump())


class EgoSpec(_Strict):
    s_m: float = 0.0
    offset_m: float = 0.0
    speed_mps: float = Field(ge=0)
    speed_jitter_mps: float = Field(0.0, ge=0)
    offset_jitter_m: float = Field(0.0, ge=0)


class GoalSpec(_Strict):
    s_m: float
    offset_m: float = 0.0


class JitterSpec(_Strict):
    position_m: float = Field(0.0, ge=0)
    size_frac: float = Field(0.0, ge=0, lt=1)


class _PlacedSpec(_Strict):
    """Where something lies on the road, and its half-extents along and across its own heading."""

    s_m: float
    offset_m: float
    semi_x_m: float = Field(gt=0)
    semi_y_m: float = Field(gt=0)
    yaw_rad: float = 0.0


class HazardSpec(_PlacedSpec):
    kind: HazardKind
    depth_m: float = Field(0.0, ge=0)
    water_filled: bool = False
    height_m: float = Field(0.0, ge=0)
    jitter: JitterSpec = JitterSpec()
    outline: list[tuple[float, float]] = Field(default=[], max_length=8)
    rim: float = Field(0.3, ge=0, le=1)

    @model_validator(mode="after")
    def _consistent(self) -> HazardSpec:
        if self.kind in ("cone", "sign") and self.height_m <= 0:
            raise ValueError(f"a {self.kind} needs height_m > 0")
        if self.water_filled and self.kind != "pothole":
            raise ValueError("only a pothole can be water_filled")
        if self.outline and self.kind in VERTICAL_KINDS:
            raise ValueError(f"a {self.kind} has no irregular outline")
        if sum(abs(amplitude) for amplitude, _ in self.outline) >= 0.6:
            raise ValueError("the outline's amplitudes must add up to less than 0.6, so that it stays one shape")
        return self


class DistractorSpec(_PlacedSpec):
    kind: DistractorKind

    def distractor(self, road: Road) -> Distractor:
        x, y = road.to_world(self.s_m, self.offset_m)
        heading = float(road.centerline(self.s_m)[2])
        return Distractor(self.kind, float(x), float(y), self.semi_x_m, self.semi_y_m, heading + self.yaw_rad)


class CameraSpec(_Strict):
    width: int = Field(640, gt=0)
    height: int = Field(360, gt=0)
    fov_deg: float = Field(70.0, gt=0, lt=180)
    height_m: float = Field(1.2, gt=0)
    pitch_deg: float = 7.0
    forward_m: float = 0.0


@dataclass(frozen=True)
class Trial:
    """One concrete run of a scenario: the world with its jitters applied and how it looks."""

    world: World
    start: tuple[float, float, float, float]
    """(x, y, yaw, speed)."""
    goal: tuple[float, float]
    appearance: Appearance
    intrinsics: Intrinsics
    mount: CameraMount


class Scenario(_Strict):
    name: str
    description: str = ""
    road: RoadSpec
    ego: EgoSpec
    goal: GoalSpec
    hazards: list[HazardSpec] = []
    distractors: list[DistractorSpec] = []
    trials: int = Field(50, ge=1)
    seed: int = 0
    camera: CameraSpec = CameraSpec()

    @model_validator(mode="after")
    def _goal_ahead(self) -> Scenario:
        # A trial ends where the bike passes the goal's distance along the road (clients/sim/loop.py).
        if self.goal.s_m <= self.ego.s_m:
            raise ValueError(f"goal.s_m ({self.goal.s_m:g}) must lie ahead of ego.s_m ({self.ego.s_m:g})")
        return self

    def trial(self, index: int) -> Trial:
        """Trial ``index``: the same for the same (seed, index), independent of every other trial."""
        rng = np.random.default_rng([self.seed, index])
        road = self.road.road()
        hazards = tuple(self._hazard(road, spec, rng) for spec in self.hazards)
        ego = self.ego
        s, offset = ego.s_m, ego.offset_m + rng.uniform(-1.0, 1.0) * ego.offset_jitter_m
        speed = max(ego.speed_mps + rng.uniform(-1.0, 1.0) * ego.speed_jitter_mps, 0.0)
        x, y = road.to_world(s, offset)
        heading = float(road.centerline(s)[2])
        goal_x, goal_y = road.to_world(self.goal.s_m, self.goal.offset_m)
        camera = self.camera
        return Trial(
            world=World(road, hazards, tuple(spec.distractor(road) for spec in self.distractors)),
            start=(float(x), float(y), heading, float(speed)),
            goal=(float(goal_x), float(goal_y)),
            appearance=Appearance.sample(rng),
            intrinsics=Intrinsics.from_fov(camera.width, camera.height, math.radians(camera.fov_deg)),
            mount=CameraMount(height=camera.height_m, pitch=math.radians(camera.pitch_deg), forward=camera.forward_m),
        )

    @staticmethod
    def _hazard(road: Road, spec: HazardSpec, rng: np.random.Generator) -> Hazard:
        position, size = spec.jitter.position_m, spec.jitter.size_frac
        s = spec.s_m + rng.uniform(-1.0, 1.0) * position
        offset = spec.offset_m + rng.uniform(-1.0, 1.0) * position
        scale = 1.0 + rng.uniform(-1.0, 1.0) * size
        x, y = road.to_world(s, offset)
        return Hazard(
            kind=spec.kind,
            x=float(x),
            y=float(y),
            semi_x=spec.semi_x_m * scale,
            semi_y=spec.semi_y_m * scale,
            yaw=float(road.centerline(s)[2]) + spec.yaw_rad,
            depth_m=spec.depth_m,
            water_filled=spec.water_filled,
            height_m=spec.height_m,
            outline=tuple(spec.outline),
            rim=spec.rim,
        )


def load_scenario(path: str | Path) -> Scenario:
    """Read and validate a scenario file; every failure is a ScenarioError naming the file (and field)."""
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except OSError as error:
        raise ScenarioError(f"{path}: cannot read: {error.strerror or error}") from None
    except (UnicodeDecodeError, json.JSONDecodeError) as error:
        raise ScenarioError(f"{path}: not valid JSON: {error}") from None
    try:
        return Scenario.model_validate(data)
    except ValidationError as error:
        problems = "; ".join(
            f"{'.'.join(str(part) for part in item['loc']) or '(top level)'}: {item['msg']}" for item in error.errors()
        )
        raise ScenarioError(f"{path}: {problems}") from None
