"""The held-out recall: a hazard counts as found when a quarter of its visible pixels is segmented as its kind."""

from __future__ import annotations

import numpy as np

from clients.train.heldout import _found, _recall
from service.backends.base import Segment


def _truth() -> np.ndarray:
    truth = np.zeros((40, 60), bool)
    truth[10:20, 10:30] = True  # 200 visible pixels
    return truth


def _covering(rows: int, label: str) -> Segment:
    mask = np.zeros((40, 60), bool)
    mask[10 : 10 + rows, 10:30] = True
    return Segment(label, mask, 0.9)


def test_a_hazard_is_found_by_a_quarter_of_its_pixels_of_its_own_kind():
    assert _found(_truth(), "puddle", [_covering(3, "puddle")]) == ("puddle", True)  # 30 %
    assert _found(_truth(), "puddle", [_covering(2, "puddle")]) == ("puddle", False)  # 20 %
    assert _found(_truth(), "puddle", [_covering(10, "gravel")]) == ("puddle", False)  # another kind
    # A water-filled pothole is a pothole and a puddle: either kind's segment finds it.
    assert _found(_truth(), "water-filled pothole", [_covering(5, "pothole")]) == ("water-filled pothole", True)
    tiny = np.zeros((40, 60), bool)
    tiny[0, :5] = True
    assert _found(tiny, "puddle", [_covering(10, "puddle")]) is None  # too few pixels to score


def test_recall_is_counted_per_label_and_overall():
    report = _recall([("puddle", True), ("puddle", False), ("gravel", True), None])
    assert report["hazards"] == 3 and report["recall"] == 0.6667
    assert report["labels"] == {"puddle": {"hazards": 2, "recall": 0.5}, "gravel": {"hazards": 1, "recall": 1.0}}
