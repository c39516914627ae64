"""``aras perception`` scored against the renderer's ground truth, and the Fig. 5-like triptychs."""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np
import pytest

from clients.sim.evaluate import write_triptych_figures
from clients.sim.perception import (
    DISTANCES_M,
    LABELS,
    MIN_PIXELS,
    Backends,
    approach_frames,
    configured_backends,
    evaluate_perception,
    perception_table,
    truth_label,
)
from clients.sim.scenario import Scenario, load_scenario
from clients.sim.triptych import triptych
from service.backends.base import MetricDepth, ReasonedHazard, Reasoning, Segment
from service.backends.learned import LearnedSegmenter
from service.bench.vlm_stub import MODEL, Stub, answer, stub_app
from service.cli import main
from service.server import serving_in_thread
from service.settings import Settings

SCENARIOS = Path(__file__).parents[2] / "clients" / "sim" / "scenarios"


def _one_trial_copy(directory: Path, name: str) -> Path:
    data = json.loads((SCENARIOS / f"{name}.json").read_text())
    data["trials"] = 1
    path = directory / f"{name}.json"
    path.write_text(json.dumps(data))
    return path


@pytest.fixture
def tiny(tmp_path: Path) -> Path:
    """Paper scenario 1 with one trial: one small pothole, four frames."""
    return _one_trial_copy(tmp_path, "paper-1-small-pothole-in-lane")


class TruthBackends:
    """Backends that see exactly the ground truth of the frames ``approach_frames`` renders (found again by their
    pixels, which also checks that rendering is deterministic), or nothing at all."""

    def __init__(self, scenario: Scenario, see: bool, rename: dict[str, str] | None = None) -> None:
        hazards = scenario.trial(0).world.hazards
        self.truth = {frame.image.tobytes(): frame.instances for _, frame in approach_frames(scenario, 0, DISTANCES_M)}
        self.labels = [(rename or {}).get(truth_label(hazard), truth_label(hazard)) for hazard in hazards]
        self.see = see
        self.name = "ground-truth" if see else "blind"

    def _masks(self, frame: np.ndarray) -> list[tuple[str, np.ndarray]]:
        instances = self.truth[frame.tobytes()]
        masks = [(label, instances == index + 1) for index, label in enumerate(self.labels)]
        return [(label, mask) for label, mask in masks if self.see and mask.sum() >= MIN_PIXELS]

    def reason(self, frame: np.ndarray, speed: float, lean: float) -> Reasoning:
        return Reasoning([ReasonedHazard(label, 0.5, "ground truth") for label, _ in self._masks(frame)], "truth")

    def segment(self, frame: np.ndarray, labels: Sequence[str], depth: MetricDepth | None = None) -> list[Segment]:
        return [Segment(label, mask, 1.0) for label, mask in self._masks(frame)]

    def row_scale(self, frame_shape: tuple[int, int]) -> float:
        return 1.0  # the truth, at the frame's own resolution

    def backends(self) -> Backends:
        return Backends(self.name, self.reason, self)


def _present(report: dict) -> dict[str, dict]:
    return {label: row for label, row in report["labels"].items() if row["frames_present"]}


def test_the_embedded_defaults_find_the_pothole_near_and_the_counts_add_up(tiny, tmp_path, capsys, monkeypatch):
    for name in [name for name in os.environ if name.startswith("ARAS_")]:
        monkeypatch.delenv(name)
    assert main(["perception", "--scenarios", str(tiny), "--json", "--out", str(tmp_path / "out")]) == 0
    report = json.loads(capsys.readouterr().out)
    assert json.loads((tmp_path / "out" / "perception.json").read_text()) == report
    assert (report["reasoner"], report["segmenter"]) == ("heuristic-cv", LearnedSegmenter.name)
    assert "not a VLM" in " ".join(report["notes"]) and "not a VLM" in perception_table(report)
    assert report["frames"] == len(DISTANCES_M)  # --trials 5 capped at the scenario's one trial, one hazard
    pothole = report["labels"]["pothole"]
    for band in ("12", "6"):
        assert pothole["by_distance"][band]["frames_present"] == 1
        assert pothole["by_distance"][band]["mean_iou"] > 0.5
    for label in LABELS:
        row = report["labels"][label]
        assert row["frames_present"] + row["frames_absent"] == report["frames"]
        assert sum(band["frames_present"] for band in row["by_distance"].values()) == row["frames_present"]
        assert 0 <= row["false_positive_frames"] <= row["frames_absent"]
    naming = report["reasoner_naming"]
    bands = naming["by_distance"].values()
    for key in ("frames", "present", "recalled", "named", "correct"):
        assert sum(band[key] for band in bands) == naming["overall"][key]
    for row in (naming["overall"], *bands):
        assert row["recalled"] <= row["present"] and row["correct"] <= row["named"]
        assert all(row[key] is None or 0.0 <= row[key] <= 1.0 for key in ("recall", "precision"))
    road = report["road_surface"]
    assert road["frames"] == report["frames"] and road["asphalt_marked_off_road"] < 0.02 and road["verge_found"] > 0.95
    assert "of the verge found" in perception_table(report)


@pytest.mark.parametrize("name", ["paper-1-small-pothole-in-lane", "water-filled-pothole-beside-puddle"])
def test_backends_that_see_the_ground_truth_score_perfectly(tmp_path, name):
    scenario = load_scenario(_one_trial_copy(tmp_path, name))
    report = evaluate_perception([scenario], backends=TruthBackends(scenario, see=True).backends())
    assert _present(report) and all(row["mean_iou"] == 1.0 for row in _present(report).values())
    assert all(row["false_positive_frames"] == 0 for row in report["labels"].values())
    overall = report["reasoner_naming"]["overall"]
    assert overall["present"] > 0 and overall["recall"] == 1.0 and overall["precision"] == 1.0


def test_backends_that_see_nothing_score_zero(tiny):
    scenario = load_scenario(tiny)
    report = evaluate_perception([scenario], backends=TruthBackends(scenario, see=False).backends())
    assert _present(report)["pothole"]["mean_iou"] == 0.0
    assert all(row["mean_iou"] == 0.0 for row in _present(report).values())
    assert all(row["false_positive_frames"] == 0 for row in report["labels"].values())
    overall = report["reasoner_naming"]["overall"]
    assert overall["present"] > 0 and overall["recall"] == 0.0
    assert (overall["named"], overall["precision"]) == (0, None)


def test_a_water_filled_pothole_seen_as_a_puddle_is_found_and_is_no_false_puddle(tmp_path):
    scenario = load_scenario(_one_trial_copy(tmp_path, "water-filled-pothole-beside-puddle"))
    backends = TruthBackends(scenario, see=True, rename={"water-filled pothole": "puddle"}).backends()
    labels = evaluate_perception([scenario], backends=backends)["labels"]
    assert labels["water-filled pothole"]["frames_present"] > 0
    assert labels["water-filled pothole"]["mean_iou"] == 1.0
    assert labels["puddle"]["mean_iou"] == 1.0 and labels["puddle"]["false_positive_frames"] == 0
    assert labels["water-filled pothole"]["reasoner_recall"] == 0.0  # naming it a puddle misses the hole


def test_a_triptych_is_three_panels_and_the_middle_one_shows_the_segments():
    rng = np.random.default_rng(0)
    frame = rng.integers(0, 255, (90, 120, 3), dtype=np.uint8)
    heat = np.full((45, 60, 3), 200, np.uint8)  # a smaller heat view is scaled to the frame
    mask = np.zeros((90, 120), dtype=bool)
    mask[60:80, 70:110] = True
    image = triptych(frame, [Segment("pothole", mask, 0.9)], heat)
    title = image.shape[0] - 90
    assert image.shape[1] == 3 * 120 and title > 0
    rgb, segmentation, risk = (image[title:, index * 120 : (index + 1) * 120] for index in range(3))
    assert np.array_equal(rgb, frame) and np.all(risk == 200)
    changed = (segmentation != rgb).any(axis=-1)
    assert changed[mask].all()
    assert not changed[50:, :][~mask[50:, :]].any()  # below the legend, only the segment is tinted


def test_eval_draws_the_services_risk_map_beside_the_segmentation(tiny, tmp_path):
    gravel = _one_trial_copy(tmp_path, "gravel-on-curve")  # no pothole: the frame before its first hazard
    report = {"entries": [{"path": str(path)} for path in (tiny, tiny, gravel)]}
    written = write_triptych_figures(report, tmp_path)  # one per scenario, on a service started for it
    assert [path.name for path in written] == [
        "triptych-paper-1-small-pothole-in-lane.png",
        "triptych-gravel-on-curve.png",
    ]
    for path in written:
        image = cv2.imread(str(path))
        assert image is not None and image.shape[1] == 3 * 640 and image.shape[0] > 360


def test_a_remote_reasoner_is_awaited_on_one_event_loop_for_the_whole_run(tiny):
    stub = Stub(url="")
    pothole = {"label": "pothole", "risk": 0.8, "reasoning": "in the lane"}
    with serving_in_thread(stub_app(stub)) as url:
        stub.script = [answer({"hazards": [pothole], "summary": "a pothole"}) for _ in DISTANCES_M]
        settings = Settings(reasoner="openai", openai_base_url=url + "/v1", openai_model=MODEL)
        with configured_backends(settings) as backends:
            report = evaluate_perception([load_scenario(tiny)], backends=backends)
    assert report["reasoner"] == MODEL and report["notes"] == [report["notes"][-1]]  # only the segmenter's note
    assert report["degraded_frames"] == 0 and len(stub.bodies) == len(DISTANCES_M)
    assert report["reasoner_naming"]["overall"]["named"] == len(DISTANCES_M)
