"""What the reasoner answers of one stream have named, kept so that a kind the scene's answer did not name still
gets its contextual term.

A reasoner is asked once per scene, on the frame that opened it. It cannot name what that frame did not show: a
hazard far ahead that the segmenter finds on some frames only, or one that came into view later. The segmenter
still maps such a hazard (``DEFAULT_VOCABULARY``), but without a risk it is priced with no contextual term. A
stream rides one road from scene to scene, so a kind an earlier answer of the stream named keeps that answer's
risk, in that answer's ride state and at that answer's age: it fades as that answer does (service/core/context.py).
A kind a newer answer names takes the newer answer's risk.

Every answer of the stream rewrites the record, so across replicas the last writer wins. Two answers of one stream
given at once may drop a kind one of them carried; they never add one.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, replace

from service.serving.reason import Recalled


@dataclass(frozen=True)
class StreamReasoning:
    latest: Recalled
    """The stream's latest good answer: it stands in for a new scene whose own answer is pending."""
    earlier: tuple[Recalled, ...] = ()
    """Earlier answers, each cut to the hazards of the kinds that no later answer named; no two name a kind."""

    def after(self, answer: Recalled, max_age_s: float) -> StreamReasoning:
        """The record once ``answer`` is the latest, without answers older than ``max_age_s`` before it."""
        oldest = answer.answered_at - max_age_s
        return StreamReasoning(answer, tuple(kept for kept in self.carried(answer) if kept.answered_at >= oldest))

    def carried(self, answer: Recalled) -> list[Recalled]:
        """This record's answers cut to the kinds ``answer`` does not name, newest first, none of them empty."""
        named = {hazard.label.lower() for hazard in answer.reasoning.hazards}
        cut = (_without(recalled, named) for recalled in (self.latest, *self.earlier))
        return [recalled for recalled in cut if recalled.reasoning.hazards]

    def encode(self) -> bytes:
        return json.dumps([recalled.as_dict() for recalled in (self.latest, *self.earlier)]).encode()

    @classmethod
    def decode(cls, data: bytes) -> StreamReasoning:
        latest, *earlier = (Recalled.from_dict(raw) for raw in json.loads(data))
        return cls(latest, tuple(earlier))


def _without(recalled: Recalled, named: set[str]) -> Recalled:
    """``recalled`` without the hazards of the lower-case labels ``named``, and without its details: a carried kind
    needs its risk and why, not the cues of the frame that answered."""
    hazards = [hazard for hazard in recalled.reasoning.hazards if hazard.label.lower() not in named]
    return replace(recalled, reasoning=replace(recalled.reasoning, hazards=hazards, details={}))
