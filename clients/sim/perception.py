"""``aras perception``: how well the configured reasoner and segmenter see the hazards, scored on ground truth.

The simulator knows which hazard every pixel shows, so perception can be measured apart from the closed loop: for
each scenario and trial the bike is put on its start line (its lateral offset in the road) at several distances of
road before each hazard, the frame is rendered, and the service's backends run on it in this process exactly as
``/riskmap`` runs them in mode ``full``: the reasoner names hazards, and the segmenter is asked for those labels and
the known vocabulary, with the frame's metric depth.

Scoring, per frame. A ground-truth hazard counts only with at least ``MIN_PIXELS`` visible pixels (a smaller one is
neither a hit nor a miss). Each hazard has a label: its kind, "traffic cone" for a cone, "roadwork sign" for a sign,
and "water-filled pothole" for a pothole under water (it looks like a puddle). A label names cue kinds
(``label_kinds``: "water-filled pothole" names both pothole and puddle). For a label, the predicted mask is the union
of the segments whose label names nothing outside its kinds, so a water-filled pothole is predicted by pothole and
puddle segments. Pixels of another present hazard whose label shares a kind are left out of both masks: a puddle
segment on a water-filled pothole is neither a false puddle nor a missed one.

* segmenter: IoU of the predicted and true masks, averaged over the frames where the label is present; and the
  false-positive rate, the share of the frames where it is absent that still get ``MIN_PIXELS`` predicted pixels.
* reasoner: recall = present labels whose kinds it all named / present labels; precision = named labels whose kinds
  are all present / named labels (a label that names no known kind is never right), both pooled over frames.
* road surface (where the road ends, ``ARAS_ROAD_SURFACE``): on the ground in the lower ``NEAR_ROWS`` of each frame
  (the road within about 15 m, where the next seconds are planned), hazards left out, the share of the asphalt
  marked off the road and the share of the ground beyond the asphalt's edges found, pooled over frames.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import dataclasses
import json
import sys
from collections import Counter
from collections.abc import Callable, Collection, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from clients.sim.render import Frame, Renderer
from clients.sim.scenario import SCENARIO_DIR, Scenario, ScenarioError, load_scenario
from clients.sim.sensors import DepthModel, sensed_depth
from clients.sim.world import Distractor, Hazard, truth_label
from service.backends.base import MetricDepth, Reasoning, Segment, Segmenter
from service.backends.classical import ClassicalSegmenter, cue_kinds
from service.backends.heuristic import HeuristicReasoner
from service.backends.learned import LearnedSegmenter
from service.backends.road_surface import off_road_mask
from service.engine import build_local_reasoner, build_remote_reasoner, build_segmenter
from service.serving.riskmap import DEFAULT_VOCABULARY
from service.settings import Settings

DISTANCES_M = (30.0, 20.0, 12.0, 6.0)
"""Metres of road between the bike and the hazard it approaches, far to near."""
MIN_PIXELS = 20
LABELS = ("pothole", "water-filled pothole", "puddle", "gravel", "traffic cone", "roadwork sign")
"""Every ground-truth label a scenario can have."""

NEAR_ROWS = 0.6
"""The lower share of a frame where the road surface is scored."""

ReasonFn = Callable[[np.ndarray, float, float], Reasoning]
OffRoadFn = Callable[[np.ndarray], np.ndarray | None]


@dataclass(frozen=True)
class Backends:
    """The two perception stages under test, called as a worker calls them (a remote reasoner made synchronous)."""

    reasoner_model: str
    reason: ReasonFn
    """(BGR frame, speed m/s, lean rad) -> Reasoning."""
    segmenter: Segmenter
    off_road: OffRoadFn | None = None
    """BGR frame -> the pixels off the road surface, or None (no road seen); None when the road is not looked for."""


@contextlib.contextmanager
def configured_backends(settings: Settings | None = None, device: str = "cpu") -> Iterator[Backends]:
    """The backends the service's settings select (``ARAS_*``; the embedded defaults without any). A remote
    reasoner is awaited on one event loop kept for the block, so its HTTP client lives as long as the run."""
    settings = settings or Settings()
    segmenter = build_segmenter(settings, device)
    off_road = off_road_mask if settings.road_surface == "classical" else None
    local = build_local_reasoner(settings, segmenter)
    if local is not None:
        yield Backends(local.model, local.reason, segmenter, off_road)
        return
    remote = build_remote_reasoner(settings)
    assert remote is not None  # a reasoner is either local or remote
    with asyncio.Runner() as runner:
        try:
            yield Backends(
                remote.model,
                lambda frame, speed, lean: runner.run(remote.reason(frame, speed, lean)),
                segmenter,
                off_road,
            )
        finally:
            runner.run(remote.aclose())


@dataclass(frozen=True)
class Perception:
    named: tuple[str, ...]
    """The labels the reasoner named (none when it was degraded)."""
    degraded: bool
    segments: list[Segment]
    """Non-empty segments of the named labels and the default vocabulary."""
    off_road: np.ndarray | None = None
    """The pixels marked off the road surface; None when the road is not looked for or not seen."""


def perceive(backends: Backends, frame: Frame, speed: float, lean: float = 0.0) -> Perception:
    """What ``/riskmap`` in mode full computes before fusion: reasoner labels, then masks for them and the
    vocabulary, with the frame's metric depth where it has one (the classical segmenter finds potholes from it)."""
    reasoning = backends.reason(frame.image, speed, lean)
    named = () if reasoning.degraded else tuple(hazard.label for hazard in reasoning.hazards)
    lowered = {label.lower() for label in named}
    labels = [*named, *(label for label in DEFAULT_VOCABULARY if label not in lowered)]
    depth = None if frame.depth is None else MetricDepth(frame.depth, frame.intrinsics)
    segments = backends.segmenter.segment(frame.image, labels, depth)
    off_road = None if backends.off_road is None else backends.off_road(frame.image)
    return Perception(named, reasoning.degraded, [segment for segment in segments if segment.mask.any()], off_road)


@dataclass(frozen=True)
class Viewpoint:
    distance_m: float
    """Metres of road to the hazard approached."""
    x: float
    y: float
    yaw: float
    hazard: int
    """Index of the hazard approached in the trial's world."""


def approach_frames(
    scenario: Scenario, trial_index: int, distances_m: Sequence[float], kinds: Collection[str] | None = None
) -> Iterator[tuple[Viewpoint, Frame]]:
    """Frames of trial ``trial_index`` from its start line, ``distances_m`` of road before each hazard (of
    ``kinds`` only, when given), upright and heading along the road; rendered lazily, each with its own seeded
    sensor noise and the trial's JPEG compression, so the same arguments give the same frames."""
    trial = scenario.trial(trial_index)
    road = trial.world.road
    renderer = Renderer(trial.intrinsics, trial.mount)
    _, offset = road.to_road(trial.start[0], trial.start[1])
    for index, hazard in enumerate(trial.world.hazards):
        if kinds is not None and hazard.kind not in kinds:
            continue
        hazard_s, _ = road.to_road(hazard.x, hazard.y)
        for step, distance in enumerate(distances_m):
            s = float(hazard_s) - distance
            x, y = road.to_world(s, offset)
            viewpoint = Viewpoint(distance, float(x), float(y), float(road.centerline(s)[2]), index)
            rng = np.random.default_rng([scenario.seed, trial_index, index, step])
            frame = renderer.render(
                trial.world, trial.appearance, viewpoint.x, viewpoint.y, viewpoint.yaw, 0.0, rng, True
            )
            yield viewpoint, frame


def label_kinds(label: str) -> frozenset[str]:
    """The cue kinds a label names (``cue_kinds``), plus "sign" for any sign: the cues have no sign kind, but a VLM
    may name one and a prompted segmenter find it."""
    kinds = set(cue_kinds(label))
    if "sign" in (word.removesuffix("s") for word in label.lower().split()):
        kinds.add("sign")
    return frozenset(kinds)


@dataclass(frozen=True)
class FrameScore:
    distance_m: float
    iou: dict[str, float]
    """Per label present in the frame."""
    false_positive: dict[str, bool]
    """Per label absent from the frame: whether it was predicted anyway."""
    present: frozenset[str]
    recalled: frozenset[str]
    """Present labels whose kinds the reasoner all named."""
    named: int
    """Distinct labels named."""
    wrong: tuple[str, ...]
    """Those of them whose kinds are not all present."""
    degraded: bool
    road: RoadScore | None = None
    """None when the road is not looked for, or the frame has no ground truth of it."""
    distractors: dict[str, tuple[int, int]] = dataclasses.field(default_factory=dict)
    """Per distractor kind in view: (its pixels, those of them segmented as some hazard)."""


@dataclass(frozen=True)
class RoadScore:
    """Pixel counts on the near ground of one frame (module docstring: road surface)."""

    asphalt: int
    asphalt_marked: int
    """Asphalt pixels marked off the road."""
    verge: int
    """Pixels of ground beyond the asphalt's edges."""
    verge_found: int


def score_road(frame: Frame, off_road: np.ndarray | None) -> RoadScore | None:
    if frame.off_road is None:
        return None
    near = np.zeros(frame.off_road.shape, dtype=bool)
    near[round((1.0 - NEAR_ROWS) * near.shape[0]) :] = True
    ground = near & (frame.depth > 0) & (frame.instances == 0)
    marked = np.zeros(near.shape, dtype=bool) if off_road is None else off_road
    asphalt, verge = ground & ~frame.off_road, ground & frame.off_road
    return RoadScore(int(asphalt.sum()), int((asphalt & marked).sum()), int(verge.sum()), int((verge & marked).sum()))


def score_distractors(
    frame: Frame, distractors: Sequence[Distractor], perception: Perception
) -> dict[str, tuple[int, int]]:
    """Per distractor kind with ``MIN_PIXELS`` or more in view: its pixels, and those segmented as any hazard."""
    if frame.marks is None or not distractors:
        return {}
    predicted = np.logical_or.reduce(
        [segment.mask for segment in perception.segments] or [np.zeros_like(frame.marks, bool)]
    )
    ids = frame.marks.ravel().astype(np.intp)
    pixels = np.bincount(ids, minlength=len(distractors) + 1)
    hits = np.bincount(ids, weights=predicted.ravel(), minlength=len(distractors) + 1)
    scores: dict[str, tuple[int, int]] = {}
    for index, mark in enumerate(distractors, start=1):
        if pixels[index] >= MIN_PIXELS:
            seen, hit = scores.get(mark.kind, (0, 0))
            scores[mark.kind] = (seen + int(pixels[index]), hit + int(hits[index]))
    return scores


def segmented_as(
    segment_kinds: Sequence[tuple[np.ndarray, frozenset[str]]], kinds: frozenset[str], shape: tuple[int, ...]
) -> np.ndarray:
    """The pixels of the (mask, kinds named) segments that name only ``kinds``: what was segmented as them."""
    predicted = np.zeros(shape, dtype=bool)
    for mask, named in segment_kinds:
        if named and named <= kinds:
            predicted |= mask
    return predicted


def score_frame(frame: Frame, hazards: Sequence[Hazard], perception: Perception, distance_m: float) -> FrameScore:
    """One frame's ground truth against what was perceived in it (module docstring: Scoring)."""
    counts = np.bincount(frame.instances.ravel().astype(np.int64), minlength=len(hazards) + 1)
    visible = [index for index in range(len(hazards)) if counts[index + 1] >= MIN_PIXELS]
    too_small = np.isin(frame.instances, [index + 1 for index in range(len(hazards)) if index not in visible])
    truth: dict[str, np.ndarray] = {}
    for index in visible:
        mask = truth.setdefault(truth_label(hazards[index]), np.zeros(frame.instances.shape, dtype=bool))
        mask |= frame.instances == index + 1
    segment_kinds = [(segment.mask, label_kinds(segment.label)) for segment in perception.segments]
    iou, false_positive = {}, {}
    for label in LABELS:
        kinds = label_kinds(label)
        ignored = too_small.copy()
        for other, mask in truth.items():
            if other != label and label_kinds(other) & kinds:
                ignored |= mask
        predicted = segmented_as(segment_kinds, kinds, frame.instances.shape) & ~ignored
        if label in truth:
            iou[label] = float((predicted & truth[label]).sum() / (predicted | truth[label]).sum())
        else:
            false_positive[label] = int(predicted.sum()) >= MIN_PIXELS
    named_kinds = frozenset().union(*(label_kinds(label) for label in perception.named))
    present_kinds = frozenset().union(*(label_kinds(label) for label in truth))
    names = {label.lower(): label_kinds(label) for label in perception.named}
    return FrameScore(
        distance_m=distance_m,
        iou=iou,
        false_positive=false_positive,
        present=frozenset(truth),
        recalled=frozenset(label for label in truth if label_kinds(label) <= named_kinds),
        named=len(names),
        wrong=tuple(label for label, kinds in names.items() if not kinds or not kinds <= present_kinds),
        degraded=perception.degraded,
    )


def _road_summary(scores: Sequence[FrameScore]) -> dict[str, object] | None:
    roads = [score.road for score in scores if score.road is not None]
    if not roads:
        return None
    asphalt, verge = sum(road.asphalt for road in roads), sum(road.verge for road in roads)
    return {
        "frames": len(roads),
        "near_rows": NEAR_ROWS,
        "asphalt_marked_off_road": _ratio(sum(road.asphalt_marked for road in roads), asphalt),
        "verge_found": _ratio(sum(road.verge_found for road in roads), verge),
    }


def _distractor_summary(scores: Sequence[FrameScore]) -> dict[str, dict[str, object]]:
    """Per distractor kind: the frames showing it, those where ``MIN_PIXELS`` or more of it were segmented as a
    hazard (false-positive frames), and the share of its pixels so segmented, pooled."""
    summary: dict[str, dict[str, object]] = {}
    for kind in sorted({kind for score in scores for kind in score.distractors}):
        counts = [score.distractors[kind] for score in scores if kind in score.distractors]
        summary[kind] = {
            "frames": len(counts),
            "false_positive_frames": sum(hit >= MIN_PIXELS for _, hit in counts),
            "false_positive_pixels": _ratio(sum(hit for _, hit in counts), sum(seen for seen, _ in counts)),
        }
    return summary


def _ratio(part: float, whole: float) -> float | None:
    return part / whole if whole else None


def _mean(values: Sequence[float]) -> float | None:
    return float(np.mean(values)) if values else None


def _band(distance_m: float) -> str:
    return f"{distance_m:g}"


def _naming(scores: Sequence[FrameScore]) -> dict[str, object]:
    present = sum(len(score.present) for score in scores)
    recalled = sum(len(score.recalled) for score in scores)
    named = sum(score.named for score in scores)
    wrong = Counter(label for score in scores for label in score.wrong)
    correct = named - wrong.total()
    return {
        "frames": len(scores),
        "present": present,
        "recalled": recalled,
        "recall": _ratio(recalled, present),
        "named": named,
        "correct": correct,
        "precision": _ratio(correct, named),
        "wrongly_named": dict(wrong.most_common()),
    }


def _label_summary(label: str, scores: Sequence[FrameScore], distances_m: Sequence[float]) -> dict[str, object]:
    present = [score for score in scores if label in score.iou]
    absent = [score for score in scores if label in score.false_positive]
    false_positives = sum(score.false_positive[label] for score in absent)
    return {
        "frames_present": len(present),
        "mean_iou": _mean([score.iou[label] for score in present]),
        "frames_absent": len(absent),
        "false_positive_frames": false_positives,
        "false_positive_rate": _ratio(false_positives, len(absent)),
        "reasoner_recall": _ratio(sum(label in score.recalled for score in present), len(present)),
        "by_distance": {
            _band(distance): {
                "frames_present": len(band),
                "mean_iou": _mean([score.iou[label] for score in band]),
            }
            for distance in distances_m
            for band in ([score for score in present if score.distance_m == distance],)
        },
    }


def _notes(backends: Backends) -> list[str]:
    notes = []
    if backends.reasoner_model == HeuristicReasoner.model:
        notes.append(f"reasoner {HeuristicReasoner.model}: the embedded fixed rules, not a VLM")
    if backends.segmenter.name == ClassicalSegmenter.name:
        notes.append(
            f"segmenter {ClassicalSegmenter.name}: classical computer vision (not a learned model); it has no sign "
            "detector"
        )
    if backends.segmenter.name == LearnedSegmenter.name:
        notes.append(f"segmenter {LearnedSegmenter.name}: the embedded default, a small network of our own, not a VLM")
    return notes


def evaluate_perception(
    scenarios: Sequence[Scenario],
    trials: int = 5,
    distances_m: Sequence[float] = DISTANCES_M,
    backends: Backends | None = None,
    progress: bool = False,
    depth: DepthModel = "ideal",
) -> dict[str, object]:
    """The report over the first ``trials`` trials of each scenario (at most its own count); ``backends`` default
    to the configured ones; ``depth``: the depth sensor model the backends are given the frames' depth through."""
    if backends is None:
        with configured_backends() as configured:
            return evaluate_perception(scenarios, trials, distances_m, configured, progress, depth)
    scores = []
    for scenario in scenarios:
        count = min(trials, scenario.trials)
        for index in range(count):
            trial = scenario.trial(index)
            rng = np.random.default_rng([scenario.seed, index, 2])
            for viewpoint, frame in approach_frames(scenario, index, distances_m):
                sensed = sensed_depth(depth, frame.depth, frame.image, frame.intrinsics.fx, rng)
                perception = perceive(backends, dataclasses.replace(frame, depth=sensed), trial.start[3])
                score = score_frame(frame, trial.world.hazards, perception, viewpoint.distance_m)
                marks = score_distractors(frame, trial.world.distractors, perception)
                score = dataclasses.replace(score, distractors=marks)
                if backends.off_road is not None:
                    score = dataclasses.replace(score, road=score_road(frame, perception.off_road))
                scores.append(score)
            if progress:
                print(f"\r{scenario.name}: trial {index + 1}/{count}", end="", file=sys.stderr, flush=True)
        if progress:
            print(file=sys.stderr)
    return {
        "reasoner": backends.reasoner_model,
        "segmenter": backends.segmenter.name,
        "notes": _notes(backends),
        "scenarios": [scenario.name for scenario in scenarios],
        "trials": trials,
        "distances_m": list(distances_m),
        "min_pixels": MIN_PIXELS,
        "frames": len(scores),
        "degraded_frames": sum(score.degraded for score in scores),
        "labels": {label: _label_summary(label, scores, distances_m) for label in LABELS},
        "road_surface": _road_summary(scores),
        "depth": depth,
        "distractors": _distractor_summary(scores),
        "reasoner_naming": {
            "overall": _naming(scores),
            "by_distance": {
                _band(distance): _naming([score for score in scores if score.distance_m == distance])
                for distance in distances_m
            },
        },
    }


def _cell(value: object, digits: str = ".2f") -> str:
    return "-" if value is None else format(value, digits)


def perception_table(report: dict[str, object]) -> str:
    """The report for people: a row per label (segmenter IoU by distance, false positives, reasoner recall), then
    the reasoner's recall and precision by distance."""
    bands = [_band(distance) for distance in report["distances_m"]]  # type: ignore[attr-defined]
    lines = [
        f"perception on {report['frames']} rendered frames of {len(report['scenarios'])} scenarios "  # type: ignore[arg-type]
        f"(up to {report['trials']} trials, {' / '.join(bands)} m before each hazard); "
        f"reasoner {report['reasoner']}, segmenter {report['segmenter']}, depth sensor {report['depth']}",
        *(f"  note: {note}" for note in report["notes"]),  # type: ignore[attr-defined]
        "IoU: the segmenter's, mean over the frames showing the label, then by distance; FP frames: frames without "
        "the label where it was segmented anyway; named: the share of the label's frames the reasoner named it in",
        "",
        f"{'label':<22}{'frames':>7}{'IoU':>7}"
        + "".join(f"{'@' + band + ' m':>8}" for band in bands)
        + f"{'FP frames':>16}{'named':>8}",
    ]
    for label, row in report["labels"].items():  # type: ignore[attr-defined]
        by_distance = row["by_distance"]
        false_positives = f"{row['false_positive_frames']}/{row['frames_absent']}"
        lines.append(
            f"{label:<22}{row['frames_present']:>7}{_cell(row['mean_iou']):>7}"
            + "".join(f"{_cell(by_distance[band]['mean_iou']):>8}" for band in bands)
            + f"{false_positives + ' (' + _cell(row['false_positive_rate'], '.0%') + ')':>16}"
            + f"{_cell(row['reasoner_recall'], '.0%'):>8}"
        )
    naming = report["reasoner_naming"]
    lines += ["", f"{'reasoner naming':<22}{'frames':>7}{'recall':>18}{'precision':>18}"]
    for name, row in [("all", naming["overall"]), *((band + " m", naming["by_distance"][band]) for band in bands)]:  # type: ignore[index]
        recall = f"{_cell(row['recall'])} ({row['recalled']}/{row['present']})"
        precision = f"{_cell(row['precision'])} ({row['correct']}/{row['named']})"
        wrong = ", ".join(f"{label} {count}" for label, count in row["wrongly_named"].items())
        line = f"{name:<22}{row['frames']:>7}{recall:>18}{precision:>18}"
        lines.append(f"{line}  wrongly named: {wrong}" if wrong else line)
    distractors: dict[str, dict[str, object]] = report.get("distractors") or {}  # type: ignore[assignment]
    if distractors:
        lines += ["", f"{'distractor (no hazard)':<22}{'frames':>7}{'FP frames':>12}{'FP pixels':>12}"]
        for kind, row in distractors.items():
            lines.append(
                f"{kind:<22}{row['frames']:>7}{row['false_positive_frames']:>12}"
                f"{_cell(row['false_positive_pixels'], '.1%'):>12}"
            )
    road = report.get("road_surface")
    if road:
        lines += [
            "",
            f"road surface, on the ground in the lower {road['near_rows']:.0%} of {road['frames']} frames: "  # type: ignore[index]
            f"{_cell(road['asphalt_marked_off_road'], '.1%')} of the asphalt marked off the road, "  # type: ignore[index]
            f"{_cell(road['verge_found'], '.1%')} of the verge found",  # type: ignore[index]
        ]
    return "\n".join(lines)


def perception_command(args: argparse.Namespace) -> int:
    """``aras perception``: every scenario (or those given), a table or one JSON object, and ``--out`` JSON."""
    paths = args.scenarios or sorted(SCENARIO_DIR.glob("*.json"))
    try:
        scenarios = [load_scenario(path) for path in paths]
    except ScenarioError as error:
        print(f"aras perception: {error}", file=sys.stderr)
        return 2
    report = evaluate_perception(scenarios, trials=args.trials, progress=True, depth=args.depth)
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "perception.json").write_text(json.dumps(report, indent=2))
    print(json.dumps(report) if args.json else perception_table(report))
    return 0
