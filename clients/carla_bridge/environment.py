"""One trial in CARLA as a ``clients.sim.loop.Environment``: CARLA's cameras, the simulator's truth bike.

How the rider's commands move the bike: the loop's ``Rider`` turns each recommendation into applied ``(a, δ̇)``
exactly as in ``aras sim``, and those drive the simulator's ``TruthBike`` (lean lagging the steering, clipped
commands, process noise); the Ninja, its physics off, is teleported to the truth bike's pose, lean included, every
step, and CARLA renders what its cameras see from there. The alternative, integrating ``(a, δ̇)`` into throttle,
brake and steer for CARLA's vehicle physics, would put a speed and steering controller of our own between the rider
and the bike, and CARLA's Ninja is a four-wheeled PhysX vehicle that never leans, so the lean the planner models
and the camera's roll in a turn would be lost. Teleporting keeps the plant of ``aras sim`` and changes only the
camera, which is what the CARLA runs test: perception on rendered scenes.

The frame's ``T_cw`` comes from the camera's own transform as CARLA reports it with the image, so it describes the
image even if CARLA applied a teleport a frame late. The Ninja's origin is taken to lie half a wheelbase ahead of
the truth bike's reference point (the rear contact) and the cameras are attached relative to it, so the camera
sits where the simulator's mount puts it whatever the mesh's real origin; only where the mesh appears in the
frame depends on that guess.
"""

from __future__ import annotations

from types import TracebackType
from typing import Protocol

import numpy as np

from clients.carla_bridge.frames import (
    UePose,
    bgr_image,
    camera_extrinsics,
    decode_depth,
    ground_pose,
    intrinsics,
    mount_pose,
)
from clients.carla_bridge.props import PropChoice
from clients.carla_bridge.world import Shot
from clients.sim.bike import BikeState, TruthBike
from clients.sim.render import CameraPose, Frame
from clients.sim.scenario import CameraSpec, Trial
from service.core.dynamics import BikeParams


class Stage(Protocol):
    """The CARLA operations a trial needs (``clients.carla_bridge.world.CarlaStage``; fakes in the tests)."""

    anchor: UePose

    def spawn(self, blueprint_id: str, pose: UePose) -> object: ...

    def spawn_bike(self, pose: UePose) -> object: ...

    def spawn_cameras(self, parent: object, relative: UePose, width: int, height: int, fov_deg: float) -> None: ...

    def teleport(self, actor: object, pose: UePose) -> None: ...

    def tick(self) -> Shot: ...

    def clear(self) -> None: ...


def shot_frame(shot: Shot, anchor: UePose) -> Frame:
    """The loop's ``Frame`` of a CARLA shot: BGR image, metric depth, no instance masks (CARLA gives none here)."""
    depth = decode_depth(shot.depth, shot.width, shot.height)
    return Frame(
        image=bgr_image(shot.rgb, shot.width, shot.height),
        depth=depth,
        instances=np.zeros(depth.shape, dtype=np.int16),
        extrinsics=camera_extrinsics(shot.pose, anchor),
        intrinsics=intrinsics(shot.width, shot.height, shot.fov_deg),
    )


class CarlaEnvironment:
    """A context manager: entering spawns the trial's hazards, the Ninja and its cameras and takes the first
    frame; leaving destroys them."""

    def __init__(
        self, stage: Stage, trial: Trial, camera: CameraSpec, props: PropChoice, rng: np.random.Generator
    ) -> None:
        self.goal = trial.goal
        self.hazards = trial.world.hazards
        self.road = trial.world.road
        self.jpeg_quality = trial.appearance.jpeg_quality
        self.params = BikeParams()
        self._stage, self._trial, self._camera, self._props = stage, trial, camera, props
        self._bike = TruthBike(self.params, rng=rng)
        self._ahead = self.params.wheelbase / 2
        x, y, yaw, speed = trial.start
        self._state = BikeState(x=x, y=y, yaw=yaw, v=speed, steer=0.0, lean=0.0)

    def __enter__(self) -> CarlaEnvironment:
        anchor = self._stage.anchor
        try:
            for hazard in self.hazards:
                blueprint = self._props.blueprint(hazard.kind, hazard.water_filled)
                if blueprint is not None:
                    self._stage.spawn(blueprint, ground_pose(anchor, hazard.x, hazard.y, hazard.yaw))
            self._actor = self._stage.spawn_bike(self._bike_pose())
            camera = self._camera
            relative = mount_pose(self._trial.mount, self._ahead)
            self._stage.spawn_cameras(self._actor, relative, camera.width, camera.height, camera.fov_deg)
            self._frame = self._capture()
        except BaseException:
            self._stage.clear()
            raise
        return self

    def __exit__(
        self, kind: type[BaseException] | None, error: BaseException | None, trace: TracebackType | None
    ) -> None:
        self._stage.clear()

    def _bike_pose(self) -> UePose:
        s = self._state
        return ground_pose(self._stage.anchor, s.x, s.y, s.yaw, s.lean, self._ahead)

    def _capture(self) -> Frame:
        """Put the Ninja at the current state, let CARLA render one step, and read the cameras."""
        self._stage.teleport(self._actor, self._bike_pose())
        return shot_frame(self._stage.tick(), self._stage.anchor)

    def state(self) -> BikeState:
        return self._state

    def observe(self) -> Frame:
        return self._frame

    def camera(self) -> CameraPose:
        return self._frame.camera

    def step(self, accel: float, steer_rate: float, dt: float) -> BikeState:
        """The truth bike under the rider's applied commands, then CARLA's frame from the new pose (CARLA's clock
        advances by its own fixed step, set to the loop's ``dt``)."""
        self._state = self._bike.step(self._state, accel, steer_rate, dt)
        self._frame = self._capture()
        return self._state
