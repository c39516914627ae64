"""The contextual term between reasoner answers: fading with age, and carried to the current ride state."""

from __future__ import annotations

import math

import pytest

from service.core.context import Fading, in_state
from service.core.errors import InputError
from service.core.fusion import FusionWeights


def test_an_answer_counts_fully_while_fresh_then_halves_every_half_life_and_nothing_past_its_maximum_age():
    fading = Fading(fresh_s=2.0, half_life_s=10.0, max_age_s=30.0)
    assert fading.weight(0.0) == fading.weight(2.0) == 1.0
    assert fading.weight(12.0) == pytest.approx(0.5)
    assert fading.weight(22.0) == pytest.approx(0.25)
    assert fading.weight(30.0) == pytest.approx(0.5**2.8)
    assert fading.weight(30.01) == 0.0 and fading.weight(math.inf) == 0.0 and fading.weight(math.nan) == 0.0
    assert fading.weight(-5.0) == 1.0  # clocks of two replicas that disagree a little


@pytest.mark.parametrize("bad", [{"half_life_s": 0.0}, {"max_age_s": -1.0}, {"fresh_s": -0.5}])
def test_a_fading_without_a_positive_half_life_or_maximum_age_is_refused(bad: dict[str, float]):
    with pytest.raises(ValueError):
        Fading(**bad)


def test_a_pothole_met_faster_costs_more_and_water_met_leaned_over_costs_more():
    # Asked at 10 m/s upright; now at 20 m/s: the speed term goes 0.5 → 1, so + 0.30 · 0.5.
    assert in_state("pothole", 0.6, (10.0, 0.0), (20.0, 0.0)) == pytest.approx(0.75)
    assert in_state("water-filled pothole", 0.6, (10.0, 0.0), (20.0, 0.0)) == pytest.approx(0.6)  # water: grip
    assert in_state("traffic cone", 0.5, (20.0, 0.0), (0.0, 0.0)) == pytest.approx(0.2)
    # Puddle asked upright, now leaned 22.5°: the lean term goes 0 → 0.5, so + 0.40 · 0.5; left or right alike.
    assert in_state("puddle", 0.4, (8.0, 0.0), (8.0, -math.radians(22.5))) == pytest.approx(0.6)
    assert in_state("loose gravel", 0.9, (8.0, 0.0), (8.0, math.radians(60.0))) == 1.0  # clamped
    assert in_state("stray dog", 0.7, (5.0, 0.0), (25.0, 0.5)) == 0.7  # no rule for it: as asked
    assert in_state("pothole", 0.6, (12.0, 0.1), (12.0, 0.1)) == 0.6  # the same state: the same risk


def test_the_contextual_weight_scales_the_vlm_term_only():
    weights = FusionWeights().with_context(0.25)
    assert weights.alpha_vlm == pytest.approx(0.25) and weights.alpha_depth == FusionWeights().alpha_depth
    assert FusionWeights().with_context(0.0) == FusionWeights().without_vlm()
    with pytest.raises(InputError):
        FusionWeights().with_context(1.5)
