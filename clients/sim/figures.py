"""The trajectory figure of ``aras eval`` (like the paper's Fig. 6): every trial's path over the road, one colour
per method, the hazards where trial 0 drew them, on metre axes.

Drawn with OpenCV, which the package has anyway: the service's images need no plotting library for one client
figure. The road is drawn in its own coordinates, distance along it to the right and offset across it (left up),
the offset stretched ``LATERAL_STRETCH`` times so that a 0.3 m swerve is visible over a 60 m road; both axes are
ticked in metres and the stretch is written on the figure.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from clients.sim.scenario import Scenario

LATERAL_STRETCH = 3
METHOD_COLOURS = {"dwa": (200, 120, 0), "no-vlm": (0, 150, 0), "full": (0, 0, 220)}
"""BGR: plain DWA blue, without the VLM green, the full method red."""
HAZARD_COLOURS = {"pothole": (50, 50, 120), "puddle": (170, 120, 40), "gravel": (90, 140, 160), "cone": (0, 120, 255)}
HAZARD_COLOUR = (110, 110, 110)
"""Kinds without a colour of their own (signs)."""
INK, GRID, PAPER = (40, 40, 40), (215, 215, 215), (250, 250, 250)
FONT = cv2.FONT_HERSHEY_SIMPLEX
LEFT, RIGHT, TOP, BOTTOM = 64, 24, 52, 48
"""Margins, pixels: tick labels left and below, the title and legend above."""


def _tick_step(span_m: float, target_ticks: int) -> float:
    """The 1, 2 or 5 × 10ⁿ metres that cut ``span_m`` into about ``target_ticks`` parts."""
    raw = span_m / target_ticks
    power = 10.0 ** np.floor(np.log10(raw))
    return float(next(step * power for step in (1, 2, 5, 10) if step * power >= raw))


def _text(image: np.ndarray, text: str, origin: tuple[int, int], scale: float = 0.4, colour=INK) -> None:
    cv2.putText(image, text, origin, FONT, scale, colour, 1, cv2.LINE_AA)


def _centred(image: np.ndarray, text: str, centre_x: int, baseline_y: int, scale: float = 0.4, colour=INK) -> None:
    (width, _), _ = cv2.getTextSize(text, FONT, scale, 1)
    _text(image, text, (centre_x - width // 2, baseline_y), scale, colour)


def _label(kind: str, water_filled: bool) -> str:
    return "water-filled pothole" if water_filled else kind


def trajectory_figure(scenario: Scenario, entries: Sequence[dict[str, object]], path: Path, scale: int = 12) -> Path:
    """Write the figure of ``entries`` (``aras sim`` reports of ``scenario``, each with its trials' ``paths``) to
    ``path``; ``scale`` pixels per metre along the road."""
    trial = scenario.trial(0)
    road = trial.world.road
    lateral = (road.right_edge_m - road.shoulder_m, road.left_edge_m + road.shoulder_m)
    across = scale * LATERAL_STRETCH
    plot_w, plot_h = round(road.length_m * scale), round((lateral[1] - lateral[0]) * across)
    image = np.full((TOP + plot_h + BOTTOM, LEFT + plot_w + RIGHT, 3), PAPER, np.uint8)

    def pixel(s_m: np.ndarray, offset_m: np.ndarray) -> np.ndarray:
        return np.stack((LEFT + s_m * scale, TOP + (lateral[1] - offset_m) * across), axis=-1).round().astype(np.int32)

    # Grid and ticks, in metres.
    along_step = _tick_step(road.length_m, 8)
    for s_m in np.arange(0.0, road.length_m + 1e-9, along_step):
        x = int(pixel(np.array([s_m]), np.array([lateral[0]]))[0, 0])
        cv2.line(image, (x, TOP), (x, TOP + plot_h), GRID, 1)
        _centred(image, f"{s_m:g}", x, TOP + plot_h + 16)
    across_step = _tick_step(lateral[1] - lateral[0], 6)
    for offset in np.arange(np.ceil(lateral[0] / across_step) * across_step, lateral[1] + 1e-9, across_step):
        y = int(pixel(np.array([0.0]), np.array([offset]))[0, 1])
        cv2.line(image, (LEFT, y), (LEFT + plot_w, y), GRID, 1)
        _text(image, f"{offset:+g}" if offset else "0", (LEFT - 34, y + 4))
    cv2.rectangle(image, (LEFT, TOP), (LEFT + plot_w, TOP + plot_h), INK, 1)
    _centred(image, "distance along the road (m)", LEFT + plot_w // 2, TOP + plot_h + 36)
    _text(image, f"offset across it (m, left +; drawn {LATERAL_STRETCH}x)", (LEFT - 34, TOP - 8))

    # The road: its edges, and the lane line between the bike's lane and the next.
    s = np.linspace(0.0, road.length_m, 400)
    for offset in (road.right_edge_m, road.left_edge_m):
        cv2.polylines(image, [pixel(s, np.full_like(s, offset))], False, INK, 2, cv2.LINE_AA)
    for lane in range(1, road.lanes):
        divider = road.right_edge_m + lane * road.lane_width_m
        for start in np.arange(0.0, road.length_m, 6.0):  # 3 m dashes
            dash = np.array([start, min(start + 3.0, road.length_m)])
            cv2.polylines(image, [pixel(dash, np.full(2, divider))], False, (150, 150, 150), 1, cv2.LINE_AA)

    # Hazards, each named beside it.
    for hazard in trial.world.hazards:
        hs, ho = road.to_road(np.array([hazard.x]), np.array([hazard.y]))
        centre = tuple(int(v) for v in pixel(hs, ho)[0])
        axes = (max(2, int(hazard.semi_x * scale)), max(2, int(hazard.semi_y * across)))
        colour = HAZARD_COLOURS.get(hazard.kind, HAZARD_COLOUR)
        cv2.ellipse(image, centre, axes, 0, 0, 360, colour, -1, cv2.LINE_AA)
        _centred(image, _label(hazard.kind, hazard.water_filled), centre[0], centre[1] - axes[1] - 5, 0.38)

    # Every trial's path.
    methods = list(dict.fromkeys(str(entry["method"]) for entry in entries))
    for entry in entries:
        colour = METHOD_COLOURS.get(str(entry["method"]), INK)
        for trial_path in entry.get("paths", []):  # type: ignore[union-attr]
            ps, po = road.to_road(np.asarray(trial_path["x"]), np.asarray(trial_path["y"]))
            cv2.polylines(image, [pixel(ps, po)], False, colour, 1)  # crisp: hundreds of overlapping paths

    # Title and legend above the plot.
    _text(image, f"{scenario.name}: every trial's path", (LEFT, 18), 0.45)
    x = LEFT + plot_w
    for method in reversed(methods):
        (width, _), _ = cv2.getTextSize(method, FONT, 0.4, 1)
        x -= width + 30
        colour = METHOD_COLOURS.get(method, INK)
        cv2.line(image, (x, 14), (x + 18, 14), colour, 2, cv2.LINE_AA)
        _text(image, method, (x + 22, 18), 0.4, colour)
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), image)
    return path
