from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from service.backends.base import Reasoner, Segment, Segmenter
from service.backends.classical import ClassicalSegmenter, cue_kinds
from service.backends.cues import ROAD_TOP, _median_count, _road_level, find_cues
from service.backends.heuristic import HeuristicReasoner, learned_cue_source
from service.core.errors import InputError

H, W = 360, 640
POTHOLE = ((320, 290), (60, 22))
PUDDLE = ((180, 240), (70, 14))
GRAVEL = (420, 220, 120, 60)
CONE_BASE = (560, 330)


def _road(seed: int = 0) -> np.ndarray:
    """A blue sky, lighter towards the horizon at mid-height, over mid-grey asphalt with mild noise."""
    frame = np.empty((H, W, 3), np.uint8)
    rows = np.arange(H // 2)[:, None]
    frame[: H // 2] = np.stack([235 - rows // 3, 200 - rows // 4, np.full_like(rows, 150)], axis=-1)
    noise = np.random.default_rng(seed).normal(0.0, 6.0, (H - H // 2, W, 1))
    frame[H // 2 :] = np.clip(np.array([118, 120, 122]) + noise, 0, 255).astype(np.uint8)
    return frame


def _ellipse_mask(center: tuple[int, int], axes: tuple[int, int]) -> np.ndarray:
    mask = np.zeros((H, W), np.uint8)
    cv2.ellipse(mask, center, axes, 0, 0, 360, 1, -1)
    return mask.astype(bool)


def _with_pothole(frame: np.ndarray, center: tuple[int, int] = POTHOLE[0]) -> np.ndarray:
    frame = frame.copy()
    cv2.ellipse(frame, center, POTHOLE[1], 0, 0, 360, (45, 45, 48), -1)
    return frame


def _with_puddle(frame: np.ndarray) -> np.ndarray:
    frame = frame.copy()
    cv2.ellipse(frame, *PUDDLE, 0, 0, 360, (215, 205, 195), -1)  # smooth, bright, a touch of sky blue
    return frame


def _with_gravel(frame: np.ndarray) -> np.ndarray:
    frame = frame.copy()
    rng = np.random.default_rng(1)
    x, y, width, height = GRAVEL
    for _ in range(900):
        grey = int(rng.integers(60, 200))
        center = (x + int(rng.integers(0, width)), y + int(rng.integers(0, height)))
        cv2.circle(frame, center, int(rng.integers(1, 3)), (grey, grey, grey), -1)
    return frame


def _with_cone(frame: np.ndarray, base: tuple[int, int] = CONE_BASE) -> np.ndarray:
    frame = frame.copy()
    x, y = base
    cv2.fillPoly(frame, [np.array([[x - 18, y], [x + 18, y], [x, y - 60]], np.int32)], (0, 120, 255))
    return frame


def _jpeg(frame: np.ndarray, quality: int = 80) -> np.ndarray:
    ok, buffer = cv2.imencode(".jpg", frame, [cv2.IMWRITE_JPEG_QUALITY, quality])
    assert ok
    return cv2.imdecode(buffer, cv2.IMREAD_COLOR)


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / (a | b).sum())


_FULL_SCENE = _with_cone(_with_gravel(_with_puddle(_with_pothole(_road()))))


def _risks(frame: np.ndarray, speed: float = 10.0, lean: float = 0.0) -> dict[str, float]:
    return {hazard.label: hazard.risk for hazard in HeuristicReasoner().reason(frame, speed, lean).hazards}


def test_the_defaults_implement_the_protocols_and_say_they_are_not_vlms():
    reasoner: Reasoner = HeuristicReasoner()
    segmenter: Segmenter = ClassicalSegmenter()
    assert "heuristic" in reasoner.model and reasoner.prompt_version == "rules-v1"
    assert segmenter.name == "classical-cv"
    reasoning = reasoner.reason(_with_pothole(_road()), 10.0, 0.0)
    assert reasoning.hazards and not reasoning.degraded
    assert all("not a VLM" in hazard.reasoning for hazard in reasoning.hazards)
    assert "not a VLM" in reasoning.summary


@pytest.mark.parametrize("compress", [False, True], ids=["raw", "jpeg-q80"])
def test_the_pothole_is_named_and_segmented_where_it_was_drawn(compress: bool):
    frame = _with_pothole(_road())
    frame = _jpeg(frame) if compress else frame
    assert list(_risks(frame)) == ["pothole"]
    segments = ClassicalSegmenter().segment(frame, ["pothole"])
    assert len(segments) == 1
    assert segments[0].label == "pothole"
    assert segments[0].mask.shape == (H, W) and segments[0].mask.dtype == bool
    assert _iou(segments[0].mask, _ellipse_mask(*POTHOLE)) > 0.5
    assert 0.5 < segments[0].confidence <= 1.0


@pytest.mark.parametrize(
    ("draw", "kind"),
    [(_with_puddle, "puddle"), (_with_gravel, "gravel"), (_with_cone, "traffic cone")],
)
def test_each_hazard_is_named(draw, kind: str):
    assert list(_risks(draw(_road()))) == [kind]


def test_all_hazards_in_one_frame_are_named_and_placed():
    frame = _with_cone(_with_gravel(_with_puddle(_with_pothole(_road()))))
    for candidate in (frame, _jpeg(frame)):
        cues = find_cues(candidate)
        assert [cue.kind for cue in cues] == ["pothole", "puddle", "gravel", "traffic cone"]
        centroids = [cue.centroid for cue in cues]
        gravel_center = (GRAVEL[0] + GRAVEL[2] / 2, GRAVEL[1] + GRAVEL[3] / 2)
        expected = [POTHOLE[0], PUDDLE[0], gravel_center, (CONE_BASE[0], CONE_BASE[1] - 20)]
        np.testing.assert_allclose(centroids, expected, atol=8)
        assert all(0.0 <= cue.strength <= 1.0 and 0.0 < cue.area_ratio < 0.05 for cue in cues)


@pytest.mark.parametrize("seed", range(3))
def test_a_plain_road_has_no_hazards(seed: int):
    for frame in (_road(seed), _jpeg(_road(seed), quality=60)):
        reasoning = HeuristicReasoner().reason(frame, 15.0, 0.3)
        assert reasoning.hazards == []
        assert "road looks clear" in reasoning.summary
        assert ClassicalSegmenter().segment(frame, ["pothole", "puddle", "gravel", "traffic cone"]) == []


def test_dark_blobs_above_the_horizon_are_not_potholes_but_cones_count_anywhere():
    frame = _road()
    horizon = int(ROAD_TOP * H)
    cv2.ellipse(frame, (200, horizon - 40), (50, 20), 0, 0, 360, (40, 40, 40), -1)  # wholly above the road band
    cv2.ellipse(frame, (450, horizon), (50, 20), 0, 0, 360, (40, 40, 40), -1)  # reaching down across its top
    assert _risks(frame) == {}
    assert list(_risks(_with_cone(frame, base=(420, 120)))) == ["traffic cone"]


def test_steep_lane_paint_is_not_a_puddle():
    frame = _road()
    for step in range(3):  # dashes of a lane line running towards the vanishing point, wider when nearer
        top = (300 - 40 * step, 195 + 55 * step)
        cv2.line(frame, top, (top[0] - 15, top[1] + 40), (235, 235, 235), 6 + 2 * step)
    assert _risks(frame) == {}
    assert list(_risks(_with_puddle(frame))) == ["puddle"]


def test_pothole_risk_rises_with_speed():
    frame = _with_pothole(_road())
    slow, fast = _risks(frame, speed=3.0)["pothole"], _risks(frame, speed=18.0)["pothole"]
    assert fast > slow + 0.2


def _with_far_edge_lines(frame: np.ndarray) -> np.ndarray:
    """Thin painted lines towards the horizon, as a road's edge lines are seen far off: one or two pixels wide."""
    frame = frame.copy()
    for start, end, width in (((0, 300), (300, 185), 1), ((640, 320), (340, 185), 2)):
        cv2.line(frame, start, end, (205, 205, 205), width, cv2.LINE_AA)
    return frame


def test_thin_lines_are_not_gravel_but_stones_beside_them_are():
    lined = _jpeg(_with_far_edge_lines(_road()))
    assert [cue.kind for cue in find_cues(lined)] == []
    (gravel,) = [cue for cue in find_cues(_jpeg(_with_gravel(_with_far_edge_lines(_road())))) if cue.kind == "gravel"]
    x, y, width, height = GRAVEL
    assert x <= gravel.centroid[0] <= x + width and y <= gravel.centroid[1] <= y + height


@pytest.mark.parametrize(("draw", "kind"), [(_with_puddle, "puddle"), (_with_gravel, "gravel")])
def test_traction_hazards_get_riskier_with_lean(draw, kind: str):
    frame = draw(_road())
    upright = _risks(frame, lean=0.0)[kind]
    assert _risks(frame, lean=math.radians(35))[kind] > upright + 0.2
    assert _risks(frame, lean=-math.radians(35))[kind] == _risks(frame, lean=math.radians(35))[kind]


def test_a_cone_raises_the_risk_of_the_surface_hazards():
    frame = _with_pothole(_road())
    alone = _risks(frame, speed=3.0)
    with_roadwork = _risks(_with_cone(frame), speed=3.0)
    # The cone shares rows with the pothole, so it moves their road level, and the pothole's contrast, a little.
    assert with_roadwork["pothole"] == pytest.approx(alone["pothole"] + 0.15, abs=0.005)
    assert set(with_roadwork) == {"pothole", "traffic cone"}


def test_the_reasoning_states_the_rule_and_its_numbers():
    hazard = HeuristicReasoner().reason(_with_pothole(_road()), 18.0, 0.0).hazards[0]
    assert "18.0 m/s" in hazard.reasoning
    assert f"= {hazard.risk:.2f}" in hazard.reasoning


@settings(max_examples=25, deadline=None)
@given(speed=st.floats(-5.0, 80.0), lean=st.floats(-1.2, 1.2))
def test_risks_stay_in_the_unit_interval(speed: float, lean: float):
    for hazard in HeuristicReasoner().reason(_FULL_SCENE, speed, lean).hazards:
        assert 0.0 <= hazard.risk <= 1.0


def test_the_backends_are_deterministic():
    reasoner, segmenter = HeuristicReasoner(), ClassicalSegmenter()
    first, second = reasoner.reason(_FULL_SCENE, 12.0, 0.4), reasoner.reason(_FULL_SCENE.copy(), 12.0, 0.4)
    assert first.hazards == second.hazards and first.summary == second.summary and first.details == second.details
    labels = ["pothole", "puddle", "gravel", "cone"]
    masks = [segment.mask for segment in segmenter.segment(_FULL_SCENE, labels)]
    again = [segment.mask for segment in segmenter.segment(_FULL_SCENE.copy(), labels)]
    assert len(masks) == 4 and all(np.array_equal(a, b) for a, b in zip(masks, again))


def test_the_summary_counts_what_was_found():
    frame = _with_pothole(_with_pothole(_road(), center=(150, 320)))
    reasoning = HeuristicReasoner().reason(_with_gravel(frame), 10.0, 0.0)
    assert "found 2 potholes, 1 gravel patch" in reasoning.summary
    assert [cue["kind"] for cue in reasoning.details["cues"]] == ["pothole", "pothole", "gravel"]  # type: ignore[index]


def test_the_segmenter_maps_synonyms_and_keeps_the_requested_label():
    segmenter = ClassicalSegmenter()
    segments = segmenter.segment(_FULL_SCENE, ["Traffic  Cones", "water-filled pothole", "elephant"])
    assert [(segment.label, segment.confidence > 0) for segment in segments] == [
        ("Traffic  Cones", True),
        ("water-filled pothole", True),
        ("water-filled pothole", True),
    ]
    assert _iou(segments[1].mask, _ellipse_mask(*POTHOLE)) > 0.5
    assert _iou(segments[2].mask, _ellipse_mask(*PUDDLE)) > 0.5
    assert segmenter.segment(_FULL_SCENE, ["elephant"]) == []
    assert cue_kinds("cone") == ("traffic cone",) and cue_kinds("Water") == ("puddle",) and cue_kinds("car") == ()


def test_the_segmenter_confidence_is_the_cue_strength():
    cues = find_cues(_FULL_SCENE)
    segments = ClassicalSegmenter().segment(_FULL_SCENE, ["pothole", "puddle", "gravel", "traffic cone"])
    assert [segment.confidence for segment in segments] == [cue.strength for cue in cues]


def test_large_frames_give_frame_sized_masks_in_the_same_place():
    large = cv2.resize(_FULL_SCENE, (W * 2, H * 2), interpolation=cv2.INTER_LINEAR)
    segments = ClassicalSegmenter().segment(large, ["pothole"])
    assert len(segments) == 1 and segments[0].mask.shape == (2 * H, 2 * W)
    expected = cv2.resize(_ellipse_mask(*POTHOLE).view(np.uint8), (W * 2, H * 2), interpolation=cv2.INTER_NEAREST)
    assert _iou(segments[0].mask, expected.astype(bool)) > 0.5


@pytest.mark.parametrize("shape", [(1, 1, 3), (4, 7, 3), (30, 20, 3)])
def test_tiny_frames_are_analysed_without_error(shape: tuple[int, int, int]):
    assert find_cues(np.full(shape, 120, np.uint8)) == []


@pytest.mark.parametrize("frame", [np.zeros((H, W), np.uint8), np.zeros((H, W, 3), np.float32), np.zeros((0, W, 3))])
def test_a_malformed_frame_is_an_input_error(frame: np.ndarray):
    with pytest.raises(InputError):
        find_cues(frame)


def test_a_non_finite_state_is_an_input_error():
    with pytest.raises(InputError, match="speed"):
        HeuristicReasoner().reason(_road(), math.nan, 0.0)


def test_a_puddle_in_a_pothole_is_also_a_water_filled_pothole():
    frame = _road()
    cv2.ellipse(frame, (320, 290), (70, 24), 0, 0, 360, (45, 45, 48), -1)  # the hole
    cv2.ellipse(frame, (320, 290), (40, 12), 0, 0, 360, (215, 205, 195), -1)  # water standing in it
    hazards = {h.label: h for h in HeuristicReasoner().reason(frame, 10.0, 0.0).hazards}
    assert {"pothole", "puddle", "water-filled pothole"} <= set(hazards)
    filled = hazards["water-filled pothole"]
    assert filled.risk > max(hazards["pothole"].risk, hazards["puddle"].risk)
    assert "not a VLM" in filled.reasoning
    masks = ClassicalSegmenter().segment(frame, ["water-filled pothole"])
    assert masks and masks[0].mask.any()


def test_a_puddle_apart_from_a_pothole_is_not_water_filled():
    hazards = HeuristicReasoner().reason(_with_puddle(_with_pothole(_road())), 10.0, 0.0).hazards
    labels = {h.label for h in hazards}
    assert {"pothole", "puddle"} <= labels and "water-filled pothole" not in labels


@pytest.mark.parametrize("seed", range(4))
def test_the_cues_medians_are_numpys(seed):
    rng = np.random.default_rng(seed)
    values = rng.integers(0, 1021, size=(1 + seed, 2 * seed + 3)).astype(np.int16)  # odd and even counts
    assert _median_count(values) == float(np.median(values))
    levels = rng.integers(0, 256, size=(5, 6 + seed), dtype=np.uint8)
    np.testing.assert_array_equal(_road_level(levels), np.median(levels, axis=1, keepdims=True).astype(np.float32))


class _GivenSegments:
    """A segmenter that finds the segments it was given, of the labels asked for, and records the depth asked with."""

    name = "given-segments (a test stand-in)"

    def __init__(self, segments: list[Segment]) -> None:
        self.segments, self.depths = segments, []

    def segment(self, frame: np.ndarray, labels, depth=None) -> list[Segment]:
        self.depths.append(depth)
        return [segment for segment in self.segments if segment.label in labels]


def test_on_the_learned_segmenter_the_rules_score_its_regions_signs_and_water_filled_potholes_included():
    frame = _road()
    hole, sign = np.zeros(frame.shape[:2], bool), np.zeros(frame.shape[:2], bool)
    hole[250:270, 100:160] = True
    sign[120:150, 500:520] = True
    segmenter = _GivenSegments([Segment("water-filled pothole", hole, 0.8), Segment("roadwork sign", sign, 0.6)])
    reasoner = HeuristicReasoner(learned_cue_source(segmenter))
    reasoning = reasoner.reason(frame, 10.0, 0.0)
    risks = {hazard.label: hazard.risk for hazard in reasoning.hazards}
    assert set(risks) == {"pothole", "puddle", "roadwork sign", "water-filled pothole"}
    # pothole: 0.30 + 0.40·0.8 + 0.30·(10 / 20) + 0.15, the sign marking roadwork; sign: 0.30 + 0.30·0.6 + 0.20·0.5
    assert risks["pothole"] == pytest.approx(0.92) and risks["roadwork sign"] == pytest.approx(0.58)
    assert risks["water-filled pothole"] == pytest.approx(min(max(risks["pothole"], risks["puddle"]) + 0.15, 1.0))
    assert segmenter.depths == [None]  # /reason has no depth
    assert "not a VLM" in reasoning.summary and segmenter.name in reasoning.summary
    assert all("not a VLM" in hazard.reasoning for hazard in reasoning.hazards)
    assert reasoner.prompt_version != HeuristicReasoner().prompt_version  # cached apart from the classical cues'
