"""The transformers backends (Grounded-SAM, Depth Anything) on tiny random-weight checkpoints saved by the tests.

Random weights detect arbitrary things, so detections are forced with zero thresholds (every query passes, and its
phrase holds the whole prompt) or ruled out with a threshold no sigmoid score exceeds; the assertions are the
backends' contracts, not what they find.
"""

from __future__ import annotations

import re
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from transformers import SamModel, SamProcessor
from transformers.modeling_outputs import DepthEstimatorOutput

from service.backends.depth_anything import DepthAnythingEstimator, relative_depth
from service.backends.grounded_sam import GroundedSamSegmenter, _Detection, phrase_labels, prompt
from service.backends.local_models import ModelLoadError
from tests.service.tiny_models import go_offline, save_tiny_depth_anything, save_tiny_grounding_dino, save_tiny_sam

DEVICES = ["cpu", *(["cuda"] if torch.cuda.is_available() else [])]
LABELS = ["pothole", "puddle", "traffic cone"]
FRAME = np.random.default_rng(0).integers(0, 256, size=(48, 80, 3), dtype=np.uint8)
"""Not square, so a swapped height and width shows."""


@pytest.fixture(scope="module")
def gdino_path(tmp_path_factory: pytest.TempPathFactory) -> str:
    return save_tiny_grounding_dino(tmp_path_factory.mktemp("gdino"))


@pytest.fixture(scope="module")
def sam_path(tmp_path_factory: pytest.TempPathFactory) -> str:
    return save_tiny_sam(tmp_path_factory.mktemp("sam"))


@pytest.fixture(scope="module", params=[False, True], ids=["relative", "metric"])
def depth_path(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> tuple[str, bool]:
    return save_tiny_depth_anything(tmp_path_factory.mktemp("depth"), metric=request.param), request.param


@pytest.fixture(autouse=True)
def offline(monkeypatch: pytest.MonkeyPatch) -> None:
    go_offline(monkeypatch)


@pytest.fixture(params=DEVICES)
def device(request: pytest.FixtureRequest) -> str:
    return request.param


@pytest.mark.parametrize(
    ("phrase", "expected"),
    [
        ("pothole puddle", ["pothole", "puddle"]),  # merged
        ("traffic", ["traffic cone"]),  # part of a label
        ("cone", ["traffic cone"]),
        ("Traffic Cone.", ["traffic cone"]),
        ("pothole. puddle. traffic cone. [SEP]", LABELS),  # the whole prompt, as with text_threshold=0
        ("gravel", []),  # unrelated
        ("[SEP]", []),
        ("", []),
    ],
)
def test_phrases_map_to_the_labels_whose_words_they_share(phrase: str, expected: list[str]) -> None:
    assert phrase_labels(phrase, LABELS) == expected


def test_prompt_is_lower_case_phrases_each_ended_by_a_dot() -> None:
    assert prompt(["Pothole", "traffic  cone", "puddle"]) == "pothole. traffic cone. puddle."


def test_one_segment_per_requested_label_in_order(gdino_path: str, sam_path: str, device: str) -> None:
    segmenter = GroundedSamSegmenter(gdino_path, sam_path, device, box_threshold=0.0, text_threshold=0.0)
    segments = segmenter.segment(FRAME, ["traffic cone", "pothole", "traffic cone", "puddle"])
    assert [segment.label for segment in segments] == ["traffic cone", "pothole", "puddle"]
    for segment in segments:
        assert segment.mask.dtype == bool
        assert segment.mask.shape == FRAME.shape[:2]
        assert 0.0 < segment.confidence <= 1.0  # every query passed, and its phrase names every label


def test_a_label_is_the_union_of_its_boxes_masks_with_the_best_score(
    gdino_path: str, sam_path: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Real boxes and SAM masks, but the phrases overridden: box 0 is a pothole, 1 both, 2 a puddle."""
    segmenter = GroundedSamSegmenter(gdino_path, sam_path, "cpu", box_threshold=0.0, text_threshold=0.0)
    found = segmenter._detect(FRAME[..., ::-1].copy(), LABELS)
    named = [["pothole"], ["pothole", "puddle"], ["puddle"]]
    detections = [replace(detection, labels=labels) for detection, labels in zip(found, named)]
    masks: list[np.ndarray] = []
    sam_masks = segmenter._masks

    def spy_masks(image: np.ndarray, boxes: list[list[float]]) -> np.ndarray:
        masks.append(sam_masks(image, boxes))
        return masks[-1]

    def fixed_detections(image: np.ndarray, labels: list[str]) -> list[_Detection]:
        np.testing.assert_array_equal(image, FRAME[..., ::-1])  # the models are handed RGB
        return detections

    monkeypatch.setattr(segmenter, "_detect", fixed_detections)
    monkeypatch.setattr(segmenter, "_masks", spy_masks)
    pothole, puddle, cone = segmenter.segment(FRAME, LABELS)
    (box_masks,) = masks  # SAM ran once, on the three boxes
    assert box_masks.shape == (3, *FRAME.shape[:2])
    np.testing.assert_array_equal(pothole.mask, box_masks[0] | box_masks[1])
    np.testing.assert_array_equal(puddle.mask, box_masks[1] | box_masks[2])
    assert pothole.confidence == max(detections[0].score, detections[1].score)
    assert puddle.confidence == max(detections[1].score, detections[2].score)
    assert not cone.mask.any() and cone.confidence == 0.0


def test_each_box_gets_the_multimask_output_sam_rates_best(gdino_path: str, sam_path: str) -> None:
    segmenter = GroundedSamSegmenter(gdino_path, sam_path, "cpu")
    boxes = [[4.0, 4.0, 40.0, 30.0], [30.0, 10.0, 78.0, 46.0]]
    processor = SamProcessor.from_pretrained(sam_path, local_files_only=True)
    model = SamModel.from_pretrained(sam_path, local_files_only=True).eval()
    image = FRAME[..., ::-1].copy()  # what the segmenter hands SAM: RGB
    inputs = processor(images=image, input_boxes=[boxes], return_tensors="pt")
    with torch.inference_mode():
        outputs = model(pixel_values=inputs["pixel_values"], input_boxes=inputs["input_boxes"])
    every = processor.post_process_masks(outputs.pred_masks, inputs["original_sizes"], inputs["reshaped_input_sizes"])
    best = outputs.iou_scores[0].argmax(dim=-1)
    expected = every[0][torch.arange(len(boxes)), best].numpy()
    assert outputs.pred_masks.shape[2] == 3  # three candidates a box, so there is a choice to make
    np.testing.assert_array_equal(segmenter._masks(image, boxes), expected)


@pytest.mark.parametrize(
    ("box_threshold", "text_threshold"),
    [(1.0, 0.25), (0.0, 1.0)],  # no box passes; boxes pass but no phrase (so no label) is left to them
    ids=["no-box", "no-phrase"],
)
def test_nothing_found_gives_empty_masks_without_running_sam(
    gdino_path: str, sam_path: str, box_threshold: float, text_threshold: float, monkeypatch: pytest.MonkeyPatch
) -> None:
    segmenter = GroundedSamSegmenter(gdino_path, sam_path, "cpu", box_threshold, text_threshold)

    def no_sam(*args: object, **kwargs: object) -> None:
        raise AssertionError("SAM ran without a box")

    monkeypatch.setattr(segmenter._sam, "forward", no_sam)
    segments = segmenter.segment(FRAME, LABELS)
    assert [segment.label for segment in segments] == LABELS
    for segment in segments:
        assert segment.mask.shape == FRAME.shape[:2] and not segment.mask.any()
        assert segment.confidence == 0.0


def test_no_labels_no_segments(gdino_path: str, sam_path: str) -> None:
    assert GroundedSamSegmenter(gdino_path, sam_path, "cpu").segment(FRAME, []) == []


def test_depth_is_frame_sized_float32_and_metric_as_configured(depth_path: tuple[str, bool], device: str) -> None:
    path, metric = depth_path
    estimator = DepthAnythingEstimator(path, device)
    depth_map = estimator.estimate(FRAME)
    assert depth_map.metric is metric and estimator.metric is metric
    assert depth_map.depth.dtype == np.float32
    assert depth_map.depth.shape == FRAME.shape[:2]
    assert np.isfinite(depth_map.depth).all()
    if metric:  # sigmoid × max_depth, give or take the bicubic resize's overshoot
        assert (depth_map.depth > -1.0).all() and (depth_map.depth < 81.0).all()
    else:
        assert (depth_map.depth >= 1.0).all()


def test_relative_depth_decreases_with_disparity() -> None:
    disparity = np.array([[4.0, 2.0, 1.0, 0.5, 0.0, -0.1]], dtype=np.float32)
    depth = relative_depth(disparity)
    assert depth.dtype == np.float32
    np.testing.assert_allclose(depth, [[1.0, 2.0, 4.0, 8.0, 1000.0, 1000.0]], rtol=1e-6)
    np.testing.assert_allclose(relative_depth(np.zeros((2, 2), np.float32)), 1000.0, rtol=1e-6)  # all at the cap


def test_relative_estimates_put_low_disparity_farther(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The model's raw output rises left to right (right is nearer), so the estimate must fall left to right."""
    estimator = DepthAnythingEstimator(save_tiny_depth_anything(tmp_path, metric=False), "cpu")

    def rising_disparity(pixel_values: torch.Tensor, **kwargs: object) -> DepthEstimatorOutput:
        height, width = pixel_values.shape[-2:]
        return DepthEstimatorOutput(predicted_depth=torch.linspace(1.0, 2.0, width).expand(1, height, width))

    monkeypatch.setattr(estimator._model, "forward", rising_disparity)
    depth = estimator.estimate(FRAME).depth
    assert (np.diff(depth.mean(axis=0)) < 0).all()
    assert np.ptp(depth, axis=0).max() < 1e-4  # and stays the same down each column


@pytest.mark.parametrize("broken", ["missing", "empty"])
def test_unloadable_checkpoints_name_their_setting_and_path(
    gdino_path: str, sam_path: str, tmp_path: Path, broken: str
) -> None:
    bad = tmp_path / "missing" if broken == "missing" else tmp_path
    with pytest.raises(ModelLoadError, match=re.escape(f"ARAS_GDINO_PATH='{bad}'")):
        GroundedSamSegmenter(str(bad), sam_path, "cpu")
    with pytest.raises(ModelLoadError, match=re.escape(f"ARAS_SAM_PATH='{bad}'")):
        GroundedSamSegmenter(gdino_path, str(bad), "cpu")
    with pytest.raises(ModelLoadError, match=re.escape(f"ARAS_DEPTH_MODEL_PATH='{bad}'")):
        DepthAnythingEstimator(str(bad), "cpu")
