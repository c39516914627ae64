"""Training samples: the network's inputs and per-pixel class labels at its internal size, from the simulator."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from clients.sim.generate import TUNING_SEED_LIMIT, generate_scenario
from clients.sim.render import Renderer
from clients.sim.scenario import Scenario
from clients.sim.sensors import DEPTH_MODELS, sensed_depth
from clients.sim.world import Hazard, truth_label
from service.backends.base import MetricDepth
from service.backends.learned import height_above_plane
from service.backends.segnet import CLASSES, FAR_WINDOW, INPUT_SIZE, INPUT_TOP, far_box, model_labels, window_inputs
from service.core.camera import CameraMount, Intrinsics

RENDER_SCALE = 3
"""Frames are rendered at this multiple of the internal size (not the scenario camera's 640–1280 pixels, which
would cost several times more per frame) and area-downsampled like the service's frames. At 3 the far window
(``FAR_WINDOW``) is 336 × 142 pixels, downsampled to the network's 224 × 128 as a 640 × 360 camera's is."""


@dataclass(frozen=True)
class Sample:
    inputs: np.ndarray
    """(5, h, w) float32 (``segnet.window_inputs``)."""
    labels: np.ndarray
    """(h, w) uint8 class indices (``segnet.CLASSES``; ``segnet.IGNORE`` = no loss)."""


def class_map(instances: np.ndarray, hazards: tuple[Hazard, ...]) -> np.ndarray:
    """(H, W) uint8 class of every pixel of a rendered frame's instance image."""
    lookup = np.array([0, *(CLASSES.index(truth_label(hazard)) for hazard in hazards)], dtype=np.uint8)
    return lookup[instances]


def sim_samples(seed: int, count: int, size: tuple[int, int] = INPUT_SIZE) -> list[Sample]:
    """The samples of ``count`` frames of generated scenario ``seed`` (``sim_sample``, two a frame); the scenario
    is generated once."""
    if seed >= TUNING_SEED_LIMIT:
        raise ValueError(f"scenario seed {seed} is held out (train only below {TUNING_SEED_LIMIT})")
    scenario = generate_scenario(seed)
    renderer = Renderer(*_camera(scenario, size))
    return [sample for index in range(count) for sample in sim_sample(scenario, renderer, index, size)]


def _camera(scenario: Scenario, size: tuple[int, int]) -> tuple[Intrinsics, CameraMount]:
    width = size[0] * RENDER_SCALE
    height = round(width * scenario.camera.height / scenario.camera.width)
    camera = scenario.camera
    mount = CameraMount(height=camera.height_m, pitch=math.radians(camera.pitch_deg), forward=camera.forward_m)
    return Intrinsics.from_fov(width, height, math.radians(camera.fov_deg)), mount


def sim_sample(
    scenario: Scenario, renderer: Renderer, index: int, size: tuple[int, int] = INPUT_SIZE
) -> tuple[Sample, Sample]:
    """Frame ``index`` of a scenario: a random trial (layout jitter, look, lighting), a random viewpoint 2–35 m
    before one of its hazards (nearer ones likelier) (across both lanes, yawed and leaned), a random depth sensor.
    Both of its windows (``window_samples``)."""
    rng = np.random.default_rng([scenario.seed, index, 25])
    trial = scenario.trial(int(rng.integers(scenario.trials)))
    world, road = trial.world, trial.world.road
    hazard = world.hazards[int(rng.integers(len(world.hazards)))]
    hazard_s, _ = road.to_road(hazard.x, hazard.y)
    s = float(hazard_s) - (2.0 + 33.0 * float(rng.random()) ** 2)
    x, y = road.to_world(s, float(rng.uniform(-1.2, 4.6)))
    yaw = float(road.centerline(s)[2]) + float(rng.normal(0.0, 0.04))
    lean = float(np.clip(rng.normal(0.0, 0.15), -0.5, 0.5))
    frame = renderer.render(world, trial.appearance, float(x), float(y), yaw, lean, rng, True)
    # The sensor's noise follows the scenario camera's own focal length, not the smaller rendering's.
    sensor = DEPTH_MODELS[int(rng.integers(len(DEPTH_MODELS)))]
    depth = sensed_depth(sensor, frame.depth, frame.image, trial.intrinsics.fx, rng)
    metric = None if depth is None else MetricDepth(depth, frame.intrinsics)
    return window_samples(frame.image, height_above_plane(metric), class_map(frame.instances, world.hazards), size)


def window_samples(
    image: np.ndarray, height_m: np.ndarray | None, classes: np.ndarray, size: tuple[int, int] = INPUT_SIZE
) -> tuple[Sample, Sample]:
    """An (H, W, 3) BGR frame with its (H, W) height above the road plane (None: no depth) and class image, as the
    service gives it to the network (service/backends/learned.py): its input window, and its far window
    (``FAR_WINDOW``) at the larger scale."""
    rows, cols = far_box(classes.shape[:2], FAR_WINDOW)
    window, far = window_inputs(image, height_m, size, INPUT_TOP, FAR_WINDOW)
    return Sample(window, model_labels(classes, size)), Sample(far, model_labels(classes[rows, cols], size, 0.0))
