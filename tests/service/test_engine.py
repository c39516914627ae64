"""The worker's risk-map pipeline: where depth comes from, and what a segmenter's empty answer means."""

from __future__ import annotations

import numpy as np
import pytest

from service.backends.base import DepthMap
from service.core.fusion import FusionWeights
from service.engine import DeviceEngine, LabelledRisk, RiskmapJob
from service.settings import Settings
from service.synthetic import Pothole, road_frame, road_scene

SCENE = road_scene([Pothole(x=11.0, y=0.0, semi_x=0.8, semi_y=0.6, depth=0.08)])
FRAME = road_frame(SCENE)


class FixedDepth:
    name = "fixed"

    def __init__(self, depth: np.ndarray, metric: bool) -> None:
        self.result = DepthMap(depth, metric)

    def estimate(self, frame: np.ndarray) -> DepthMap:
        assert frame.shape[:2] == self.result.depth.shape
        return self.result


def _job(depth: np.ndarray | None = None, intrinsics=SCENE.intrinsics, labels=("pothole",)) -> RiskmapJob:
    hazards = [LabelledRisk(label, 0.7) for label in labels]
    return RiskmapJob(FRAME, hazards, FusionWeights(), depth, intrinsics)


@pytest.fixture(scope="module")
def engine() -> DeviceEngine:
    return DeviceEngine("cpu", Settings(segmenter="classical"))  # SCENE is drawn for the classical cues


def test_an_estimated_metric_depth_measures_the_pothole(engine: DeviceEngine):
    engine.depth_estimator = FixedDepth(SCENE.depth, metric=True)
    try:
        (outcome,) = engine.riskmap([_job()])
    finally:
        engine.depth_estimator = None
    assert outcome.depth_status == ["ok"]
    assert outcome.hazards[0].depth_m == pytest.approx(0.08, abs=0.01)


def test_relative_depth_gives_no_centimetres(engine: DeviceEngine):
    engine.depth_estimator = FixedDepth(SCENE.depth, metric=False)
    try:
        (outcome,) = engine.riskmap([_job()])
    finally:
        engine.depth_estimator = None
    assert outcome.depth_status == ["relative-depth"] and outcome.hazards[0].depth_m is None


def test_a_provided_depth_wins_and_needs_intrinsics(engine: DeviceEngine):
    (with_depth,) = engine.riskmap([_job(depth=SCENE.depth)])
    assert with_depth.depth_status == ["ok"]
    (without_intrinsics,) = engine.riskmap([_job(depth=SCENE.depth, intrinsics=None)])
    assert without_intrinsics.depth_status == ["no-intrinsics"]
    (no_depth,) = engine.riskmap([_job()])
    assert no_depth.depth_status == ["no-depth"] and no_depth.hazards[0].depth_score == 0.0


def test_labels_without_a_region_are_unlocalized(engine: DeviceEngine):
    (outcome,) = engine.riskmap([_job(labels=("pothole", "oil slick"))])
    assert [h.label for h in outcome.hazards] == ["pothole"]
    assert outcome.unlocalized == ["oil slick"]


@pytest.mark.parametrize(
    ("values", "missing"),
    [
        ({"reasoner": "openai"}, "ARAS_OPENAI_BASE_URL, ARAS_OPENAI_MODEL"),
        ({"segmenter": "grounded-sam", "gdino_path": "/models/gdino"}, "ARAS_SAM_PATH"),
        ({"depth": "depth-anything"}, "ARAS_DEPTH_MODEL_PATH"),
    ],
)
def test_a_chosen_backend_must_be_configured(values: dict, missing: str):
    with pytest.raises(ValueError, match=missing):
        Settings(**values)


def test_the_known_hazards_are_mapped_even_when_the_reasoner_names_none(engine: DeviceEngine):
    job = RiskmapJob(FRAME, [], FusionWeights(), SCENE.depth, SCENE.intrinsics, also_look_for=("pothole", "puddle"))
    outcome = engine.riskmap([job])[0]
    assert [hazard.label for hazard in outcome.hazards] == ["pothole"]
    assert outcome.hazards[0].vlm_score == 0.0  # found, not named: no contextual term
    assert outcome.unlocalized == []  # only what the reasoner named can be unlocalized


def _with_a_verge(frame: np.ndarray) -> np.ndarray:
    """The frame with grass over the right quarter of the ground: the road ends there."""
    verged = frame.copy()
    verged[200:, 480:] = (55, 112, 66)
    return verged


def test_pixels_off_the_road_cost_the_off_road_weight_and_the_hazard_stays_dearer(engine: DeviceEngine):
    job = RiskmapJob(
        _with_a_verge(FRAME), [LabelledRisk("pothole", 0.7)], FusionWeights(), SCENE.depth, SCENE.intrinsics
    )
    (outcome,) = engine.riskmap([job])
    assert outcome.road is not None and outcome.road.seen and outcome.road.cost == FusionWeights().off_road
    assert outcome.road.ratio == pytest.approx((360 - 200) * (640 - 480) / (360 * 640), rel=0.1)
    assert outcome.cost[300, 600] == pytest.approx(FusionWeights().off_road) and outcome.cost[300, 300] == 0.0
    assert outcome.hazards[0].total > FusionWeights().off_road


def test_the_road_surface_can_be_switched_off():
    job = RiskmapJob(_with_a_verge(FRAME), [], FusionWeights(), None, None)
    (outcome,) = DeviceEngine("cpu", Settings(road_surface="none", segmenter="classical")).riskmap([job])
    assert outcome.road is None and not outcome.cost.any()
