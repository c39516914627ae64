"""Figures like the paper's Fig. 5: the camera frame, its segmentation and the service's risk map, side by side.

The risk map is the service's own colour heat view (``GET /riskmap/{id}.png``) of a ``/riskmap`` request in mode
``full``; the segmentation is the one ``aras perception`` scores (``perception.perceive``: the configured backends
in this process), so the middle panel shows what the risk map was built from.
"""

from __future__ import annotations

import contextlib
import zlib
from collections.abc import Sequence
from pathlib import Path

import cv2
import httpx
import numpy as np

from clients.sim.bike import BikeState
from clients.sim.loop import riskmap_fields, riskmap_files
from clients.sim.perception import Backends, approach_frames, configured_backends, perceive
from clients.sim.scenario import load_scenario
from service.backends.base import Segment

TRIPTYCH_DISTANCE_M = 15.0
"""Metres of road before the first pothole: near enough for every stage to see it, far enough to steer."""
TITLES = ("camera", "segmentation", "risk map")
LABEL_COLOURS = {
    "pothole": (40, 40, 220),
    "water-filled pothole": (200, 60, 200),
    "puddle": (230, 170, 30),
    "gravel": (60, 200, 230),
    "traffic cone": (0, 140, 255),
}
"""BGR per known label; other labels get a colour derived from their name."""
_TITLE_PX = 26
_MASK_OPACITY = 0.6
_FONT = cv2.FONT_HERSHEY_SIMPLEX


def label_colour(label: str) -> tuple[int, int, int]:
    known = LABEL_COLOURS.get(label.lower())
    if known is not None:
        return known
    hue = zlib.crc32(label.lower().encode()) % 180  # stable across runs, unlike hash()
    b, g, r = cv2.cvtColor(np.uint8([[[hue, 200, 230]]]), cv2.COLOR_HSV2BGR)[0, 0]
    return int(b), int(g), int(r)


def _segmentation_panel(frame_bgr: np.ndarray, segments: Sequence[Segment]) -> np.ndarray:
    """The frame with each segment tinted in its label's colour and a legend of the labels shown."""
    panel = frame_bgr.copy()
    labels = list(dict.fromkeys(segment.label for segment in segments))
    for segment in segments:
        colour = np.array(label_colour(segment.label), dtype=np.float32)
        tinted = frame_bgr[segment.mask] * (1.0 - _MASK_OPACITY) + colour * _MASK_OPACITY
        panel[segment.mask] = np.rint(tinted).astype(np.uint8)
    if labels:
        text_width = max(cv2.getTextSize(label, _FONT, 0.45, 1)[0][0] for label in labels)
        cv2.rectangle(panel, (4, 4), (36 + text_width, 10 + 18 * len(labels)), (40, 40, 40), -1)
    for row, label in enumerate(labels):
        top = 8 + 18 * row
        cv2.rectangle(panel, (8, top), (22, top + 12), label_colour(label), -1)
        cv2.putText(panel, label, (28, top + 11), _FONT, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
    return panel


def _titled(panel: np.ndarray, title: str) -> np.ndarray:
    strip = np.full((_TITLE_PX, panel.shape[1], 3), 255, np.uint8)
    cv2.putText(strip, title, (8, _TITLE_PX - 8), _FONT, 0.55, (0, 0, 0), 1, cv2.LINE_AA)
    return np.vstack((strip, panel))


def triptych(frame_bgr: np.ndarray, segments: Sequence[Segment], heat_bgr: np.ndarray) -> np.ndarray:
    """Camera | segmentation | risk map, each the frame's size under a title strip (the heat view is resized to
    the frame if it differs)."""
    height, width = frame_bgr.shape[:2]
    if heat_bgr.shape[:2] != (height, width):
        heat_bgr = cv2.resize(heat_bgr, (width, height), interpolation=cv2.INTER_AREA)
    panels = (frame_bgr, _segmentation_panel(frame_bgr, segments), heat_bgr)
    return np.hstack([_titled(panel, title) for panel, title in zip(panels, TITLES)])


def _heat_view(client: httpx.Client, riskmap_id: str) -> np.ndarray:
    response = client.get(f"/riskmap/{riskmap_id}.png")
    response.raise_for_status()
    return cv2.imdecode(np.frombuffer(response.content, np.uint8), cv2.IMREAD_COLOR)


def write_triptychs(
    scenario_paths: Sequence[str | Path], out_dir: Path, client: httpx.Client, backends: Backends | None = None
) -> list[Path]:
    """``triptych-<scenario>.png`` per scenario with hazards: trial 0, ``TRIPTYCH_DISTANCE_M`` before its first
    pothole (else its first hazard), the risk map from the service at ``client``'s base URL; ``backends`` default
    to the configured ones."""
    written = []
    with contextlib.ExitStack() as stack:
        backends = backends or stack.enter_context(configured_backends())
        for path in scenario_paths:
            scenario = load_scenario(path)
            trial = scenario.trial(0)
            kinds = ("pothole",) if any(hazard.kind == "pothole" for hazard in trial.world.hazards) else None
            view = next(approach_frames(scenario, 0, (TRIPTYCH_DISTANCE_M,), kinds), None)
            if view is None:
                continue
            viewpoint, frame = view
            speed = trial.start[3]
            state = BikeState(x=viewpoint.x, y=viewpoint.y, yaw=viewpoint.yaw, v=speed, steer=0.0, lean=0.0)
            response = client.post(
                "/riskmap",
                files=riskmap_files(frame, trial.appearance.jpeg_quality),
                data=riskmap_fields(frame, state, "full", f"triptych-{scenario.name}"),
            )
            response.raise_for_status()
            heat = _heat_view(client, response.json()["riskmap_id"])
            image = triptych(frame.image, perceive(backends, frame, speed).segments, heat)
            out_dir.mkdir(parents=True, exist_ok=True)
            figure = out_dir / f"triptych-{scenario.name}.png"
            cv2.imwrite(str(figure), image)
            written.append(figure)
    return written
