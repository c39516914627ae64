"""The corridor search run before the DWA: which way through the hazards, over a longer horizon than its 3 s.

A Frenet lattice (Werling et al., 2010; Apollo's lattice planner): stations every ``STATION_M`` along a reference
line, out to ``HORIZON_S`` at the bike's speed (clamped to ``HORIZON_M``), and lateral offsets from it every
``OFFSET_STEP_M`` within ``±OFFSET_RANGE_M``. The bike holds an offset, or moves to another by a quintic lateral
profile (no lateral slope or curvature at either end) whose length keeps it within the lean limit (lateral
acceleration ``g·tan φ_max``, the reference line's own bend counted) and the lean-rate limit at its speed, or at a
crawl within the steering lock and the rider's steering rate (``moves``). Dynamic
programming over the stations finds the cheapest path from the bike's offset to the horizon. A station costs the
risk under the whole footprint and its margin there, read from a footprint-inflated ground grid made once a request
(``GroundGrid.covering``; the road's edge is in the risk map as off-road cost), plus a small price per metre of
distance from the reference line (and, where the horizon reaches the goal, from the goal there); a move costs a
small price per metre of lateral change; a station within reach of a standing obstacle is infeasible.

A lattice rather than a long-horizon sampler (MPPI): the way through may be one gap two metres aside and ten
metres on, which random samples find by luck and not the same way twice. The lattice looks at every offset, costs a
few numpy passes, and prices any path the same way from one request to the next, which commitment needs
(``choose``).

The reference line is the request's route (world points in order: the road's centre line or the rider's intended
line ahead), or without one the straight line from the bike to the goal; offsets are > 0 to its left. The horizon
ends where the line does: the way beyond a route is not known (a road's end, the map's edge, the destination), nor
beyond the goal without one, and a path priced there would be chosen for ground the bike will not ride. (Priced past
the goal, a far stretch of road the camera's road rule wrongly marked off the asphalt kept the corridor in the other
lane, and the bike passed the goal 2–4 m aside.) The bike's speed is held over the horizon: slowing only widens
what it can do. Moves start and end laterally at rest, so the bike's own lateral motion at the start is not counted.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from functools import cached_property
from typing import Literal

import numpy as np
import torch

from service.core.camera import Extrinsics, Intrinsics
from service.core.dynamics import BikeParams
from service.core.ground_grid import TOUCH_RISK, Footprint, GroundGrid, InflatedGrid, heading_bins

HORIZON_S = 6.0
HORIZON_M = (40.0, 80.0)
"""The horizon's length at the bike's speed, within these bounds: far enough to see a gap while the bike can still
move into it, near enough that the camera's map still says something there."""
STATION_M = 1.0
"""Shorter than the inflated footprint's length (the body's 2 m), so no hazard falls between two stations."""
OFFSET_STEP_M = 0.25
OFFSET_RANGE_M = 6.0
"""Each side of the reference line: a two-lane road and its shoulders round a route in either lane."""
MOVE_CELLS = tuple(range(1, 17))
"""The lateral changes of one move, in offset steps: every one from 0.25 m to 4 m; larger ones are several moves.
(Only 8 of them, 1, 2, 3, 4, 6, 8, 12 and 16 steps, halved the search's time and lost one tuning seed in 30.)"""
GRID_RESOLUTION_M = 0.1
"""Coarser than the DWA's grid: the lattice's own steps are 0.25 m and 1 m."""
REFERENCE_COST = 0.02
"""Per metre of offset per metre along (risk units × m): riding off the asphalt (1.0) costs 50 times more than riding
1 m off the line, and a pothole scoring 1.5 over the 3 m of its inflated footprint (4.5) more than riding 2 m off it
for 100 m, so the corridor keeps to the line, leaves it for a hazard, and comes back after."""
CHANGE_COST = 0.1
"""Per metre of lateral change: of two equal ways the one with less swerving."""
GOAL_COST = 1.0
"""Per metre off the goal at the goal's station, where the horizon reaches it: the way leads to the goal (as the
DWA's goal critic pulls), yet a hazard on it (a pothole, 4.5) still weighs more than missing it by a metre."""
OBSTACLE_CLEARANCE_M = 0.2
"""Beyond the body's half-width: how close the centreline may pass a standing obstacle's circle."""
SWITCH_RATIO = 0.8
SWITCH_MARGIN = 1.0
"""A new corridor replaces the committed one when it costs less than ``SWITCH_RATIO`` × the committed way's cost
minus ``SWITCH_MARGIN`` (risk units × m, about a pothole's 0.7 m under the body), or the old one became infeasible."""
_BLOCKED = 1e9
"""An infeasible station's cost inside the search's running sums."""
_QUINTIC_PEAK_CURVATURE = 10.0 / math.sqrt(3.0)
"""max |y''| of the unit quintic ``10τ³ − 15τ⁴ + 6τ⁵``: a move of Δy over L bends at most this × Δy / L²."""
_QUINTIC_PEAK_CHANGE = 60.0
"""max |y'''| of the unit quintic (at its ends): its curvature changes at most this × Δy / L³ per metre."""

Reason = Literal["none", "kept", "new", "old infeasible"]


class ReferenceLine:
    """A polyline the offsets are measured from, extended straight past both ends; > 0 is to its left.
    ``bounded``: the way ends at its last point (a route), so the lattice's horizon stops there."""

    def __init__(self, points: np.ndarray, bounded: bool = False) -> None:
        self.bounded = bounded
        steps = np.diff(points, axis=0)
        keep = np.concatenate(([True], np.hypot(*steps.T) > 1e-6))  # repeated points have no direction
        self.points = points[keep]
        segments = np.diff(self.points, axis=0)
        self.lengths = np.concatenate(([0.0], np.cumsum(np.hypot(*segments.T))))
        directions = np.unwrap(np.arctan2(segments[:, 1], segments[:, 0]))
        # A vertex's heading is its two segments' mean, so offsets bend smoothly round it.
        self.vertex_yaw = np.concatenate(([directions[0]], (directions[:-1] + directions[1:]) / 2, [directions[-1]]))

    @classmethod
    def of(
        cls,
        route: Sequence[tuple[float, float]] | None,
        start: tuple[float, float],
        goal: tuple[float, float],
        yaw: float,
    ) -> ReferenceLine:
        """The route; without one the line from ``start`` to ``goal``; both bounded at their end. Where the goal
        is at the start too, the line on from ``start`` along ``yaw``, unbounded."""
        if route is not None:
            points = np.asarray(route, dtype=np.float64)
            if np.hypot(*np.ptp(points, axis=0)) > 1e-6:
                return cls(points, bounded=True)
        if np.hypot(*np.subtract(goal, start)) > 1e-6:
            return cls(np.array([start, goal], dtype=np.float64), bounded=True)
        return cls(np.array([start, np.add(start, [math.cos(yaw), math.sin(yaw)])], dtype=np.float64))

    def pose(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """World x, y and heading at arc lengths ``s``, straight on past the ends."""
        yaw = np.interp(s, self.lengths, self.vertex_yaw)
        x = np.interp(s, self.lengths, self.points[:, 0])
        y = np.interp(s, self.lengths, self.points[:, 1])
        for end, index in ((s < 0.0, 0), (s > self.lengths[-1], -1)):
            past = s[end] - self.lengths[index]
            x[end] = self.points[index, 0] + past * math.cos(self.vertex_yaw[index])
            y[end] = self.points[index, 1] + past * math.sin(self.vertex_yaw[index])
        return x, y, yaw

    def to_world(self, s: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        x, y, yaw = self.pose(s)
        return x - d * np.sin(yaw), y + d * np.cos(yaw), yaw

    def project(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Arc length and signed offset of world points: the nearest point on the line (its ends extended)."""
        a, b = self.points[:-1], self.points[1:]
        direction = b - a
        length_sq = np.maximum((direction**2).sum(axis=1), 1e-12)
        relative = np.stack((x, y), axis=-1)[:, None, :] - a[None]  # (P, segments, 2)
        t = (relative * direction).sum(axis=-1) / length_sq
        low = np.zeros_like(length_sq)
        high = np.ones_like(length_sq)
        low[0], high[-1] = -np.inf, np.inf
        t = np.clip(t, low, high)
        gap = relative - t[..., None] * direction
        nearest = np.argmin((gap**2).sum(axis=-1), axis=1)
        rows = np.arange(len(nearest))
        lengths = np.sqrt(length_sq)
        s = self.lengths[nearest] + t[rows, nearest] * lengths[nearest]
        cross = direction[nearest, 0] * relative[rows, nearest, 1] - direction[nearest, 1] * relative[rows, nearest, 0]
        return s, cross / lengths[nearest]


@dataclass(frozen=True)
class Lattice:
    reference: ReferenceLine
    stations: np.ndarray
    """(N,) arc lengths, the first the bike's own."""
    offsets: np.ndarray
    """(A,) lateral offsets from the reference line."""
    start_offset: float
    """The bike's offset (its reference point), which the first station holds."""
    speed: float

    @classmethod
    def around(cls, reference: ReferenceLine, x: float, y: float, speed: float) -> Lattice:
        s, d = reference.project(np.array([x]), np.array([y]))
        speed = max(speed, 1.0)
        length = float(np.clip(HORIZON_S * speed, *HORIZON_M))
        if reference.bounded:  # at least one station ahead, where the bike is at (or past) the way's end
            length = min(length, max(float(reference.lengths[-1] - s[0]), STATION_M))
        stations = float(s[0]) + np.arange(0.0, length + STATION_M / 2, STATION_M)
        offsets = np.arange(-OFFSET_RANGE_M, OFFSET_RANGE_M + OFFSET_STEP_M / 2, OFFSET_STEP_M)
        return cls(reference, stations, offsets, float(d[0]), speed)

    def nodes(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """World x, y and heading of every node, (N, A) each."""
        s, d = np.meshgrid(self.stations, self.offsets, indexing="ij")
        return self.reference.to_world(s, d)


@dataclass(frozen=True)
class Move:
    cells: int
    """Lateral offset cells moved (signed); 0 holds the offset for one station."""
    path: np.ndarray
    """Cells off the start at each station of the move after the first: its last is ``cells``."""


def moves(lattice: Lattice, bike: BikeParams) -> list[Move]:
    """Holding, and the quintic lateral moves of ``MOVE_CELLS`` the bike can ride at the lattice's speed: a move of
    Δy over L needs ``5.77·Δy / L² ≤ κ_max − |κ_reference|`` and ``60·Δy / L³ ≤ dκ/ds_max``, the limits of the DWA's
    own dynamics: the lean (``κ ≤ g·tan φ_max / v²``) or the steering lock, whichever binds, and the steering rate
    that keeps the lean rate in bounds (``dκ/ds = δ̇ / (L·v)`` near upright, ``g·φ̇_max / v³`` at speed) or the
    rider's. At a crawl the lock and the rider's hands bind: sized by the lean alone, moves at 1–2 m/s jumped 3 m in a
    few metres, and the bike crept among hazards after a corridor it could not follow. Where the reference's own
    bend takes all the curvature there is, the bike holds its offset."""
    held = [Move(0, np.zeros(1, dtype=np.int64))]
    _, _, yaw = lattice.reference.pose(lattice.stations)
    bend = float(np.abs(np.diff(yaw)).max(initial=0.0)) / STATION_M
    speed = torch.tensor(lattice.speed, dtype=torch.float64)
    max_curvature = float(bike.tan_steer_limit(speed * speed)) / bike.wheelbase - bend
    max_change = float(bike.steer_rate_limit(speed)) / (bike.wheelbase * lattice.speed)
    if max_curvature <= 0.0:
        return held
    result = list(held)
    for cells in MOVE_CELLS:
        shift = cells * OFFSET_STEP_M
        length = max(
            math.sqrt(_QUINTIC_PEAK_CURVATURE * shift / max_curvature),
            (_QUINTIC_PEAK_CHANGE * shift / max_change) ** (1.0 / 3.0),
        )
        steps = math.ceil(length / STATION_M - 1e-9)
        tau = np.arange(1, steps + 1) / steps
        profile = 10 * tau**3 - 15 * tau**4 + 6 * tau**5
        for sign in (1, -1):
            result.append(Move(sign * cells, np.rint(profile * sign * cells).astype(np.int64)))
    return result


@dataclass(frozen=True)
class LatticeGrids:
    """The request's one ground grid over the lattice, inflated by the body's footprint and margin (what a station
    costs) and, only where commitment asks, by the body alone (whether a way touches a hazard)."""

    grid: GroundGrid
    footprint: Footprint
    bins: tuple[int, int, float]

    @cached_property
    def priced(self) -> InflatedGrid:
        return self.grid.inflated(self.footprint, *self.bins)

    @cached_property
    def body(self) -> InflatedGrid:
        return self.grid.inflated(replace(self.footprint, bands=()), *self.bins)


def lattice_grid(
    lattice: Lattice,
    risk_map: torch.Tensor | np.ndarray,
    intrinsics: Intrinsics,
    extrinsics: Extrinsics,
    footprint: Footprint,
    memory: GroundGrid | None = None,
) -> LatticeGrids:
    """The request's ground grid over the lattice (with the stream's hazard memory, where it has one), inflated."""
    x, y, yaw = lattice.nodes()
    x, y = torch.from_numpy(x), torch.from_numpy(y)
    heading = float(yaw[0, 0])
    grid = GroundGrid.covering(
        risk_map, intrinsics, extrinsics, x, y, heading, footprint.reach, memory, GRID_RESOLUTION_M
    )
    return LatticeGrids(grid, footprint, heading_bins(torch.from_numpy(yaw)))


@dataclass(frozen=True, eq=False)
class Corridor:
    """A chosen way through: its centreline from the bike's station to the horizon, and what it costs."""

    points: np.ndarray
    """(N, 2) world x, y at the lattice's stations."""
    offsets: np.ndarray
    """(N,) from the reference line at the stations."""
    cost: float

    def __eq__(self, other: object) -> bool:
        return (
            isinstance(other, Corridor)
            and np.array_equal(self.points, other.points)
            and np.array_equal(self.offsets, other.offsets)
            and self.cost == other.cost
        )

    __hash__ = None  # type: ignore[assignment]  # mutable arrays inside


def _read(grid: InflatedGrid, x: np.ndarray, y: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """An inflated grid's risk at world poses."""
    return grid.sample(*(torch.from_numpy(v.astype(np.float32)) for v in (x, y, yaw))).numpy()


class LatticeCosts:
    """What a path on the lattice costs: one grid read per station, whatever its offsets (module docstring)."""

    def __init__(
        self,
        lattice: Lattice,
        grids: LatticeGrids,
        obstacles: np.ndarray,
        half_width: float,
        goal: tuple[float, float],
    ) -> None:
        """``obstacles`` (O, 3): circles ``x, y, radius``; ``goal``: world x, y (``GOAL_COST``)."""
        self.lattice, self.grids, self.obstacles, self.half_width = lattice, grids, obstacles, half_width
        goal_s, goal_d = lattice.reference.project(np.array([goal[0]]), np.array([goal[1]]))
        station = round((float(goal_s[0]) - lattice.stations[0]) / STATION_M)
        self.goal = (station, float(goal_d[0])) if 0 < station < len(lattice.stations) else None
        """(station, offset) of the goal where the horizon reaches it."""
        s, d = np.meshgrid(lattice.stations, lattice.offsets, indexing="ij")
        self.nodes = self._station_costs(s, d)

    def _station_costs(self, s: np.ndarray, d: np.ndarray) -> np.ndarray:
        """The cost of being at ``(s, d)`` (stations along the first axis) for one station's length: risk, distance
        from the line and, at the goal's station, from the goal; inf within reach of a standing obstacle."""
        x, y, yaw = self.lattice.reference.to_world(s, d)
        risk = _read(self.grids.priced, x, y, yaw)
        cost = (risk + REFERENCE_COST * np.abs(d)) * STATION_M
        if self.goal is not None:
            station, offset = self.goal
            cost[station] += GOAL_COST * np.abs(d[station] - offset)
        for ox, oy, radius in self.obstacles:
            cost[np.hypot(x - ox, y - oy) < radius + self.half_width + OBSTACLE_CLEARANCE_M] = np.inf
        return cost

    def touches(self, offsets: np.ndarray) -> bool:
        """Whether a path with ``offsets`` at the lattice's stations has risk under the body (its margin not
        counted: a narrow gap's ways all have some there) anywhere ahead of the bike's station."""
        x, y, yaw = self.lattice.reference.to_world(self.lattice.stations[1:], offsets[1:])
        return bool((_read(self.grids.body, x, y, yaw) > TOUCH_RISK).any())

    def path_cost(self, offsets: np.ndarray) -> float:
        """The cost of a path with ``offsets`` at the lattice's stations, from the bike's own offset; inf where it
        reaches a standing obstacle. The bike's station costs nothing: it is there already."""
        stations = self._station_costs(self.lattice.stations, offsets)
        change = np.abs(np.diff(np.concatenate(([self.lattice.start_offset], offsets)))).sum()
        return float(stations[1:].sum() + CHANGE_COST * change)

    def corridor(self, offsets: np.ndarray) -> Corridor:
        x, y, _ = self.lattice.reference.to_world(self.lattice.stations, offsets)
        return Corridor(np.stack((x, y), axis=1), offsets, self.path_cost(offsets))


def search(costs: LatticeCosts, move_set: Sequence[Move]) -> Corridor | None:
    """The cheapest path from the bike's offset to the horizon, by dynamic programming over the stations; None when
    standing obstacles close every way."""
    node = costs.nodes
    count, columns = node.shape
    lattice = costs.lattice
    start = int(np.argmin(np.abs(lattice.offsets - lattice.start_offset)))
    # Each move's cost from every node at once, (moves, N, A): its stations' costs and its lateral change; inf where
    # it leaves the lattice or runs past the horizon. A move's path holds each cell for a run of stations, whose sum
    # is a difference of running sums down the stations (inf as a large finite cost, so differences stay defined).
    running = np.concatenate((np.zeros((1, columns)), np.cumsum(np.minimum(node, _BLOCKED), axis=0)))
    edges = np.full((len(move_set), count, columns), np.inf)
    for edge, move in zip(edges, move_set):
        steps = len(move.path)
        low, high = max(0, -move.cells), min(columns, columns - move.cells)
        if steps < count and low < high:
            total = np.full((count - steps, high - low), CHANGE_COST * abs(move.cells) * OFFSET_STEP_M)
            ends = np.flatnonzero(np.diff(np.append(move.path, move.path[-1] + 1)))  # last index of each run
            first = 0
            for last in ends:
                cell = move.path[last]
                window = running[:, low + cell : high + cell]
                total += window[last + 2 : last + 2 + count - steps] - window[first + 1 : first + 1 + count - steps]
                first = last + 1
            edge[: count - steps, low:high] = np.where(total < _BLOCKED / 2, total, np.inf)
    # From one station, no two (move, column) pairs reach the same node: a station's moves relax at once. Moves that
    # leave the lattice or pass the horizon cost inf, so their clipped targets are never written.
    steps = np.array([len(move.path) for move in move_set])
    shift = np.array([move.cells for move in move_set])
    target = steps[:, None] * columns + (np.arange(columns)[None, :] + shift[:, None]).clip(0, columns - 1)
    came = np.arange(len(move_set))[:, None] * columns + np.arange(columns)[None, :]  # (move, column) as one index
    value = np.full(count * columns, np.inf)
    value[start] = 0.0
    came_from = np.full(count * columns, -1, dtype=np.int64)
    for station in range(count - 1):
        here = value[station * columns : (station + 1) * columns]
        if not np.isfinite(here).any():
            continue
        candidate = here[None, :] + edges[:, station]
        reached = (target + station * columns).clip(max=count * columns - 1)
        better = candidate < value[reached]
        value[reached[better]] = candidate[better]
        came_from[reached[better]] = came[better]
    value = value.reshape(count, columns)
    came_from = came_from.reshape(count, columns)
    end = int(np.argmin(value[-1]))
    if not np.isfinite(value[-1, end]):
        return None
    columns_at = np.empty(count, dtype=np.int64)
    station, column = count - 1, end
    while station > 0:
        index, before = divmod(int(came_from[station, column]), columns)
        move = move_set[index]
        first = station - len(move.path)
        columns_at[first + 1 : station + 1] = before + move.path
        station, column = first, int(before)
    columns_at[0] = start
    offsets = lattice.offsets[columns_at].astype(np.float64)
    offsets[0] = lattice.start_offset
    return costs.corridor(offsets)


def carried_over(costs: LatticeCosts, points: np.ndarray) -> np.ndarray | None:
    """A committed corridor's offsets at this lattice's stations: its centreline projected onto the reference line,
    its last offset held past its end; None when none of it lies ahead of the bike."""
    s, d = costs.lattice.reference.project(points[:, 0], points[:, 1])
    order = np.argsort(s)
    s, d = s[order], d[order]
    if s[-1] <= costs.lattice.stations[0]:
        return None
    offsets = np.interp(costs.lattice.stations, s, d)
    offsets[0] = costs.lattice.start_offset
    return offsets


@dataclass(frozen=True)
class Choice:
    corridor: Corridor
    reason: Reason
    """``none``: nothing was committed; ``kept``: the committed one, still as good; ``new``: a clearly cheaper one;
    ``old infeasible``: the committed one now runs into a standing obstacle, lies behind the bike, or touches a hazard
    where the cheapest way does not."""


def choose(costs: LatticeCosts, move_set: Sequence[Move], committed: np.ndarray | None) -> Choice | None:
    """The corridor to follow: the cheapest, or the ``committed`` one (its centreline ``(P, 2)``, priced on this
    request's map) unless the cheapest is clearly cheaper (``SWITCH_RATIO``, ``SWITCH_MARGIN``) or the committed
    one became infeasible. Commitment is for choosing between clear ways: a committed way seen to touch a hazard is
    left for a clear one however little cheaper (a way chosen before the hazard was mapped ran straight through a
    pothole, kept because the way round was not that much cheaper)."""
    found = search(costs, move_set)
    if committed is None:
        return None if found is None else Choice(found, "none")
    offsets = carried_over(costs, committed)
    old = None if offsets is None else costs.corridor(offsets)
    if old is None or not math.isfinite(old.cost):
        return None if found is None else Choice(found, "old infeasible")
    if found is not None and found.cost < SWITCH_RATIO * old.cost - SWITCH_MARGIN:
        return Choice(found, "new")
    if found is not None and costs.touches(old.offsets) and not costs.touches(found.offsets):
        return Choice(found, "old infeasible")
    return Choice(old, "kept")
