"""A stream's record of what its reasoner answers named (service/serving/stream_reasoning.py)."""

from __future__ import annotations

from service.backends.base import ReasonedHazard, Reasoning
from service.serving.reason import Recalled
from service.serving.stream_reasoning import StreamReasoning


def _answer(at: float, **risks: float) -> Recalled:
    hazards = [ReasonedHazard(label.replace("_", " "), risk, f"{label} seen") for label, risk in risks.items()]
    return Recalled(Reasoning(hazards, "summary", details={"cues": [1, 2]}), at, 8.0, 0.1)


def _labels(recalled: list[Recalled] | tuple[Recalled, ...]) -> list[list[tuple[str, float]]]:
    return [[(hazard.label, hazard.risk) for hazard in kept.reasoning.hazards] for kept in recalled]


def test_a_newer_answer_takes_the_kinds_it_names_and_the_others_are_kept_from_older_ones():
    stream = StreamReasoning(_answer(100.0, pothole=0.6, puddle=0.4))
    stream = stream.after(_answer(102.0, Puddle=0.7, gravel=0.5), max_age_s=30.0)
    stream = stream.after(_answer(104.0, gravel=0.2), max_age_s=30.0)
    assert _labels([stream.latest]) == [[("gravel", 0.2)]]
    assert _labels(stream.earlier) == [[("Puddle", 0.7)], [("pothole", 0.6)]]  # newest first; labels by lower case
    assert [kept.answered_at for kept in stream.earlier] == [102.0, 100.0]
    assert all(kept.reasoning.details == {} for kept in stream.earlier)  # a carried kind keeps no cues


def test_an_answer_older_than_the_fading_allows_is_dropped():
    stream = StreamReasoning(_answer(100.0, pothole=0.6)).after(_answer(125.0, puddle=0.4), max_age_s=30.0)
    assert _labels(stream.earlier) == [[("pothole", 0.6)]]
    stream = stream.after(_answer(131.0, puddle=0.5), max_age_s=30.0)
    assert stream.earlier == ()


def test_carried_leaves_out_what_the_scenes_own_answer_names():
    stream = StreamReasoning(_answer(100.0, pothole=0.6, puddle=0.4)).after(_answer(102.0, gravel=0.5), 30.0)
    scene = _answer(101.0, PUDDLE=0.3)
    assert _labels(stream.carried(scene)) == [[("gravel", 0.5)], [("pothole", 0.6)]]


def test_the_record_round_trips_through_the_store():
    stream = StreamReasoning(_answer(100.0, pothole=0.6)).after(_answer(102.0, gravel=0.5), 30.0)
    assert StreamReasoning.decode(stream.encode()) == stream
