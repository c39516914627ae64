"""The learned segmenter's IoU on held-out generated scenarios, scored as ``aras perception`` scores (its
``score_frame``): every label asked for, on approach frames of each scenario's first trials, per depth sensor.
Also the recall at ``RECALL_M``: the share of hazards at least ``RECALL_ACROSS_M`` across, approached from that
far, that segments of their label's kinds cover at least ``RECALL_COVER`` of."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any

import numpy as np

from clients.sim.generate import HELD_OUT_SEEDS, generate_scenario
from clients.sim.perception import (
    LABELS,
    MIN_PIXELS,
    Perception,
    approach_frames,
    label_kinds,
    score_distractors,
    score_frame,
    segmented_as,
)
from clients.sim.sensors import DepthModel, sensed_depth
from clients.sim.world import truth_label
from service.backends.base import MetricDepth, Segment, Segmenter

NEAR_M = 20.0
"""The issue's IoU target holds at this distance and nearer."""
RECALL_M = 20.0
RECALL_ACROSS_M = 0.5
RECALL_COVER = 0.25
"""A hazard counts as found when this share of its visible pixels is segmented as its kind."""


def held_out_iou(
    segmenter: Segmenter,
    seeds: Sequence[int],
    trials: int = 1,
    distances_m: Sequence[float] = (30.0, 20.0, 12.0, 6.0),
    sensors: Sequence[DepthModel] = ("ideal", "stereo", "none"),
) -> dict[str, Any]:
    """Per sensor model and label: mean IoU over the frames showing it (all, and at most ``NEAR_M`` away), and the
    share of distractor pixels segmented as a hazard."""
    if any(seed not in HELD_OUT_SEEDS for seed in seeds):
        raise ValueError(f"held-out seeds lie in {HELD_OUT_SEEDS}")
    report: dict[str, Any] = {"seeds": list(seeds), "trials": trials, "distances_m": list(distances_m)}
    for sensor in sensors:
        scores, recalls = [], []
        for seed in seeds:
            scenario = generate_scenario(seed)
            for index in range(min(trials, scenario.trials)):
                trial = scenario.trial(index)
                rng = np.random.default_rng([seed, index, 2])
                for viewpoint, frame in approach_frames(scenario, index, distances_m):
                    sensed = sensed_depth(sensor, frame.depth, frame.image, frame.intrinsics.fx, rng)
                    depth = None if sensed is None else MetricDepth(sensed, frame.intrinsics)
                    found = [s for s in segmenter.segment(frame.image, LABELS, depth) if s.mask.any()]
                    perception = Perception((), False, found)
                    score = score_frame(frame, trial.world.hazards, perception, viewpoint.distance_m)
                    marks = score_distractors(frame, trial.world.distractors, perception)
                    scores.append(dataclasses.replace(score, distractors=marks))
                    hazard = trial.world.hazards[viewpoint.hazard]
                    if viewpoint.distance_m == RECALL_M and 2 * max(hazard.semi_x, hazard.semi_y) >= RECALL_ACROSS_M:
                        recalls.append(_found(frame.instances == viewpoint.hazard + 1, truth_label(hazard), found))
        report[sensor] = {**_summary(scores), "recall_20m": _recall(recalls)}
    return report


def _found(truth: np.ndarray, label: str, segments: Sequence[Segment]) -> tuple[str, bool] | None:
    """(label, found) of a hazard's visible pixels ``truth``; None when too few are visible to score."""
    visible = int(truth.sum())
    if visible < MIN_PIXELS:
        return None
    covered = segmented_as([(s.mask, label_kinds(s.label)) for s in segments], label_kinds(label), truth.shape)
    return label, int((covered & truth).sum()) >= RECALL_COVER * visible


def _recall(found: list[tuple[str, bool] | None]) -> dict[str, Any]:
    scored = [item for item in found if item is not None]
    by_label = {label: [hit for name, hit in scored if name == label] for label in LABELS}
    return {
        "hazards": len(scored),
        "recall": _mean([float(hit) for _, hit in scored]),
        "labels": {
            label: {"hazards": len(hits), "recall": _mean([float(hit) for hit in hits])}
            for label, hits in by_label.items()
            if hits
        },
    }


def _mean(values: list[float]) -> float | None:
    return round(float(np.mean(values)), 4) if values else None


def _summary(scores: list[Any]) -> dict[str, Any]:
    iou = {}
    for label in LABELS:
        present = [score for score in scores if label in score.iou]
        iou[label] = {
            "frames": len(present),
            "iou": _mean([score.iou[label] for score in present]),
            "iou_near": _mean([score.iou[label] for score in present if score.distance_m <= NEAR_M]),
        }
    seen = sum(pixels for score in scores for pixels, _ in score.distractors.values())
    hit = sum(hits for score in scores for _, hits in score.distractors.values())
    return {"frames": len(scores), "labels": iou, "distractor_fp_pixels": round(hit / seen, 4) if seen else None}
