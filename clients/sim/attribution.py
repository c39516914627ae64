"""Failure attribution: why a trial touched a hazard, from what its risk maps showed and when.

Every ``SIGHTING_EVERY``-th risk map of a trial, the loop asks for the map itself and notes, per ground-truth
hazard, whether the frame saw it (``MIN_PIXELS`` or more of its pixels) and whether the map marked it: at least
``COVER_SHARE`` of its pixels cost more than nothing (``Sighting``). A failed trial is then classified by the first
hazard it touched:

* ``perception-miss``: that hazard was never on a risk map before the contact;
* ``late``: it first appeared less than ``LATE_S`` of travel ahead (its distance then under ``LATE_S`` × speed);
* ``planning``: it was on the map in time and was touched all the same;
* ``no-map``: the method uses no risk map (plain DWA), so perception had no part in it;
* ``unknown``: no frame's ground truth ever showed the hazard, as in a world without instance masks (CARLA here).

Distances are along the road, from the bike's front to the hazard's nearest reach (``ahead_m``): what a rider
would call "how far ahead". A hazard's detection range is that distance when it was first mapped.
"""

from __future__ import annotations

import statistics
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from clients.sim.world import Hazard, Road, truth_label
from service.core.dynamics import BikeParams

SIGHTING_EVERY = 4
"""One risk map in this many is looked at: 5 a second at 20 Hz, fine enough against a one-second threshold."""
MIN_PIXELS = 20
COVER_SHARE = 0.25
LATE_S = 1.0
CAUSES = ("perception-miss", "late", "planning", "no-map", "unknown")


@dataclass(frozen=True)
class Sighting:
    """What one risk map showed of the world's hazards, and where the bike was when its frame was taken."""

    t: float
    x: float
    y: float
    speed: float
    visible: tuple[bool, ...]
    mapped: tuple[bool, ...]


def map_coverage(cost: np.ndarray, instances: np.ndarray, count: int) -> tuple[tuple[bool, ...], tuple[bool, ...]]:
    """Per hazard 1…count of the instance image: (seen in the frame, marked on the cost map)."""
    ids = instances.ravel().astype(np.intp)
    pixels = np.bincount(ids, minlength=count + 1)[1 : count + 1]
    covered = np.bincount(ids, weights=(cost.ravel() > 0), minlength=count + 1)[1 : count + 1]
    visible = pixels >= MIN_PIXELS
    mapped = visible & (covered >= COVER_SHARE * pixels)
    return tuple(bool(v) for v in visible), tuple(bool(m) for m in mapped)


def ahead_m(road: Road, hazard: Hazard, x: float, y: float, bike: BikeParams) -> float:
    """Along the road, from the front of a bike at ``(x, y)`` to the hazard's nearest reach."""
    front = bike.length - bike.rear_overhang
    return float(road.arc_length(hazard.x, hazard.y) - road.arc_length(x, y)) - front - hazard.reach_m


@dataclass(frozen=True)
class Attribution:
    cause: str | None
    """One of ``CAUSES`` for a failed trial; None for a trial that touched nothing."""
    hazard: int | None
    """The index of the first hazard touched."""
    first_mapped_m: tuple[float | None, ...]
    """Per hazard: how far ahead it was when first mapped (None if never)."""


def attribute(
    road: Road,
    hazards: Sequence[Hazard],
    sightings: Sequence[Sighting],
    first_contact_t: Sequence[float | None],
    uses_map: bool,
    bike: BikeParams,
) -> Attribution:
    """Classify a trial (module docstring) from its sightings and each hazard's first contact time (None: never
    touched)."""
    first_mapped: list[float | None] = []
    mapped_at: list[Sighting | None] = []
    for index, hazard in enumerate(hazards):
        sighting = next((s for s in sightings if s.mapped[index]), None)
        mapped_at.append(sighting)
        first_mapped.append(None if sighting is None else ahead_m(road, hazard, sighting.x, sighting.y, bike))
    touched = [(t, index) for index, t in enumerate(first_contact_t) if t is not None]
    if not touched:
        return Attribution(None, None, tuple(first_mapped))
    contact_t, index = min(touched)
    sighting, distance = mapped_at[index], first_mapped[index]
    if not uses_map:
        cause = "no-map"
    elif not any(s.visible[index] for s in sightings):
        cause = "unknown"
    elif sighting is None or sighting.t >= contact_t or distance is None:
        cause = "perception-miss"
    elif distance < LATE_S * sighting.speed:
        cause = "late"
    else:
        cause = "planning"
    return Attribution(cause, index, tuple(first_mapped))


def summarize(attributions: Sequence[Attribution], hazards: Sequence[Sequence[Hazard]]) -> dict[str, object]:
    """Across trials: the count of each failure cause, and per hazard label the median detection range (over the
    hazards of that label that were mapped) and the share of them ever mapped."""
    causes = Counter(a.cause for a in attributions if a.cause is not None)
    ranges: dict[str, list[float]] = {}
    seen: dict[str, list[bool]] = {}
    for attribution, world in zip(attributions, hazards):
        for hazard, distance in zip(world, attribution.first_mapped_m):
            label = truth_label(hazard)
            seen.setdefault(label, []).append(distance is not None)
            if distance is not None:
                ranges.setdefault(label, []).append(distance)
    return {
        "failure_causes": {cause: causes.get(cause, 0) for cause in CAUSES},
        "detection_range_m": {label: statistics.median(ranges[label]) if label in ranges else None for label in seen},
        "mapped_rate": {label: statistics.fmean(flags) for label, flags in seen.items()},
    }
