"""What kind of way through a scenario asks for, so the benchmark can report success by layout (issue 26).

A scenario may be several at once. The types, read from its nominal layout (not a trial's jitter):
* ``one hazard`` or ``several hazards``: one hazard or more than one;
* ``other lane``: a hazard centred past the lane line (in the other lane or at its far edge), so the way round one
  in ours may not lie there;
* ``bend``: the road is an arc;
* ``cones in a line``: two or more standing obstacles (cones or roadwork signs), which close a way rather than
  price it.
"""

from __future__ import annotations

from clients.sim.scenario import Scenario
from clients.sim.world import VERTICAL_KINDS

LAYOUTS = ("one hazard", "several hazards", "other lane", "bend", "cones in a line")


def layout_types(scenario: Scenario) -> tuple[str, ...]:
    hazards = scenario.hazards
    lane_line = scenario.road.lane_width_m / 2
    found = {
        "one hazard": len(hazards) == 1,
        "several hazards": len(hazards) > 1,
        "other lane": any(hazard.offset_m > lane_line for hazard in hazards),
        "bend": scenario.road.kind == "arc",
        "cones in a line": sum(hazard.kind in VERTICAL_KINDS for hazard in hazards) >= 2,
    }
    return tuple(layout for layout in LAYOUTS if found[layout])
