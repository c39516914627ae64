"""The embedded default segmenter: masks straight from the classical computer-vision cues (not a learned model)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from service.backends.base import Segment
from service.backends.cues import KINDS, find_cues

# Phrases a reasoner may use for the cue kinds. A water-filled pothole can look like either, so it gets both.
_SYNONYMS: dict[str, tuple[str, ...]] = {
    **{kind: (kind,) for kind in KINDS},
    "cone": ("traffic cone",),
    "road cone": ("traffic cone",),
    "roadwork": ("traffic cone",),
    "hole": ("pothole",),
    "water": ("puddle",),
    "water puddle": ("puddle",),
    "standing water": ("puddle",),
    "loose gravel": ("gravel",),
    "water-filled pothole": ("pothole", "puddle"),
}


def cue_kinds(label: str) -> tuple[str, ...]:
    """The cue kinds a label asks for (case and spacing ignored, plurals accepted); () when unknown."""
    key = " ".join(label.lower().split())
    return _SYNONYMS.get(key) or _SYNONYMS.get(key.removesuffix("s"), ())


class ClassicalSegmenter:
    """Segmenter protocol on classical computer vision: one Segment per cue region of a requested kind.

    The confidence is the cue's strength. Stateless; the cues are recomputed on every call.
    """

    name = "classical-cv"

    def segment(self, frame: np.ndarray, labels: Sequence[str]) -> list[Segment]:
        wanted = {label: cue_kinds(label) for label in labels}
        if not any(wanted.values()):
            return []
        cues = find_cues(frame)
        return [
            Segment(label=label, mask=cue.mask, confidence=cue.strength)
            for label, kinds in wanted.items()
            for cue in cues
            if cue.kind in kinds
        ]
