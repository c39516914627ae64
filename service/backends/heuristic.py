"""The embedded default reasoner: fixed risk rules on the hazards a finder found, offline and deterministic.

It stands in for the VLM stage when no model is configured and is not a VLM: it neither reads the scene nor
reasons about it, it scores what its finder (below) finds with the rules below (all risks clipped to [0, 1]).

* pothole: 0.30 + 0.40·strength, plus 0.30·min(speed / 20 m/s, 1): a hole hits harder the faster it is met;
* puddle: 0.20 + 0.40·strength, plus 0.40·min(|lean| / 45°, 1): water costs grip, most when leaned over;
* gravel: 0.25 + 0.40·strength, plus 0.40·min(|lean| / 45°, 1): as for water;
* traffic cone: 0.30 + 0.30·strength, plus 0.20·min(speed / 20 m/s, 1): an obstacle to steer round;
* roadwork sign: as a traffic cone;
* a traffic cone or a roadwork sign marks roadwork, so it adds 0.15 to every surface hazard found with it;
* a puddle touching a pothole is also named a water-filled pothole: the larger of the two risks plus 0.15, for
  the water hides how deep the hole is.

``strength`` is the strongest cue of the kind, in [0, 1].

What the rules score comes from one of two finders. By default, the classical cues (``find_cues``: contrast,
texture, colour); these never find a sign. With the learned segmenter (``ARAS_SEGMENTER=learned``), its regions
(``segmenter_cues``): each region is a cue of its label's kind, its confidence the strength, and a water-filled
pothole is a pothole cue and a puddle cue on the same pixels, so the touch rule above names it.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np

from service.backends.base import ReasonedHazard, Reasoning, Segmenter
from service.backends.classical import cue_kinds
from service.backends.cues import Cue, cue_of, find_cues
from service.core.errors import require_finite

_NOT_A_VLM = "A fixed rule, not a VLM."
_FULL_SPEED = 20.0
"""m/s (72 km/h) at which the speed term saturates."""
_FULL_LEAN = math.radians(45.0)
"""Lean at which the traction term saturates; about the most a road tyre gives."""
_ROADWORK_BONUS = 0.15
_CONCEALED_BONUS = 0.15
_TOUCH_PX = 5
"""Gap in pixels within which a puddle counts as lying in a pothole."""


@dataclass(frozen=True)
class _Rule:
    base: float
    per_strength: float
    state_weight: float
    state: Callable[[float, float], tuple[float, str]]
    """(speed, lean) -> (saturating factor in [0, 1], how it was computed)."""
    surface: bool
    """Whether roadwork (a cone) makes it worse."""


def _speed_factor(speed: float, lean: float) -> tuple[float, str]:
    factor = min(max(speed, 0.0) / _FULL_SPEED, 1.0)
    return factor, f"min({max(speed, 0.0):.1f} m/s / {_FULL_SPEED:.0f} m/s, 1) = {factor:.2f}"


def _lean_factor(speed: float, lean: float) -> tuple[float, str]:
    factor = min(abs(lean) / _FULL_LEAN, 1.0)
    return factor, f"min({math.degrees(abs(lean)):.0f}° lean / {math.degrees(_FULL_LEAN):.0f}°, 1) = {factor:.2f}"


_RULES = {
    "pothole": _Rule(0.30, 0.40, 0.30, _speed_factor, surface=True),
    "puddle": _Rule(0.20, 0.40, 0.40, _lean_factor, surface=True),
    "gravel": _Rule(0.25, 0.40, 0.40, _lean_factor, surface=True),
    "traffic cone": _Rule(0.30, 0.30, 0.20, _speed_factor, surface=False),
    "roadwork sign": _Rule(0.30, 0.30, 0.20, _speed_factor, surface=False),
}
_ROADWORK_MARKERS = ("traffic cone", "roadwork sign")

CueFinder = Callable[[np.ndarray], list[Cue]]
"""(H, W, 3) uint8 BGR frame -> the regions the rules score."""

SEGMENTER_LABELS = ("pothole", "water-filled pothole", "puddle", "gravel", "traffic cone", "roadwork sign")
"""What ``segmenter_cues`` asks a segmenter for."""


def segmenter_cues(segmenter: Segmenter) -> CueFinder:
    """A finder of the segmenter's regions (``SEGMENTER_LABELS``, no depth: /reason has none) as cues."""

    def find(frame: np.ndarray) -> list[Cue]:
        cues = []
        for segment in segmenter.segment(frame, SEGMENTER_LABELS):
            kinds = ("roadwork sign",) if segment.label == "roadwork sign" else cue_kinds(segment.label)
            cues += [cue_of(kind, segment.mask, segment.confidence) for kind in kinds if segment.mask.any()]
        return cues

    return find


@dataclass(frozen=True)
class CueSource:
    """Where the rules' cues come from: the finder, and the words every answer names it by."""

    find: CueFinder = find_cues
    name: str = "Classical computer vision (heuristic-cv, not a VLM)"
    on_segmenter: bool = False


def learned_cue_source(segmenter: Segmenter) -> CueSource:
    name = f"heuristic-cv (fixed rules, not a VLM) on the regions of {segmenter.name}"
    return CueSource(segmenter_cues(segmenter), name, on_segmenter=True)


def rules_version(on_segmenter: bool) -> str:
    """The reasoner's prompt version: a scene reasoned on the other finder's cues is cached apart."""
    return "rules-v1+segmenter" if on_segmenter else "rules-v1"


class HeuristicReasoner:
    """Reasoner protocol on fixed rules over a CueSource's regions (the classical cues by default): not a VLM, and
    stateless."""

    model = "heuristic-cv"

    def __init__(self, cues: CueSource = CueSource()) -> None:
        self.cues = cues
        self.prompt_version = rules_version(cues.on_segmenter)

    def reason(self, frame: np.ndarray, speed: float, lean: float) -> Reasoning:
        speed = require_finite("speed", speed)
        lean = require_finite("lean", lean)
        cues = self.cues.find(frame)
        by_kind = {kind: [cue for cue in cues if cue.kind == kind] for kind in _RULES}
        roadwork = any(by_kind[kind] for kind in _ROADWORK_MARKERS)
        hazards = [_assess(kind, found, speed, lean, roadwork) for kind, found in by_kind.items() if found]
        water_filled = _water_filled(by_kind, {hazard.label: hazard.risk for hazard in hazards})
        if water_filled is not None:
            hazards.append(water_filled)
        details: dict[str, object] = {
            "cues": [
                {"kind": cue.kind, "strength": cue.strength, "area_ratio": cue.area_ratio, "centroid": cue.centroid}
                for cue in cues
            ]
        }
        return Reasoning(hazards=hazards, summary=_summary(self.cues.name, by_kind), details=details)


def _assess(kind: str, cues: list[Cue], speed: float, lean: float, roadwork: bool) -> ReasonedHazard:
    rule = _RULES[kind]
    strength = max(cue.strength for cue in cues)
    factor, factor_text = rule.state(speed, lean)
    bonus = _ROADWORK_BONUS if roadwork and rule.surface else 0.0
    raw = rule.base + rule.per_strength * strength + rule.state_weight * factor + bonus
    risk = min(max(raw, 0.0), 1.0)
    area = sum(cue.area_ratio for cue in cues)
    text = (
        f"{kind} ×{len(cues)} ({area:.1%} of the frame, strongest cue {strength:.2f}): "
        f"{rule.base:.2f} + {rule.per_strength:.2f}·{strength:.2f} + {rule.state_weight:.2f}·({factor_text})"
    )
    if bonus:
        text += f" + {bonus:.2f} for roadwork (a traffic cone or roadwork sign is in view)"
    text += f" = {raw:.2f}" + (f", clipped to {risk:.2f}" if risk != raw else "") + f". {_NOT_A_VLM}"
    return ReasonedHazard(label=kind, risk=risk, reasoning=text)


def _water_filled(by_kind: dict[str, list[Cue]], risks: dict[str, float]) -> ReasonedHazard | None:
    """A water-filled pothole, when a puddle cue touches a pothole cue."""
    if not by_kind["pothole"] or not by_kind["puddle"]:
        return None
    kernel = np.ones((2 * _TOUCH_PX + 1, 2 * _TOUCH_PX + 1), np.uint8)
    puddles = np.logical_or.reduce([cue.mask for cue in by_kind["puddle"]])
    if not any((cv2.dilate(cue.mask.astype(np.uint8), kernel) > 0)[puddles].any() for cue in by_kind["pothole"]):
        return None
    base = max(risks["pothole"], risks["puddle"])
    risk = min(base + _CONCEALED_BONUS, 1.0)
    text = (
        f"a puddle touches a pothole: max(pothole {risks['pothole']:.2f}, puddle {risks['puddle']:.2f}) + "
        f"{_CONCEALED_BONUS:.2f}, as the water hides its depth = {risk:.2f}. {_NOT_A_VLM}"
    )
    return ReasonedHazard(label="water-filled pothole", risk=risk, reasoning=text)


def _count(kind: str, number: int) -> str:
    noun = "gravel patch" if kind == "gravel" else kind
    return f"{number} {noun}" if number == 1 else f"{number} {noun}{'es' if noun.endswith('ch') else 's'}"


def _summary(source: str, by_kind: dict[str, list[Cue]]) -> str:
    counts = [_count(kind, len(found)) for kind, found in by_kind.items() if found]
    if not counts:
        return f"{source} found no hazards: the road looks clear."
    return f"{source} found {', '.join(counts)}."
