"""The latency model on hand-made timelines (clients/sim/latency.py): when each recommendation acts and when the
client may start its next cycle."""

from __future__ import annotations

import pytest

from clients.sim.latency import LatencyMode, LatencySamples, Timeline, latency_summary, on_grid

DT = 0.05


def test_a_recommendation_acts_at_capture_plus_both_round_trips_rounded_up_to_the_grid():
    timeline = Timeline(DT, pipelined=False)
    cycle = timeline.charge(0.0, map_s=0.030, plan_s=0.012)
    assert cycle.map_ready_s == pytest.approx(0.030)
    assert cycle.effect_s == pytest.approx(0.05)  # 42 ms → the next tick
    assert not timeline.may_start(0.0) and timeline.may_start(0.05)
    assert timeline.charge(0.05, 0.030, 0.030).effect_s == pytest.approx(0.15)  # 110 ms after 0.05 → 0.15


def test_a_slow_map_holds_the_next_cycle_back_and_the_world_goes_on_meanwhile():
    """A 2 s reasoner on a scene change: no new cycle starts for 2 s, and the recommendation made from that frame
    acts 2.05 s after it was captured."""
    timeline = Timeline(DT, pipelined=True)
    first = timeline.charge(0.0, map_s=2.0, plan_s=0.005)
    assert first.effect_s == pytest.approx(2.05)
    ticks = [round(k * DT, 2) for k in range(45)]
    assert next(t for t in ticks if timeline.may_start(t)) == 2.0


def test_pipelined_the_next_map_is_made_while_the_plan_is_and_plans_queue_on_their_channel():
    timeline = Timeline(DT, pipelined=True)
    timeline.charge(0.0, map_s=0.04, plan_s=0.09)  # the plan channel busy until 0.13
    assert timeline.may_start(0.05)  # the map channel was free at 0.04
    second = timeline.charge(0.05, map_s=0.01, plan_s=0.01)  # its map at 0.06, its plan waits until 0.13
    assert second.effect_s == pytest.approx(0.15)
    with pytest.raises(ValueError, match="busy"):  # the map channel is busy until 0.06
        timeline.charge(0.05, 0.01, 0.01)


def test_plain_dwa_cycles_on_its_plans_alone():
    timeline = Timeline(DT, pipelined=True)
    cycle = timeline.charge(0.0, map_s=None, plan_s=0.07)
    assert cycle.map_ready_s is None and cycle.effect_s == pytest.approx(0.1)
    assert not timeline.may_start(0.05) and timeline.may_start(0.1)


def test_a_whole_number_of_ticks_is_not_rounded_up_by_float_error():
    assert on_grid(0.1 + 0.2, 0.1) == pytest.approx(0.3)
    assert Timeline(DT, pipelined=False).charge(0.0, 0.0, 0.0).effect_s == 0.0


@pytest.mark.parametrize(
    ("text", "mode"),
    [
        ("measured", LatencyMode("measured")),
        ("none", LatencyMode("none")),
        ("fixed:120", LatencyMode("fixed", 120.0)),
        ("fixed:0", LatencyMode("fixed", 0.0)),
    ],
)
def test_latency_modes_parse(text: str, mode: LatencyMode):
    parsed = LatencyMode.parse(text)
    assert parsed == mode and str(parsed) == text
    assert parsed.charged == (text != "none")


@pytest.mark.parametrize("text", ["fixed", "fixed:", "fixed:-1", "fixed:nan", "fixed:inf", "slow", "measured:3"])
def test_bad_latency_modes_are_refused(text: str):
    with pytest.raises(ValueError, match="fixed:MS"):
        LatencyMode.parse(text)


def test_a_fixed_mode_charges_its_round_trip_whatever_was_measured():
    assert LatencyMode.parse("fixed:80").round_trip_s(3.0) == pytest.approx(0.08)
    assert LatencyMode().round_trip_s(0.012) == 0.012


def test_the_summary_pools_every_trials_samples():
    samples = [LatencySamples((50.0, 100.0), (0.0, 50.0)), LatencySamples((100.0,), (2000.0,))]
    summary = latency_summary(LatencyMode.parse("fixed:40"), samples)
    assert summary["charged"] is True and summary["mode"] == "fixed:40"
    assert summary["action_p50_ms"] == pytest.approx(100.0)
    assert 1900.0 < summary["map_age_p99_ms"] <= 2000.0  # type: ignore[operator]
    assert latency_summary(LatencyMode("none"), [LatencySamples()])["action_p50_ms"] is None
