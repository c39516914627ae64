"""The learned segmenter: the shipped weights and their card, merging with relief, weights checked at start-up,
and /riskmap with it over HTTP."""

from __future__ import annotations

import json
import logging

import httpx
import numpy as np
import pytest
import torch

from clients.sim.generate import generate_scenario
from clients.sim.perception import LABELS, approach_frames
from clients.sim.world import truth_label
from clients.train.command import REGRESSION
from clients.train.heldout import _found, held_out_iou
from service.app import create_app
from service.backends.base import MetricDepth, SegmentRequest
from service.backends.learned import (
    DEFAULT_WEIGHTS,
    LearnedSegmenter,
    Views,
    _regions,
    claim_classes,
    inference_dtype,
    label_classes,
)
from service.backends.local_models import ModelLoadError
from service.backends.segnet import (
    CLASSES,
    FAR_WINDOW,
    HEIGHT_CLIP,
    IN_CHANNELS,
    INPUT_SIZE,
    SegNet,
    far_box,
    fused_for_inference,
    load_weights,
    save_weights,
    window_inputs,
)
from service.core.fusion import FusionWeights
from service.engine import DeviceEngine, LabelledRisk, RiskmapJob, batched_kinds
from service.imaging import encode_depth_png
from service.server import serving_in_thread
from service.settings import Settings
from tests.service.conftest import Sample


@pytest.fixture(scope="module")
def segmenter() -> LearnedSegmenter:
    torch.set_num_threads(1)
    return LearnedSegmenter()


def test_the_shipped_weights_are_small_and_their_card_says_what_they_are(segmenter: LearnedSegmenter):
    assert DEFAULT_WEIGHTS.stat().st_size <= 10 * 1024 * 1024
    card = json.loads(DEFAULT_WEIGHTS.with_suffix(".json").read_text())
    assert card == json.loads(json.dumps(segmenter.card))  # the JSON beside the weights is the card inside them
    assert "simulated frames only" in card["name"] and "simulated frames only" in segmenter.name
    assert card["classes"] == list(CLASSES)
    first, last = card["training"]["scenario_seeds"]
    assert 0 <= first <= last < 10_000  # disjoint from the held-out benchmark seeds
    assert all(seed >= 10_000 for seed in card["held_out"]["seeds"])


def test_masks_have_the_frames_size(segmenter: LearnedSegmenter):
    _, frame = next(iter(approach_frames(generate_scenario(3), 0, (8.0,))))
    for depth in (MetricDepth(frame.depth, frame.intrinsics), None):
        for segment in segmenter.segment(frame.image, LABELS, depth):
            assert segment.mask.shape == frame.image.shape[:2] and segment.mask.dtype == bool
            assert 0.0 <= segment.confidence <= 1.0


def _frames(count: int) -> list:
    """Approach frames of generated scenario 3 (below the held-out seeds), each at a size of its own."""
    views = list(approach_frames(generate_scenario(3), 0, (20.0, 12.0, 8.0)))[:count]
    return [frame for _, frame in views]


def test_a_batch_of_frames_is_segmented_as_each_one_alone(segmenter: LearnedSegmenter):
    frames = _frames(3)
    requests = [
        SegmentRequest(frames[0].image, LABELS, MetricDepth(frames[0].depth, frames[0].intrinsics)),
        SegmentRequest(frames[1].image[::2, ::2].copy(), ["pothole", "puddle"]),
        SegmentRequest(frames[2].image, []),
    ]
    batched = segmenter.segment_batch(requests)
    alone = [segmenter.segment(request.frame, request.labels, request.depth) for request in requests]
    assert batched[2] == [] and any(batched)
    for many, one in zip(batched, alone):
        assert [s.label for s in many] == [s.label for s in one]
        assert [s.confidence for s in many] == pytest.approx([s.confidence for s in one], abs=1e-5)
        # A batch may take other CPU kernels than one frame: a pixel on a region's very edge may differ.
        assert all((a.mask != b.mask).mean() < 1e-4 for a, b in zip(many, one))


def test_a_worker_maps_a_batch_of_frames_as_each_one_alone():
    engine = DeviceEngine("cpu", Settings(devices="cpu", segmenter="learned", reasoner="heuristic"))
    jobs = [
        RiskmapJob(
            frame.image, [LabelledRisk("puddle", 0.5)], FusionWeights(), frame.depth, frame.intrinsics, ["pothole"]
        )
        for frame in _frames(2)
    ]
    batched, alone = engine.riskmap(jobs), [engine.riskmap([job])[0] for job in jobs]
    assert all(outcome.hazards for outcome in batched)
    for many, one in zip(batched, alone):
        assert np.abs(many.cost - one.cost).mean() < 1e-4
        assert [hazard.label for hazard in many.hazards] == [hazard.label for hazard in one.hazards]
    # Batched on a GPU only: on a CPU a batch costs the sum of its frames.
    assert batched_kinds(Settings(segmenter="learned"), ["cuda:0"]) == {"plan", "riskmap"}
    assert batched_kinds(Settings(segmenter="learned"), ["cpu", "cpu"]) == {"plan"}
    assert batched_kinds(Settings(segmenter="classical"), ["cuda:0"]) == {"plan"}


def test_the_shipped_weights_keep_their_cards_iou_on_a_small_held_out_set(segmenter: LearnedSegmenter):
    # The card is scored in float32; where the CPU computes bfloat16 natively, this holds that precision to it.
    measured, recorded = held_out_iou(segmenter, **REGRESSION), segmenter.card["regression"]
    for sensor in REGRESSION["sensors"]:
        for label, row in recorded[sensor]["labels"].items():
            if row["iou"] is not None:
                assert measured[sensor]["labels"][label]["iou"] == pytest.approx(row["iou"], abs=0.05), (sensor, label)


def test_inside_the_far_window_its_view_replaces_the_input_windows():
    shape, top, window = (80, 160), 0.25, (0.25, 0.625, 0.25, 0.75)
    rows, cols = far_box(shape, window)
    assert (rows, cols) == (slice(20, 50), slice(40, 120))
    views = Views(np.full((2, 8, 16), 0.25, np.float32), (np.full((2, 8, 16), 0.75, np.float32), (rows, cols)))
    frame = views.map(lambda probs: probs[1]).at_frame(shape, top)
    assert frame.shape == shape
    assert (frame[:20] == 0).all()  # above the input window
    assert (frame[rows, cols] == pytest.approx(0.75)) and (frame[50:] == pytest.approx(0.25))
    assert (frame[rows, :40] == pytest.approx(0.25)) and (frame[rows, 120:] == pytest.approx(0.25))
    above_half = views.map(lambda probs: probs[1] - 0.5)
    assert above_half.any_positive() and not Views(above_half.window).any_positive()


def test_the_far_window_finds_surface_hazards_twenty_metres_ahead_that_the_input_window_misses():
    with_far = LearnedSegmenter()
    without = LearnedSegmenter()
    without.far_window = None
    assert with_far.far_window is not None  # the shipped card names one
    found = {"far": 0, "input window only": 0}
    for seed in range(9000, 9006):  # tuning seeds, outside the training scenarios
        scenario = generate_scenario(seed)
        hazards = scenario.trial(0).world.hazards
        for viewpoint, frame in approach_frames(scenario, 0, (20.0,), kinds=("pothole", "puddle", "gravel")):
            truth, label = frame.instances == viewpoint.hazard + 1, truth_label(hazards[viewpoint.hazard])
            for name, segmenter in (("far", with_far), ("input window only", without)):
                scored = _found(truth, label, segmenter.segment(frame.image, LABELS))
                found[name] += scored is not None and scored[1]
    assert found["far"] > found["input window only"], found


def test_window_inputs_are_rgb_and_the_mean_known_height_of_each_window():
    frame = np.zeros((360, 640, 3), np.uint8)
    frame[:] = (10, 100, 200)  # BGR
    rows, cols = far_box(frame.shape[:2], FAR_WINDOW)
    frame[rows, cols] = (200, 100, 10)
    height = np.full((360, 640), np.nan, np.float32)
    height[:, :331] = 0.05  # 5 cm above the plane on the left, unknown on the right
    height[:, :40] = 1.0  # clipped to HEIGHT_CLIP's 3 dm
    window, far = window_inputs(frame, height)
    assert window.shape == far.shape == (IN_CHANNELS, INPUT_SIZE[1], INPUT_SIZE[0]) and window.dtype == np.float32
    assert window[:3, -1, -1] == pytest.approx([200 / 255 - 0.5, 100 / 255 - 0.5, 10 / 255 - 0.5], abs=1e-6)
    assert far[:3, 64, 112] == pytest.approx([10 / 255 - 0.5, 100 / 255 - 0.5, 200 / 255 - 0.5], abs=1e-6)
    assert window[3, :, 20:100] == pytest.approx(0.5) and window[3, :, :10] == pytest.approx(HEIGHT_CLIP[1])
    assert window[3, :, 115] == pytest.approx(0.5)  # 85 % known: their mean, not diluted by the unknown pixels
    assert (window[4, :, :116] == 1).all() and (window[3:, :, 116:] == 0).all()  # unknown: no height, not known
    without = window_inputs(frame, None, far_window=None)
    assert len(without) == 1 and (without[0][3:] == 0).all() and np.allclose(without[0][:3], window[:3], atol=1e-6)


def test_bfloat16_gives_float32s_labels_on_simulated_frames():
    frames = [(frame.image, None) for frame in _frames(3)]
    full, half = LearnedSegmenter(precision="float32"), LearnedSegmenter(precision="bfloat16")
    assert (full.dtype, half.dtype) == (torch.float32, torch.bfloat16)
    for exact, rounded in zip(full.probabilities(frames), half.probabilities(frames)):
        for reference, served in ((exact.window, rounded.window), (exact.far[0], rounded.far[0])):
            assert served.dtype == np.float32 and served.shape == reference.shape
            assert (served.argmax(0) == reference.argmax(0)).mean() > 0.99
            assert np.abs(served - reference).max() < 0.1


def test_auto_precision_is_bfloat16_only_on_a_cpu_that_computes_it_natively(monkeypatch: pytest.MonkeyPatch):
    cpu, gpu = torch.device("cpu"), torch.device("cuda", 0)
    for native in (True, False):
        monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda native=native: native)
        monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: False)
        assert inference_dtype(cpu, "auto") == (torch.bfloat16 if native else torch.float32)
        assert inference_dtype(gpu, "auto") == torch.float32
    assert inference_dtype(cpu, "bfloat16") == torch.bfloat16 and inference_dtype(gpu, "float32") == torch.float32
    for check in ("_is_avx512_bf16_supported", "_is_amx_tile_supported"):  # a torch build without them
        monkeypatch.delattr(torch.cpu, check)
    assert inference_dtype(cpu, "auto") == torch.float32
    with pytest.raises(ValueError, match="segmenter_precision"):
        Settings(segmenter_precision="float16")


def test_batch_norms_folded_into_the_convs_give_the_same_logits():
    model = load_weights(DEFAULT_WEIGHTS).model
    inputs = torch.randn(2, 5, 64, 96)
    with torch.inference_mode():
        assert torch.allclose(fused_for_inference(model)(inputs), model(inputs), atol=1e-3)
    assert not any(isinstance(layer, torch.nn.BatchNorm2d) for layer in fused_for_inference(model).modules())


def test_labels_name_classes_and_each_class_goes_to_one_label():
    assert label_classes("Potholes") == (1, 2) and label_classes("water-filled pothole") == (2,)
    assert label_classes("roadwork sign") == (6,) and label_classes("cone") == (5,) and label_classes("car") == ()
    assert claim_classes(["pothole", "water-filled pothole", "car"]) == {"water-filled pothole": (2,), "pothole": (1,)}


def test_a_pothole_found_by_relief_and_by_the_network_is_one_region_with_the_higher_confidence():
    network = np.zeros((40, 60), bool)
    network[10:20, 10:30] = True
    confidence = np.full(network.shape, 0.6, np.float32)
    overlapping, elsewhere = np.zeros_like(network), np.zeros_like(network)
    overlapping[15:25, 20:35] = True
    elsewhere[30:35, 45:55] = True
    regions = _regions(network, confidence, [(overlapping, 0.9), (elsewhere, 0.4)])
    assert len(regions) == 2
    (merged, merged_score), (alone, alone_score) = sorted(regions, key=lambda region: -region[0].sum())
    assert (merged == (network | overlapping)).all() and merged_score == pytest.approx(0.9)
    assert (alone == elsewhere).all() and alone_score == pytest.approx(0.4)


def test_weights_that_do_not_load_or_have_other_classes_are_named(tmp_path):
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"not weights")
    with pytest.raises(ModelLoadError, match=r"ARAS_SEGMENTER_WEIGHTS=.*garbage\.pt"):
        load_weights(garbage)
    with pytest.raises(ModelLoadError, match=r"missing\.pt.*no such file"):
        load_weights(tmp_path / "missing.pt")
    other = tmp_path / "other.pt"
    save_weights(other, SegNet(8), {"classes": ["background", "car"], "input_size": [64, 32]})
    with pytest.raises(ModelLoadError, match=r"other\.pt' has classes"):
        load_weights(other)
    skewed = tmp_path / "skewed.pt"
    save_weights(skewed, SegNet(8), {"classes": list(CLASSES), "input_size": [64, 32], "far_window": [0.6, 0.2, 0, 1]})
    with pytest.raises(ModelLoadError, match=r"skewed\.pt' has far_window"):
        load_weights(skewed)


def test_readyz_stays_503_and_the_log_names_weights_that_do_not_load(tmp_path, caplog: pytest.LogCaptureFixture):
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"not weights")
    settings = Settings(devices="cpu", segmenter="learned", segmenter_weights=str(garbage))
    with (
        caplog.at_level(logging.ERROR),
        serving_in_thread(create_app(settings)) as url,
        httpx.Client(base_url=url, timeout=30) as client,
    ):
        assert client.get("/readyz").status_code == 503
    assert str(garbage) in caplog.text


def test_riskmap_over_http_with_the_learned_segmenter(sample: Sample):
    settings = Settings(devices="cpu", segmenter="learned")
    with serving_in_thread(create_app(settings)) as url, httpx.Client(base_url=url, timeout=60) as client:
        assert client.get("/readyz").status_code == 200
        form = {"speed": "8", "mode": "no-vlm", **{key: repr(value) for key, value in sample.intrinsics.items()}}
        depth = ("d.png", encode_depth_png(sample.scene.depth), "image/png")
        response = client.post(
            "/riskmap", files={"image": ("f.jpg", sample.jpeg, "image/jpeg"), "depth": depth}, data=form
        )
        reasoned = client.post("/reason", files={"image": ("f.jpg", sample.jpeg, "image/jpeg")}, data={"speed": "8"})
    assert reasoned.status_code == 200, reasoned.text
    # The embedded rules score the network's regions, and say so, and that they are not a VLM.
    assert reasoned.json()["prompt_version"] == "rules-v1+segmenter"
    assert LearnedSegmenter.name in reasoned.json()["summary"] and "not a VLM" in reasoned.json()["summary"]
    assert response.status_code == 200, response.text
    body = response.json()
    assert body["segmenter"] == LearnedSegmenter.name
    assert (body["width"], body["height"]) == (sample.scene.depth.shape[1], sample.scene.depth.shape[0])
    potholes = [hazard for hazard in body["hazards"] if hazard["label"] == "pothole"]
    assert len(potholes) == 1 and potholes[0]["depth_status"] == "ok"  # found by relief, once, its depth measured
