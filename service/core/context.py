"""The contextual term between reasoner answers: how much an answer still counts as it ages, and how the risk it
gave is carried to the rider's current speed and lean without asking the reasoner again.

A reasoner (a VLM: seconds a call) is asked once per scene, in the state the bike was in then; the risk map is
made every frame. Two rules bridge the gap.

* **Fading.** An answer ``age`` seconds old counts fully while it is fresh (``age ≤ fresh``, about a scene's
  length), then ``0.5 ** ((age − fresh) / half_life)``, and nothing past ``max_age``: the road it described is
  behind the bike. The weight multiplies the contextual factor α_vlm·c_vlm only; the
  area, confidence and depth factors are measured on every frame and never fade.
* **State.** The risk a hazard was given at speed ``v0`` and lean ``φ0`` is shifted by the change of the state
  term the embedded rules use (service/backends/heuristic.py): impact hazards (potholes, cones, bumps) by
  ``0.30·(f_v(v) − f_v(v0))`` with ``f_v(v) = min(v / 20 m/s, 1)``, grip hazards (water, gravel, sand, oil...)
  by ``0.40·(f_φ(φ) − f_φ(φ0))`` with ``f_φ(φ) = min(|φ| / 45°, 1)``, clamped to [0, 1]; other labels keep their
  risk. A hole met faster hits harder; water met leaned over costs more grip.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

FULL_SPEED_MPS = 20.0
FULL_LEAN_RAD = math.radians(45.0)
IMPACT_GAIN = 0.30
GRIP_GAIN = 0.40
_IMPACT_WORDS = ("pothole", "hole", "cone", "bump", "crack", "debris", "rock", "sign", "roadwork", "obstacle")
_GRIP_WORDS = ("puddle", "water", "gravel", "sand", "oil", "mud", "wet", "ice", "leaves", "diesel", "paint")


@dataclass(frozen=True)
class Fading:
    fresh_s: float = 2.0
    """An answer this young describes the road the bike is on: the simulator's scenes last 2 s."""
    half_life_s: float = 10.0
    """A rider passes a scene in seconds; an answer 10 s old counts half."""
    max_age_s: float = 30.0
    """Past this an answer counts nothing: at 8 m/s the bike is 240 m on."""

    def __post_init__(self) -> None:
        if not (self.fresh_s >= 0 and self.half_life_s > 0 and self.max_age_s > 0):
            raise ValueError("fresh_s must be >= 0, half_life_s and max_age_s positive")

    def weight(self, age_s: float) -> float:
        """The share of the contextual term an answer ``age_s`` seconds old keeps (a negative age, from clocks
        that disagree across replicas, counts as 0)."""
        if not math.isfinite(age_s) or age_s > self.max_age_s:
            return 0.0
        return 0.5 ** (max(age_s - self.fresh_s, 0.0) / self.half_life_s)


def _kind(label: str) -> str | None:
    text = label.lower()
    if any(word in text for word in _GRIP_WORDS):
        return "grip"
    if any(word in text for word in _IMPACT_WORDS):
        return "impact"
    return None


def in_state(label: str, risk: float, asked: tuple[float, float], now: tuple[float, float]) -> float:
    """The risk ``label`` was given in state ``asked`` = (speed, lean), carried to state ``now`` (module
    docstring)."""
    kind = _kind(label)
    if kind == "impact":
        shift = IMPACT_GAIN * (_speed_term(now[0]) - _speed_term(asked[0]))
    elif kind == "grip":
        shift = GRIP_GAIN * (_lean_term(now[1]) - _lean_term(asked[1]))
    else:
        shift = 0.0
    return min(max(risk + shift, 0.0), 1.0)


def _speed_term(speed: float) -> float:
    return min(max(speed, 0.0) / FULL_SPEED_MPS, 1.0)


def _lean_term(lean: float) -> float:
    return min(abs(lean) / FULL_LEAN_RAD, 1.0)
