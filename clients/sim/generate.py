"""Procedural scenarios (``aras scenarios generate``): random layouts in the scenario format, every one passable.

Each scenario is drawn from its own seed alone (``generate_scenario``): seed 10 042 is the same layout whatever
count or range it is asked in, and ``generate_scenarios(count, seed)`` gives the seeds ``seed … seed + count - 1``.
A draw covers:

* roads: straight, or left and right arcs of radius 40–250 m (no sharper than the speed allows at 30° of lean);
* speeds 5–20 m/s; cameras of 60–100° horizontal field of view, 0.9–1.4 m high, pitched 2–10° down, at
  640×360 to 1280×720; the renderer's appearance and lighting ranges (``Appearance.sample``, per trial);
* 1 to 4 hazards of every kind (dry and water-filled potholes, puddles, gravel, cones and signs), in either lane,
  at a lane's edge or across a whole lane, surface hazards with irregular outlines and potholes with rims of
  random width;
* 0 to 5 distractors (manhole covers, patches, tar seams, oil stains, painted arrows and text, tyre marks) and
  0 to 2 hard shadows, some of them falling across a hazard.

A draw that is not passable (``corridor``) is drawn again from the same seed's stream, so every scenario written
has a way through. The benchmark's held-out set is ``HELD_OUT_SEEDS``; tune on seeds below ``TUNING_SEED_LIMIT``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from clients.sim.scenario import JitterSpec, Scenario
from clients.sim.world import Hazard, Road
from service.core.dynamics import GRAVITY, BikeParams

HELD_OUT_SEEDS = range(10_000, 10_200)
"""The benchmark's held-out scenarios (``aras eval --benchmark``): nobody tunes on them."""
TUNING_SEED_LIMIT = 10_000
"""Tune on generated seeds below this."""
RESOLUTIONS = ((640, 360), (800, 450), (960, 540), (1280, 720))
CORRIDOR_MARGIN_M = 0.3
"""A passable scenario has a corridor the bike's width plus twice this wide, clear of every hazard, on the asphalt."""
MAX_CRUISE_LEAN = math.radians(30.0)
"""The road's bend at the scenario's speed leans the bike at most this much, leaving lean for swerving."""
_MAX_DRAWS = 200

STATION_M = 0.5
"""The corridor search's grid: stations along the road, and lateral cells across it."""
CELL_M = 0.2
_QUINTIC_PEAK_CURVATURE = 10.0 / math.sqrt(3.0)
"""A quintic lateral move of Δy over L metres (zero slope and curvature at both ends) peaks at this·Δy/L² of
curvature, and at 60·Δy/L³ of curvature change a metre (at its ends)."""
_QUINTIC_PEAK_CHANGE = 60.0


def generate_scenarios(count: int, seed: int) -> list[Scenario]:
    return [generate_scenario(seed + index) for index in range(count)]


def write_scenarios(scenarios: list[Scenario], out: Path) -> list[Path]:
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for scenario in scenarios:
        path = out / f"{scenario.name}.json"
        path.write_text(scenario.model_dump_json(indent=2, exclude_defaults=True) + "\n")
        paths.append(path)
    return paths


def generate_scenario(seed: int, bike: BikeParams = BikeParams()) -> Scenario:
    """The passable scenario of ``seed``: the first passable draw of the seed's random stream."""
    rng = np.random.default_rng([seed, 24])
    for _ in range(_MAX_DRAWS):
        scenario = _draw(rng, seed)
        if corridor(scenario, bike) is not None:
            return scenario
    raise RuntimeError(f"seed {seed}: no passable layout in {_MAX_DRAWS} draws")  # never seen; a bug if it is


def _draw(rng: np.random.Generator, seed: int) -> Scenario:
    speed = float(rng.uniform(5.0, 20.0))
    lane = 3.5
    first = max(20.0, 2.5 * speed) + float(rng.uniform(0.0, 20.0))
    span = min(3.0 * speed, 60.0)
    hazards = [
        _hazard(rng, first if index == 0 else first + float(rng.uniform(3.0, span)), lane)
        for index in range(int(rng.integers(1, 5)))
    ]
    last = max(hazard["s_m"] for hazard in hazards)
    goal_s = last + 20.0
    length = goal_s + 15.0
    road: dict[str, object] = {"kind": "straight", "length_m": round(length, 2)}
    kind = rng.choice(["straight", "left", "right"])
    if kind != "straight":
        tightest = max(40.0, speed**2 / (GRAVITY * math.tan(MAX_CRUISE_LEAN)), length / (0.9 * math.pi))
        radius = float(rng.uniform(tightest, max(tightest, 250.0)))
        road = {
            "kind": "arc",
            "length_m": round(length, 2),
            "radius_m": round(radius if kind == "left" else -radius, 1),
        }
    width, height = RESOLUTIONS[int(rng.integers(len(RESOLUTIONS)))]
    marks = _distractors(rng, hazards, length, lane)
    return Scenario.model_validate(
        {
            "name": f"generated-{seed}",
            "description": f"Generated from seed {seed}: {len(hazards)} hazard(s) on a {kind} road at "
            f"{speed:.1f} m/s, {len(marks)} distractor(s).",
            "road": road,
            "ego": {"speed_mps": round(speed, 2), "speed_jitter_mps": 0.3, "offset_jitter_m": 0.15},
            "goal": {"s_m": round(goal_s, 2)},
            "hazards": hazards,
            "distractors": marks,
            "trials": 1,
            "seed": seed,
            "camera": {
                "width": width,
                "height": height,
                "fov_deg": round(float(rng.uniform(60.0, 100.0)), 1),
                "height_m": round(float(rng.uniform(0.9, 1.4)), 3),
                "pitch_deg": round(float(rng.uniform(2.0, 10.0)), 2),
            },
        }
    )


_KINDS = ("pothole", "water-filled pothole", "puddle", "gravel", "cone", "sign")


def _outline(rng: np.random.Generator) -> list[tuple[float, float]]:
    """Harmonics k = 2…4 whose amplitudes add up to at most 0.35: a lumpy outline, still one shape."""
    amplitudes = rng.dirichlet(np.ones(3)) * rng.uniform(0.05, 0.35)
    return [(round(float(a), 3), round(float(rng.uniform(-math.pi, math.pi)), 3)) for a in amplitudes]


def _hazard(rng: np.random.Generator, s: float, lane: float) -> dict[str, object]:
    kind = str(rng.choice(_KINDS))
    where = str(rng.choice(["own lane", "other lane", "edge", "across"], p=[0.4, 0.2, 0.25, 0.15]))
    if kind in ("cone", "sign") and where == "across":
        where = "edge"
    centre = {"other lane": lane}.get(where, 0.0)
    if where == "edge":
        centre = float(rng.choice([-lane / 2, lane / 2, 1.5 * lane]))
    offset = float(centre) + float(rng.uniform(-0.4, 0.4))
    spec: dict[str, object] = {"kind": "pothole" if kind == "water-filled pothole" else kind, "s_m": round(s, 2)}
    if kind == "cone":
        radius = float(rng.uniform(0.12, 0.2))
        spec |= {"semi_x_m": radius, "semi_y_m": radius, "height_m": round(float(rng.uniform(0.45, 0.75)), 2)}
    elif kind == "sign":
        spec |= {"semi_x_m": 0.1, "semi_y_m": round(float(rng.uniform(0.3, 0.45)), 2)}
        spec["height_m"] = round(float(rng.uniform(1.0, 1.5)), 2)
    else:
        semi_x, semi_y = {
            "pothole": (rng.uniform(0.3, 1.3), rng.uniform(0.25, 0.9)),
            "water-filled pothole": (rng.uniform(0.4, 1.3), rng.uniform(0.3, 0.9)),
            "puddle": (rng.uniform(0.6, 2.0), rng.uniform(0.4, 1.2)),
            "gravel": (rng.uniform(1.0, 3.0), rng.uniform(0.5, 1.5)),
        }[kind]
        if where == "across":  # a trench or a band across the whole lane
            semi_x, semi_y = rng.uniform(0.3, 0.8), lane / 2 * rng.uniform(0.85, 1.0)
            offset = float(rng.choice([0.0, lane]))
        spec |= {"semi_x_m": round(float(semi_x), 3), "semi_y_m": round(float(semi_y), 3), "outline": _outline(rng)}
        spec["yaw_rad"] = round(float(rng.uniform(-0.4, 0.4)), 3) if where != "across" else 0.0
        if kind in ("pothole", "water-filled pothole"):
            depth = rng.uniform(0.02, 0.05) if where == "across" else rng.uniform(0.03, 0.12)
            spec |= {"depth_m": round(float(depth), 3), "rim": round(float(rng.uniform(0.1, 0.5)), 2)}
            spec["water_filled"] = kind == "water-filled pothole"
    spec["offset_m"] = round(offset, 3)
    return spec


_MARK_SIZES = {
    "manhole": ((0.3, 0.4), None),
    "patch": ((0.5, 2.5), (0.4, 1.5)),
    "tar-seam": ((1.0, 5.0), (0.02, 0.06)),
    "oil-stain": ((0.3, 1.0), (0.2, 0.7)),
    "arrow": ((1.5, 2.5), (0.3, 0.45)),
    "text": ((1.2, 2.0), (0.4, 0.6)),
    "tyre-marks": ((2.0, 8.0), (0.35, 0.5)),
}


def _distractors(
    rng: np.random.Generator, hazards: list[dict[str, object]], length: float, lane: float
) -> list[dict[str, object]]:
    marks: list[dict[str, object]] = []
    for _ in range(int(rng.integers(0, 6))):
        kind = str(rng.choice(list(_MARK_SIZES)))
        along, across = _MARK_SIZES[kind]
        semi_x = float(rng.uniform(*along))
        semi_y = semi_x if across is None else float(rng.uniform(*across))
        offset = float(rng.choice([0.0, lane])) + float(rng.uniform(-1.2, 1.2))
        yaw = float(rng.uniform(-0.3, 0.3)) if kind in ("tar-seam", "patch", "oil-stain") else 0.0
        marks.append(
            {
                "kind": kind,
                "s_m": round(float(rng.uniform(10.0, length - 5.0)), 2),
                "offset_m": round(offset, 3),
                "semi_x_m": round(semi_x, 3),
                "semi_y_m": round(semi_y, 3),
                "yaw_rad": round(yaw, 3),
            }
        )
    for _ in range(int(rng.integers(0, 3))):  # a hard shadow, often across a hazard
        target = hazards[int(rng.integers(len(hazards)))]
        s = float(target["s_m"]) + float(rng.uniform(-2.0, 2.0)) if rng.random() < 0.7 else rng.uniform(10, length)
        marks.append(
            {
                "kind": "shadow",
                "s_m": round(float(s), 2),
                "offset_m": round(float(rng.uniform(-1.0, lane)), 3),
                "semi_x_m": round(float(rng.uniform(0.3, 2.0)), 3),
                "semi_y_m": round(float(rng.uniform(0.5, 3.0)), 3),
                "yaw_rad": round(float(rng.uniform(-0.8, 0.8)), 3),
            }
        )
    return marks


@dataclass(frozen=True)
class Corridor:
    """A way through: the lateral offset (road coordinates) at each station from the start to the goal."""

    s_m: np.ndarray
    offset_m: np.ndarray


def corridor(scenario: Scenario, bike: BikeParams = BikeParams()) -> Corridor | None:
    """A corridor through the scenario's nominal layout (trial jitters aside), or None if there is none.

    Geometric, not a planner: on a grid of stations along the road (``STATION_M``) and lateral offsets
    (``CELL_M``), an offset is free where a corridor of the bike's width plus 2·``CORRIDOR_MARGIN_M`` centred
    there lies on the asphalt and clear of every hazard (exact distance to the hazard's outline). From the start,
    the bike holds its offset or moves to another by a quintic lateral profile, which must stay free all along and
    keep within the bike's limits at the scenario's speed: lean (the road's own bend counted) and lean rate. A
    move of Δy takes the shortest length L with ``5.77·|Δy| / L² ≤ κ_max`` and ``60·|Δy| / L³ ≤ dκ/ds_max``
    (``κ_max = g·tan(φ_max) / v² - |κ_road|``, ``dκ/ds_max = g·φ̇_max / v³``, near upright). The scenario is
    passable when some offset is reached at the goal's station. The speed is held throughout: a bike can always
    keep its speed, and slowing down only widens what it can do."""
    nominal = scenario.model_copy(
        update={"hazards": [h.model_copy(update={"jitter": JitterSpec()}) for h in scenario.hazards]}
    )
    world = nominal.trial(0).world
    road, hazards = world.road, world.hazards
    start_s, start_offset = scenario.ego.s_m, scenario.ego.offset_m
    speed = max(scenario.ego.speed_mps, 1.0)
    half = bike.width / 2 + CORRIDOR_MARGIN_M
    stations = np.arange(start_s, scenario.goal.s_m + STATION_M, STATION_M)
    offsets = np.arange(road.right_edge_m + half, road.left_edge_m - half + 1e-9, CELL_M)
    if offsets.size == 0:
        return None
    free = _free_cells(road, hazards, stations, offsets, half)
    road_curvature = abs(road.curvature(0.0))
    max_curvature = GRAVITY * math.tan(bike.max_lean) / speed**2 - road_curvature
    max_change = GRAVITY * bike.max_lean_rate / speed**3
    if max_curvature <= 0:
        return None
    moves = _moves(len(offsets), max_curvature, max_change)
    start = int(np.argmin(np.abs(offsets - start_offset)))
    if not free[0, start]:
        return None
    return _search(free, moves, start, stations, offsets)


@dataclass(frozen=True)
class _Move:
    cells: int
    """Lateral cells moved (signed)."""
    path: np.ndarray
    """Cells off the start at each station of the move, the start's excluded: its last is ``cells``."""


def _moves(columns: int, max_curvature: float, max_change: float) -> list[_Move]:
    moves = []
    for cells in range(-(columns - 1), columns):
        if cells == 0:
            continue
        shift = abs(cells) * CELL_M
        length = max(
            math.sqrt(_QUINTIC_PEAK_CURVATURE * shift / max_curvature),
            (_QUINTIC_PEAK_CHANGE * shift / max_change) ** (1 / 3),
        )
        steps = math.ceil(length / STATION_M)
        tau = np.arange(1, steps + 1) / steps
        profile = 10 * tau**3 - 15 * tau**4 + 6 * tau**5
        moves.append(_Move(cells, np.rint(profile * cells).astype(int)))
    return moves


def _search(
    free: np.ndarray, moves: list[_Move], start: int, stations: np.ndarray, offsets: np.ndarray
) -> Corridor | None:
    """Reachability over the grid, station by station; the corridor is traced back from the goal's station."""
    count, columns = free.shape
    came_from = np.full((count, columns), -2, dtype=np.int64)  # -2 unreached; else the flat index of the node before
    came_from[0, start] = -1
    for station in range(count - 1):
        here = np.flatnonzero(came_from[station] != -2)
        if here.size == 0:
            break
        hold = here[free[station + 1, here] & (came_from[station + 1, here] == -2)]
        came_from[station + 1, hold] = station * columns + hold
        for move in moves:
            end = station + move.path.size
            if end >= count:
                continue
            targets = here + move.cells
            inside = (targets >= 0) & (targets < columns)
            origins = here[inside]
            rows = station + 1 + np.arange(move.path.size)
            clear = free[rows[:, None], origins[None, :] + move.path[:, None]].all(axis=0)
            origins = origins[clear & (came_from[end, origins + move.cells] == -2)]
            came_from[end, origins + move.cells] = station * columns + origins
    reached = np.flatnonzero(came_from[count - 1] != -2)
    if reached.size == 0:
        return None
    trace, node = [], (count - 1) * columns + int(reached[np.argmin(np.abs(reached - start))])
    while node >= 0:
        trace.append(node)
        node = int(came_from.flat[node])
    nodes = np.array(trace[::-1])
    return Corridor(stations[nodes // columns], offsets[nodes % columns])


def _free_cells(
    road: Road, hazards: tuple[Hazard, ...], stations: np.ndarray, offsets: np.ndarray, half: float
) -> np.ndarray:
    """(stations, offsets) bool: whether a disc of radius ``half`` centred there clears every hazard."""
    s, offset = np.meshgrid(stations, offsets, indexing="ij")
    x, y = road.to_world(s, offset)
    free = np.ones(s.shape, dtype=bool)
    for hazard in hazards:
        reach = hazard.reach_m + half
        near = np.hypot(x - hazard.x, y - hazard.y) <= reach
        if not near.any():
            continue
        px, py = x[near], y[near]
        bx, by = hazard.boundary(256)
        gap = np.hypot(px[:, None] - bx[None, :], py[:, None] - by[None, :]).min(axis=1)
        blocked = (gap < half) | (hazard.radius2(px, py) <= 1.0)
        free[near] &= ~blocked
    return free
