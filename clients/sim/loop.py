"""The closed loop, over HTTP only: observe → /riskmap → /plan → rider → plant, step after step.

The loop drives any ``Environment``: the simulator's own (``SimEnvironment``: the ray-cast camera and the truth
bike) or another world with the same interface (the CARLA bridge). No method but the oracle reads ground truth:
the service gets what a real bike has — the camera image, its depth (as the depth sensor model reports it), the
camera, and the bike's own state. Ground truth (the hazards, the frames' instance masks) is used by the metrics
and the failure attribution, and by the oracle, which is a bound and not a method (``ALL_METHODS``).
"""

from __future__ import annotations

import base64
import dataclasses
import json
import math
import re
import time
import uuid
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal, Protocol

import cv2
import numpy as np

from clients.credentials import Credentials
from clients.sim.attribution import SIGHTING_EVERY, Attribution, Sighting, attribute, map_coverage
from clients.sim.bike import BikeState, TruthBike
from clients.sim.connection import Pending, ServiceConnection, Uploads
from clients.sim.latency import TIME_EPS_S, LatencyMode, LatencySamples, Timeline
from clients.sim.metrics import TrialMetrics, TrialRecord, trial_metrics
from clients.sim.render import CameraPose, Frame, Renderer
from clients.sim.rider import Rider
from clients.sim.scenario import Scenario, Trial
from clients.sim.sensors import DepthModel, sensed_depth
from clients.sim.world import Hazard, Road, truth_label
from service.core.dynamics import BikeParams
from service.imaging import encode_depth_pgm, encode_jpeg

Method = Literal["dwa", "no-vlm", "full", "oracle"]
METHODS: tuple[Method, ...] = ("dwa", "no-vlm", "full")
"""The paper's three: plain DWA, the risk map without the contextual term, and the full method."""
ALL_METHODS: tuple[Method, ...] = (*METHODS, "oracle")
"""With the oracle: the full method given the renderer's ground-truth masks through /riskmap's ``segments``, in place
of its own perception. Not a method a bike can run: the upper bound that tells perception failures from planning
failures."""
ORACLE_RISK = {
    "pothole": 0.8,
    "water-filled pothole": 0.9,
    "puddle": 0.6,
    "gravel": 0.7,
    "traffic cone": 0.6,
    "roadwork sign": 0.5,
}
"""The oracle's contextual risk c_vlm per ground-truth label: fixed, about what the embedded reasoner's rules give a
clear find of each kind; its masks come with confidence 1."""
GOAL_RADIUS_M = 2.0
"""A trial ends when the bike's reference point comes this close to the goal (the goal is reached), or when it
crosses the road at the goal's distance along it further off (missed: a bike that missed its goal rides on, it
does not turn back on the road to reach a point)."""


@dataclass(frozen=True)
class LoopSettings:
    dt_s: float = 0.05
    """The control step: 20 Hz, what the closed loop must sustain to drive a real bike."""
    riskmap_every: int = 1
    """A new risk map every k control steps; /plan runs every step on the latest one."""
    pipeline: bool = True
    """/riskmap of this step's frame is made while /plan plans this step on the latest map already made (the
    previous frame's, 50 ms older, sampled in that frame's camera), as a bike's perception and planning would run
    side by side; False: every step waits for its own frame's map before planning."""
    scene_s: float = 2.0
    """The client's notion of a scene: /reason is asked once per scene (the service caches it)."""
    max_time_s: float = 20.0
    desired_speed_mps: float | None = None
    """The planner's v_max; None keeps the trial's start speed as the speed the rider wants."""
    depth: DepthModel = "ideal"
    """What the bike's depth sensor reports (clients/sim/sensors.py): exact, a stereo pair's, or nothing."""
    credentials: Credentials = field(default_factory=Credentials)
    """The keys sent to the service (clients/credentials.py)."""
    route_lookahead_s: float = 3.0
    """On a bend, how far ahead on the route /plan's goal lies, in seconds at the bike's speed
    (``Route.steering_goal``): the planner's default horizon, so that the rollouts that follow the bend end nearest
    it."""
    latency: LatencyMode = field(default_factory=LatencyMode)
    """How the service's time is charged to the bike (clients/sim/latency.py): measured round trips by default;
    ``none``: the world waits for every answer."""
    memory: bool = True
    """Send each frame's camera pose with its /riskmap, so the trial's stream keeps a hazard memory on the ground
    (service/core/hazard_memory.py) that /plan reads where the frame has no view."""


class Environment(Protocol):
    """A world the loop can drive: it shows the camera and moves the bike by the rider's applied commands."""

    goal: tuple[float, float]
    hazards: tuple[Hazard, ...]
    """Ground truth, for the metrics and the attribution (and the oracle's labels)."""
    road: Road
    """The road, for the metrics, for where a trial ends, and for the route to the goal that a navigation unit
    would give (``Route``); the methods are not told where the asphalt ends."""
    jpeg_quality: int
    """How the camera's frames are compressed for upload."""
    params: BikeParams
    """The bike the metrics judge (its footprint and limits)."""

    def state(self) -> BikeState: ...

    def observe(self) -> Frame:
        """The camera frame at the current state."""
        ...

    def camera(self) -> CameraPose:
        """The camera at the current state, without its frame (for a method that uses no image)."""
        ...

    def step(self, accel: float, steer_rate: float, dt: float) -> BikeState:
        """Apply the rider's commands for ``dt`` seconds; the new state."""
        ...


class SimEnvironment:
    """The simulator's world: one trial of a scenario, its ray-cast camera and its truth bike."""

    def __init__(self, trial: Trial, rng: np.random.Generator, depth: DepthModel = "ideal") -> None:
        """``rng`` drives the truth bike; the camera's sensor noise has a stream of its own spawned from it, so a
        trial rides the same whether its frames are drawn or not. ``depth``: the depth sensor's model."""
        self.trial = trial
        self._depth = depth
        self._sensor_rng = rng.spawn(1)[0]
        self.goal = trial.goal
        self.hazards = trial.world.hazards
        self.road = trial.world.road
        self.jpeg_quality = trial.appearance.jpeg_quality
        self.params = BikeParams()
        self._bike = TruthBike(self.params, rng=rng)
        self._renderer = Renderer(trial.intrinsics, trial.mount)
        x, y, yaw, speed = trial.start
        # A bike that starts on a bend is already holding the turn the road asks for, as a rider arriving
        # there would be, not upright (it would run wide before it could lean in); on a straight road, upright.
        steer, lean = self._bike.steady_turn(speed, self.road.curvature(float(self.road.offset(x, y))))
        self._state = BikeState(x=x, y=y, yaw=yaw, v=speed, steer=steer, lean=lean)

    def state(self) -> BikeState:
        return self._state

    def observe(self) -> Frame:
        s = self._state
        frame = self._renderer.render(
            self.trial.world, self.trial.appearance, s.x, s.y, s.yaw, s.lean, self._sensor_rng
        )
        if self._depth == "ideal":
            return frame
        depth = sensed_depth(self._depth, frame.depth, frame.image, frame.intrinsics.fx, self._sensor_rng)
        return dataclasses.replace(frame, depth=depth)

    def camera(self) -> CameraPose:
        s = self._state
        return self._renderer.camera(s.x, s.y, s.yaw, s.lean)

    def step(self, accel: float, steer_rate: float, dt: float) -> BikeState:
        self._state = self._bike.step(self._state, accel, steer_rate, dt)
        return self._state


@dataclass(frozen=True)
class StepView:
    """One control step as the service answered it, for an observer such as the dashboard's publisher
    (clients/sim/publish.py); the loop never reads it back."""

    run: str
    """The trial's scene prefix."""
    step: int
    frame: Frame
    """The frame whose camera /plan was given: the one the risk map was made from (frames are drawn for an
    observer even when the method uses none)."""
    plan_request: dict[str, object]
    riskmap: dict[str, Any] | None
    """The /riskmap answer the plan used; None for plain DWA."""
    plan: dict[str, Any]


StepHook = Callable[[StepView], None]


@dataclass(frozen=True)
class TrialOutcome:
    metrics: TrialMetrics
    record: TrialRecord
    attribution: Attribution
    latency: LatencySamples = field(default_factory=LatencySamples)


def _number(value: float) -> str:
    """A form field's text for a number (numpy scalars print as ``np.float64(...)`` otherwise)."""
    return repr(float(value))


def riskmap_fields(
    frame: Frame,
    state: BikeState,
    mode: str,
    scene_id: str,
    with_png: bool = False,
    stream: str | None = None,
    remember: bool = False,
) -> dict[str, str]:
    """The /riskmap form fields for a frame taken in ``state``; the map is used by its id only, so the answer
    carries no PNG of it unless ``with_png`` (for a look at what it shows). ``stream`` names the bike's camera
    stream (a trial), whose latest reasoning stands in while a new scene's is pending; with ``remember`` the
    frame's camera pose goes too, and the stream keeps a hazard memory."""
    k = frame.intrinsics
    pose = np.asarray(frame.camera.extrinsics.matrix).tolist()
    return {
        "speed": _number(max(state.v, 0.0)),
        "lean": _number(state.lean),
        "scene_id": scene_id,
        "mode": mode,
        "png": "true" if with_png else "false",
        **{name: _number(getattr(k, name)) for name in ("fx", "fy", "cx", "cy")},
        **({} if stream is None else {"stream_id": stream_id(stream)}),
        **({"extrinsics": json.dumps(pose)} if remember and stream is not None else {}),
    }


def stream_id(name: str) -> str:
    """``name`` as a /riskmap ``stream_id``: at most 64 of ``[A-Za-z0-9._:-]``, its end kept (the trial index)."""
    return re.sub(r"[^A-Za-z0-9._:-]", "_", name)[-64:]


Observation = tuple[BikeState, CameraPose, Frame | None, Uploads | None]
"""A state, its camera, its frame (None where none is drawn) and the /riskmap uploads of it (None where no map is
made this step)."""


def riskmap_files(frame: Frame, jpeg_quality: int) -> Uploads:
    """The /riskmap uploads: the frame as JPEG and its depth, where the bike has a depth sensor, as a 16-bit
    millimetre PGM (uncompressed: the simulator and the service share a machine, and a PNG would cost both of them
    a few milliseconds a step)."""
    uploads = {"image": ("frame.jpg", encode_jpeg(frame.image, jpeg_quality), "image/jpeg")}
    if frame.depth is not None:
        uploads["depth"] = ("depth.pgm", encode_depth_pgm(frame.depth), "image/x-portable-graymap")
    return uploads


def oracle_request(frame: Frame, hazards: Sequence[Hazard]) -> tuple[dict[str, str], Uploads]:
    """The oracle's extra /riskmap fields: the hazards the frame shows, by their ground-truth labels and
    ``ORACLE_RISK``, and the frame's instance image as their ``segments`` (hazard i is id i + 1)."""
    counts = np.bincount(frame.instances.ravel().astype(np.intp), minlength=len(hazards) + 1)
    named = [
        {
            "label": truth_label(hazards[index - 1]),
            "risk": ORACLE_RISK[truth_label(hazards[index - 1])],
            "reasoning": "ground truth (oracle): the renderer's own mask",
            "id": index,
            "confidence": 1.0,
        }
        for index in (np.flatnonzero(counts[1:]) + 1).tolist()
    ]
    ok, png = cv2.imencode(".png", frame.instances.astype(np.uint16), [cv2.IMWRITE_PNG_COMPRESSION, 1])
    assert ok  # a uint16 image always encodes
    return {"hazards": json.dumps(named)}, {"segments": ("segments.png", png.tobytes(), "image/png")}


def sighting(answer: dict[str, Any], frame: Frame, state: BikeState, t: float, hazards: int) -> Sighting | None:
    """What a /riskmap answer that carries its PNG shows of the frame's hazards (None for one without)."""
    if answer.get("png") is None:
        return None
    cost = cv2.imdecode(np.frombuffer(base64.b64decode(answer["png"]), np.uint8), cv2.IMREAD_UNCHANGED)
    visible, mapped = map_coverage(cost, frame.instances, hazards)
    return Sighting(t, state.x, state.y, max(state.v, 0.0), visible, mapped)


ROUTE_MIN_LOOKAHEAD_M = 10.0
"""However slow the bike, the route's point /plan steers for on a bend lies at least this far ahead."""
ROUTE_AHEAD_M = 80.0
"""How far ahead /plan's ``route`` reaches: the corridor search's longest horizon."""
ROUTE_SPACING_M = 2.0
ROUTE_BEHIND_M = 2.0
"""The route starts a little behind the bike, so that the bike lies along it."""


class Route:
    """A trial's way to its goal along the road, as a navigation unit knows it: the goal's line (its offset from
    the road's reference line) and how far along the road the goal lies."""

    def __init__(self, road: Road, goal: tuple[float, float]) -> None:
        self.road, self.goal = road, goal
        self.goal_s, self.goal_offset = (float(value) for value in road.to_road(*goal))

    def steering_goal(self, state: BikeState, lookahead_s: float) -> tuple[float, float]:
        """The goal /plan is given: the trial's own on a straight road; on a bend, the point of the goal's line
        ``lookahead_s`` ahead at the bike's speed, at least ROUTE_MIN_LOOKAHEAD_M, until the goal is nearer.
        Aimed at a goal up to 75 m round a bend, the planner cut across its inside, into the other lane on a left
        bend."""
        if self.road.curvature(self.goal_offset) == 0.0:
            return self.goal
        ahead = float(self.road.arc_length(state.x, state.y)) + max(ROUTE_MIN_LOOKAHEAD_M, state.v * lookahead_s)
        if ahead >= self.goal_s:
            return self.goal
        x, y = self.road.to_world(ahead, self.goal_offset)
        return float(x), float(y)

    def ahead(self, state: BikeState) -> list[tuple[float, float]]:
        """/plan's ``route``: the goal's line along the road, from just behind the bike to ROUTE_AHEAD_M ahead or
        the goal, where the ride ends, as a navigation unit's route does: the reference the corridor search measures
        offsets from, and whose end ends its horizon."""
        here = float(self.road.arc_length(state.x, state.y))
        end = max(min(here + ROUTE_AHEAD_M, self.goal_s), here + ROUTE_SPACING_M)
        s = np.arange(here - ROUTE_BEHIND_M, end + ROUTE_SPACING_M / 2, ROUTE_SPACING_M)
        x, y = self.road.to_world(s, np.full_like(s, self.goal_offset))
        return [(float(a), float(b)) for a, b in zip(x, y)]

    def ends_trial(self, state: BikeState) -> bool:
        """Whether the trial ends in ``state``: at the goal, or across the road at its distance (GOAL_RADIUS_M)."""
        at_goal = math.hypot(state.x - self.goal[0], state.y - self.goal[1]) <= GOAL_RADIUS_M
        return at_goal or self.road.arc_length(state.x, state.y) >= self.goal_s


def plan_body(
    state: BikeState,
    goal: tuple[float, float],
    camera: CameraPose,
    riskmap_id: str | None,
    desired_speed: float,
    steer_rate: float | None = None,
    route: Sequence[tuple[float, float]] | None = None,
    stream: str | None = None,
) -> dict[str, object]:
    """The /plan JSON for ``state``, with ``camera`` (that of the frame ``riskmap_id`` was made from), the steering
    rate the rider is following (the last recommendation), if any, the route ahead (``Route.ahead``) and the name of
    the bike's stream, whose corridor the service keeps between plans."""
    k = camera.intrinsics
    body: dict[str, object] = {
        "state": {name: float(getattr(state, name)) for name in ("x", "y", "yaw", "steer", "lean")}
        | {"v": max(float(state.v), 0.0)}
        | ({} if steer_rate is None else {"steer_rate": float(steer_rate)}),
        "goal": {"x": float(goal[0]), "y": float(goal[1])},
        "intrinsics": {"fx": k.fx, "fy": k.fy, "cx": k.cx, "cy": k.cy},
        "extrinsics": np.asarray(camera.extrinsics.matrix).tolist(),
        "planner": {"desired_speed": float(desired_speed)},
    }
    if riskmap_id is not None:
        body["riskmap_id"] = riskmap_id
    if route is not None:
        body["route"] = [{"x": x, "y": y} for x, y in route]
    if stream is not None:
        body["stream_id"] = stream_id(stream)
    return body


def trial_rng(scenario: Scenario, trial_index: int) -> np.random.Generator:
    """The noise of one trial (sensor, truth bike, rider): its own stream, apart from the scenario's draws."""
    return np.random.default_rng([scenario.seed, trial_index, 1])


class ClosedLoop:
    """Drives trials with one method against the service at ``base_url``, one trial at a time. A context manager:
    leaving it closes its connections."""

    def __init__(self, base_url: str, settings: LoopSettings = LoopSettings(), on_step: StepHook | None = None) -> None:
        """``on_step`` is called after every /plan (its time counts in the trial's wall time)."""
        self.settings = settings
        self.on_step = on_step
        # Streams are this loop's own: a trial driven again (another method, another run against one service)
        # must not start with the hazards an earlier one remembered.
        self._stream_tag = uuid.uuid4().hex[:8]
        # A step's /riskmap and /plan are both in flight at once (the map of this frame while the plan of this
        # step), so each has a connection of its own.
        self._maps = ServiceConnection(base_url, headers=settings.credentials.headers())
        self._plans = ServiceConnection(base_url, headers=settings.credentials.headers())

    def __enter__(self) -> ClosedLoop:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self._maps.close()
        self._plans.close()

    def _send_riskmap(
        self,
        uploads: Uploads,
        frame: Frame,
        state: BikeState,
        method: Method,
        scene_prefix: str,
        t: float,
        hazards: Sequence[Hazard],
        with_png: bool,
    ) -> Pending:
        """The frame's /riskmap: its scene is the trial's ``scene_s``-long stretch at ``t``, its stream the trial
        (driven with this method, by this loop)."""
        mode = "no-vlm" if method == "no-vlm" else "full"
        scene_id = f"{scene_prefix}-{int(t // self.settings.scene_s)}"
        fields = riskmap_fields(
            frame, state, mode, scene_id, with_png, self._stream(scene_prefix, method), self.settings.memory
        )
        if method == "oracle":  # the one place a method is given ground truth, and why it is only a bound
            extra_fields, extra_files = oracle_request(frame, hazards)
            fields, uploads = fields | extra_fields, uploads | extra_files
        return self._maps.send_form("/riskmap", fields, uploads)

    def _stream(self, scene_prefix: str, method: Method) -> str:
        """The trial's stream, for its maps (reasoning, hazard memory) and its plans (corridor): the trial driven
        with this method by this loop."""
        return f"{scene_prefix}-{method}-{self._stream_tag}"

    def run(self, scenario: Scenario, trial_index: int, method: Method, run_id: str = "sim") -> TrialOutcome:
        """Trial ``trial_index`` of ``scenario`` in the simulator (the same trial for the same seed and index)."""
        rng = trial_rng(scenario, trial_index)
        environment = SimEnvironment(scenario.trial(trial_index), rng, self.settings.depth)
        return self.drive(environment, method, Rider(rng=rng), f"{run_id}-{scenario.name}-{trial_index}")

    def drive(self, environment: Environment, method: Method, rider: Rider, scene_prefix: str) -> TrialOutcome:
        """One trial in ``environment`` until the goal or the time limit; ``scene_prefix`` names its scenes."""
        try:
            return self._drive(environment, method, rider, scene_prefix)
        except BaseException:
            # A trial that failed between sending a step's requests and reading their answers must not leave them
            # unread: the connections would refuse the next trial's requests.
            self._maps.discard()
            self._plans.discard()
            raise

    def _drive(self, environment: Environment, method: Method, rider: Rider, scene_prefix: str) -> TrialOutcome:
        trial = _TrialLog(environment, self.settings)
        if self.settings.latency.charged:
            samples = self._drive_charged(environment, method, rider, scene_prefix, trial)
        else:
            samples = self._drive_waiting(environment, method, rider, scene_prefix, trial)
        return trial.outcome(method != "dwa", samples)

    def _drive_charged(
        self, environment: Environment, method: Method, rider: Rider, scene_prefix: str, trial: _TrialLog
    ) -> LatencySamples:
        """The world advances on every tick; a cycle starts when the client is free (clients/sim/latency.py), its
        requests are made one after the other, each timed alone, and its recommendation is queued for when it
        would have arrived."""
        settings = self.settings
        latency = settings.latency
        timeline = Timeline(settings.dt_s, settings.pipeline)
        uses_maps = method != "dwa"
        riskmap: dict[str, Any] | None = None
        map_frame: Frame | None = None
        map_captured: float | None = None
        in_flight: list[tuple[float, float]] = []
        """(ready at, captured at) of the maps made and not yet back, in simulated time."""
        held_captured: float | None = None
        steer_rate: float | None = None
        action_ms: list[float] = []
        map_age_ms: list[float] = []
        cycles = 0
        state = environment.state()
        for step in range(trial.steps):
            t = step * settings.dt_s
            if timeline.may_start(t):
                makes_map = uses_maps and cycles % settings.riskmap_every == 0
                frame = environment.observe() if makes_map or self.on_step is not None else None
                map_s = None
                if makes_map:
                    assert frame is not None
                    uploads = riskmap_files(frame, environment.jpeg_quality)
                    looks = trial.maps_sent % SIGHTING_EVERY == 0
                    sent = time.perf_counter()
                    mapping = self._send_riskmap(
                        uploads, frame, state, method, scene_prefix, t, environment.hazards, looks
                    )
                    riskmap = trial.read_map(mapping, frame, state, t)
                    map_s = latency.round_trip_s(time.perf_counter() - sent)
                    map_frame, map_captured = frame, t
                cycles += 1
                shown = map_frame or frame  # /plan samples the map in the camera of the frame it was made from
                camera = shown.camera if shown is not None else environment.camera()
                riskmap_id = None if riskmap is None else str(riskmap["riskmap_id"])
                goal = trial.route.steering_goal(state, settings.route_lookahead_s)
                route = trial.route.ahead(state)
                stream = self._stream(scene_prefix, method)
                body = plan_body(state, goal, camera, riskmap_id, trial.desired, steer_rate, route, stream)
                sent = time.perf_counter()
                answer = self._plans.post_json("/plan", body)
                cycle = timeline.charge(t, map_s, latency.round_trip_s(time.perf_counter() - sent))
                if cycle.map_ready_s is not None:
                    in_flight.append((cycle.map_ready_s, t))
                accel, steer_rate = answer["a"], answer["delta_dot"]
                if self.on_step is not None:
                    assert shown is not None  # frames are drawn for an observer
                    self.on_step(StepView(scene_prefix, step, shown, body, riskmap, answer))
                rider.recommend(cycle.effect_s, accel, steer_rate)
                action_ms.append((cycle.effect_s - (t if map_captured is None else map_captured)) * 1e3)
            while in_flight and in_flight[0][0] <= t + TIME_EPS_S:
                held_captured = in_flight.pop(0)[1]
            if held_captured is not None:
                map_age_ms.append((t - held_captured) * 1e3)
            previous_yaw = state.yaw
            state = environment.step(*rider.apply(t), settings.dt_s)
            if trial.log(t, state, previous_yaw):
                break
        return LatencySamples(tuple(action_ms), tuple(map_age_ms))

    def _drive_waiting(
        self, environment: Environment, method: Method, rider: Rider, scene_prefix: str, trial: _TrialLog
    ) -> LatencySamples:
        """Latency not charged: every step waits for its answers, however long they take, and a recommendation
        counts from the step it was planned at."""
        settings = self.settings

        def maps_at(step: int) -> bool:
            return method != "dwa" and step % settings.riskmap_every == 0

        def observation(state: BikeState, step: int) -> Observation:
            # A frame is drawn where a map is made of it or an observer shows it (plain DWA uses no image).
            if not (maps_at(step) or self.on_step is not None):
                return state, environment.camera(), None, None
            frame = environment.observe()
            uploads = riskmap_files(frame, environment.jpeg_quality) if maps_at(step) else None
            return state, frame.camera, frame, uploads

        def advance(applied: tuple[float, float], step: int) -> Observation:
            return observation(environment.step(*applied, settings.dt_s), step)

        riskmap: dict[str, Any] | None = None
        map_frame: Frame | None = None
        map_t: float | None = None
        steer_rate: float | None = None
        action_ms: list[float] = []
        state, camera, frame, uploads = observation(environment.state(), 0)
        for step in range(trial.steps):
            t = step * settings.dt_s
            # A rider acts on a recommendation only after the reaction delay, so the next state and its frame do
            # not depend on this step's plan: they are made while the service works on this step's requests. The
            # random draws keep their order (the rider's, the bike's, the camera's) either way.
            applied = rider.apply(t) if rider.lags else None
            mapping = None
            if uploads is not None and frame is not None:
                looks = trial.maps_sent % SIGHTING_EVERY == 0
                mapping = self._send_riskmap(uploads, frame, state, method, scene_prefix, t, environment.hazards, looks)
                if not settings.pipeline or riskmap is None:  # the first plan waits for a map
                    riskmap, map_frame, map_t, mapping = trial.read_map(mapping, frame, state, t), frame, t, None
            # /plan samples the map in the camera of the frame the map was made from.
            planned_in = map_frame or frame
            riskmap_id = None if riskmap is None else str(riskmap["riskmap_id"])
            plan_camera = camera if planned_in is None else planned_in.camera
            goal = trial.route.steering_goal(state, settings.route_lookahead_s)
            route = trial.route.ahead(state)
            stream = self._stream(scene_prefix, method)
            body = plan_body(state, goal, plan_camera, riskmap_id, trial.desired, steer_rate, route, stream)
            planning = self._plans.send_json("/plan", body)
            upcoming = None if applied is None else advance(applied, step + 1)
            answer = planning.result()
            accel, steer_rate = answer["a"], answer["delta_dot"]
            if self.on_step is not None:
                assert planned_in is not None  # frames are drawn for an observer
                self.on_step(StepView(scene_prefix, step, planned_in, body, riskmap, answer))
            rider.recommend(t, accel, steer_rate)
            action_ms.append((t - (t if map_t is None else map_t)) * 1e3)
            if mapping is not None:  # the next step plans on this frame's map
                riskmap, map_frame, map_t = trial.read_map(mapping, frame, state, t), frame, t
            previous_yaw = state.yaw
            state, camera, frame, uploads = upcoming if upcoming is not None else advance(rider.apply(t), step + 1)
            if trial.log(t, state, previous_yaw):
                break
        return LatencySamples(tuple(action_ms))


class _TrialLog:
    """What both ways of driving a trial share: its route and wanted speed, the states ridden, the sightings of
    its maps, and the outcome they make."""

    def __init__(self, environment: Environment, settings: LoopSettings) -> None:
        self.environment = environment
        self.dt_s = settings.dt_s
        self.desired = settings.desired_speed_mps or max(environment.state().v, 1.0)
        self.route = Route(environment.road, environment.goal)
        self.steps = math.ceil(settings.max_time_s / settings.dt_s)
        self.rows: list[tuple[float, ...]] = []
        self.sightings: list[Sighting] = []
        self.maps_sent = 0
        self.started = time.perf_counter()

    def read_map(self, pending: Pending, frame: Frame, state: BikeState, t: float) -> dict[str, Any]:
        answer = pending.result()
        self.maps_sent += 1
        seen = sighting(answer, frame, state, t, len(self.environment.hazards))
        if seen is not None:
            self.sightings.append(seen)
        return answer

    def log(self, t: float, state: BikeState, previous_yaw: float) -> bool:
        """Record the state reached at ``t + dt``; whether the trial ends there."""
        yaw_rate = (state.yaw - previous_yaw) / self.dt_s
        self.rows.append(
            (t + self.dt_s, state.x, state.y, state.yaw, state.v, state.lean, state.steer, state.v * yaw_rate)
        )
        return self.route.ends_trial(state)

    def outcome(self, uses_maps: bool, latency: LatencySamples) -> TrialOutcome:
        environment = self.environment
        wall = time.perf_counter() - self.started
        columns = list(zip(*self.rows))
        record = TrialRecord(
            t=list(columns[0]),
            x=list(columns[1]),
            y=list(columns[2]),
            yaw=list(columns[3]),
            v=list(columns[4]),
            lean=list(columns[5]),
            steer=list(columns[6]),
            lateral_accel=list(columns[7]),
            goal=environment.goal,
            hazards=environment.hazards,
            road=environment.road,
            wall_time_s=wall,
            steps=len(self.rows),
        )
        metrics = trial_metrics(record, environment.params)
        attribution = attribute(
            environment.road,
            environment.hazards,
            self.sightings,
            metrics.first_contact_t_s,
            uses_maps,
            environment.params,
        )
        return TrialOutcome(metrics, record, attribution, latency)
