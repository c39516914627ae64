"""Time is real: when a recommendation reaches the rider, given how long the service took to make it.

The closed loop is a two-stage pipeline in simulated time. A control cycle starts at a control tick: the client
captures the frame and the state, sends /riskmap, and sends /plan on that map once the map is back (and the plan
channel is free). The recommendation takes effect when the plan is back, rounded up to the control grid; until
then the rider follows the previous one. The next cycle starts at the first tick at which the map channel is
free (pipelined: the next frame's map is made while this plan is made) or the whole cycle is done (sequential).
The world advances on every tick meanwhile: a slow answer is charged to the bike, metres travelled blind.

``LatencyMode`` says where the round trips come from: ``measured`` (the wall-clock times of the HTTP requests),
``fixed:MS`` (every /riskmap and /plan round trip counts MS milliseconds: reproducible runs and tests) or
``none`` (nothing is charged: the world waits for the service, as before issue 27)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np

TIME_EPS_S = 1e-9
"""Slack so a time that is a whole number of ticks is not rounded up to the next one by float error."""


@dataclass(frozen=True)
class LatencyMode:
    kind: Literal["measured", "fixed", "none"] = "measured"
    fixed_ms: float = 0.0
    """Every round trip's milliseconds, for ``fixed``."""

    @classmethod
    def parse(cls, text: str) -> LatencyMode:
        """``measured``, ``none`` or ``fixed:MS`` (MS ≥ 0 milliseconds); ValueError otherwise."""
        if text in ("measured", "none"):
            return cls(text)  # type: ignore[arg-type]
        name, _, value = text.partition(":")
        try:
            milliseconds = float(value)
        except ValueError:
            milliseconds = math.nan
        if name != "fixed" or not (math.isfinite(milliseconds) and milliseconds >= 0):
            raise ValueError(f"latency must be measured, none or fixed:MS with MS >= 0 milliseconds, got {text!r}")
        return cls("fixed", milliseconds)

    @property
    def charged(self) -> bool:
        return self.kind != "none"

    def __str__(self) -> str:
        return f"fixed:{self.fixed_ms:g}" if self.kind == "fixed" else self.kind

    def round_trip_s(self, measured_s: float) -> float:
        """The round trip charged for a request that took ``measured_s`` of wall-clock time."""
        return self.fixed_ms / 1e3 if self.kind == "fixed" else measured_s


def on_grid(t: float, dt: float) -> float:
    """The first control tick at or after ``t``."""
    return math.ceil(t / dt - TIME_EPS_S) * dt


@dataclass(frozen=True)
class Cycle:
    """One control cycle as charged: when its frame was captured, when its map came back, when its
    recommendation takes effect."""

    captured_s: float
    map_ready_s: float | None
    """None for a method that makes no map (plain DWA)."""
    effect_s: float


class Timeline:
    """The two channels' next free times in simulated time, and the cycles charged so far."""

    def __init__(self, dt_s: float, pipelined: bool) -> None:
        if not dt_s > 0:
            raise ValueError(f"dt_s must be positive, got {dt_s}")
        self.dt_s = dt_s
        self.pipelined = pipelined
        self._next_start_s = 0.0
        self._plan_free_s = 0.0
        self.cycles: list[Cycle] = []

    def may_start(self, t: float) -> bool:
        """Whether a new cycle may start at tick ``t`` (the client is not still waiting for the last one)."""
        return t + TIME_EPS_S >= self._next_start_s

    def charge(self, captured_s: float, map_s: float | None, plan_s: float) -> Cycle:
        """Charge a cycle started at ``captured_s`` whose /riskmap took ``map_s`` (None: no map) and /plan
        ``plan_s``; its recommendation's effect time (on the grid)."""
        if not self.may_start(captured_s):
            raise ValueError(f"a cycle cannot start at {captured_s} s: the client is busy until {self._next_start_s} s")
        map_ready = None if map_s is None else captured_s + map_s
        plan_done = max(captured_s if map_ready is None else map_ready, self._plan_free_s) + plan_s
        self._plan_free_s = plan_done
        self._next_start_s = map_ready if self.pipelined and map_ready is not None else plan_done
        cycle = Cycle(captured_s, map_ready, on_grid(plan_done, self.dt_s))
        self.cycles.append(cycle)
        return cycle


@dataclass(frozen=True)
class LatencySamples:
    """What a trial's recommendations cost in time: per cycle, frame capture → effect; per control tick, the age
    of the newest map the client holds (none for plain DWA)."""

    action_ms: tuple[float, ...] = ()
    map_age_ms: tuple[float, ...] = ()


def latency_summary(mode: LatencyMode, samples: list[LatencySamples]) -> dict[str, object]:
    """The ``latency`` object of a result: whether latency was charged, how, and the p50 / p99 action latency and
    p99 map age over every trial's samples (None where there are none)."""
    action = [value for sample in samples for value in sample.action_ms]
    age = [value for sample in samples for value in sample.map_age_ms]

    def percentile(values: list[float], q: float) -> float | None:
        return float(np.percentile(values, q)) if values else None

    return {
        "charged": mode.charged,
        "mode": str(mode),
        "action_p50_ms": percentile(action, 50),
        "action_p99_ms": percentile(action, 99),
        "map_age_p99_ms": percentile(age, 99),
    }


def charged_text(latency: dict[str, object]) -> str:
    """How a result's ``latency`` object was charged, in words."""
    return f"charged ({latency['mode']})" if latency["charged"] else "not charged (the world waits for the service)"


def action_cell(latency: dict[str, object]) -> str:
    """The action latency's ``p50/p99`` milliseconds, or ``-`` where none was charged."""
    if not latency["charged"] or latency["action_p50_ms"] is None:
        return "-"
    return f"{float(latency['action_p50_ms']):.0f}/{float(latency['action_p99_ms']):.0f}"  # type: ignore[arg-type]
