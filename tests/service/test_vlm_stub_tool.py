"""The stub VLM as a tool (service/bench/vlm_stub.py): once its script is empty it answers by its behaviour: the
embedded rules' hazards as a good VLM would give them, 503s, or content that is not JSON."""

from __future__ import annotations

import asyncio
import math

import pytest

from service.backends.base import Reasoning
from service.backends.heuristic import HeuristicReasoner
from service.backends.openai_reasoner import OpenAIReasoner
from service.bench.vlm_stub import MODEL, Behaviour, running_stub
from service.synthetic import Pothole, road_frame, road_scene

FRAME = road_frame(road_scene([Pothole(x=12.0, y=0.0, semi_x=1.0, semi_y=0.7, depth=0.08)]))


def _ask(url: str, speed: float, lean: float) -> Reasoning:
    async def run() -> Reasoning:
        reasoner = OpenAIReasoner(url, MODEL, timeout_s=5.0, max_side=768, backoff_s=0.01, max_retries=1)
        try:
            return await reasoner.reason(FRAME, speed, lean)
        finally:
            await reasoner.aclose()

    return asyncio.run(run())


@pytest.mark.parametrize(("speed", "lean"), [(12.0, 0.0), (8.0, math.radians(-20.0))])
def test_good_answers_what_the_embedded_rules_see_in_the_frame_and_state(speed: float, lean: float):
    with running_stub(Behaviour("good")) as stub:
        answered = _ask(stub.url, speed, lean)
    embedded = HeuristicReasoner().reason(FRAME, speed, lean)
    assert not answered.degraded and len(stub.bodies) == 1
    assert [h.label for h in answered.hazards] == [h.label for h in embedded.hazards]
    # The VLM gets the frame as JPEG and the state to 0.1 m/s and 0.1°: about the risks the rules give the frame.
    assert [h.risk for h in answered.hazards] == pytest.approx([h.risk for h in embedded.hazards], abs=0.03)
    assert any(h.label == "pothole" for h in answered.hazards)


@pytest.mark.parametrize(("mode", "why"), [("fail", "503"), ("garbage", "JSON")])
def test_fail_and_garbage_leave_the_reasoner_degraded(mode: str, why: str):
    with running_stub(Behaviour(mode)) as stub:  # type: ignore[arg-type]
        answered = _ask(stub.url, 10.0, 0.0)
    assert answered.degraded and answered.hazards == [] and why in (answered.degraded_reason or "")
