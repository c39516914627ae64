"""The service with Grounded-SAM and Depth Anything loaded from local tiny random-weight checkpoints, offline."""

from __future__ import annotations

import json

import httpx
import pytest

from service.app import create_app
from service.server import serving_in_thread
from service.settings import Settings
from tests.service.conftest import Sample
from tests.service.tiny_models import go_offline, save_tiny_depth_anything, save_tiny_grounding_dino, save_tiny_sam

# Random SAM weights give arbitrary masks, so a metric depth may still fail the road-plane fit around them; what
# matters is that the estimated depth reached it (not "no-depth"), and that relative depth never gives centimetres.
METRIC_STATUSES = {"ok", "too-few-road-points", "plane-fit-failed", "no-depth-in-mask"}


@pytest.mark.parametrize(("metric", "statuses"), [(True, METRIC_STATUSES), (False, {"relative-depth"})])
def test_riskmap_end_to_end_with_grounded_sam_and_depth_anything(
    tmp_path, monkeypatch: pytest.MonkeyPatch, sample: Sample, metric: bool, statuses: set[str]
):
    go_offline(monkeypatch)
    settings = Settings(
        devices="cpu",
        segmenter="grounded-sam",
        gdino_path=save_tiny_grounding_dino(tmp_path / "gdino"),
        sam_path=save_tiny_sam(tmp_path / "sam"),
        depth="depth-anything",
        depth_model_path=save_tiny_depth_anything(tmp_path / "depth", metric=metric),
    )
    hazards = json.dumps(
        [
            {"label": "pothole", "risk": 0.8, "reasoning": "from /reason"},
            {"label": "traffic cone", "risk": 0.4, "reasoning": "from /reason"},
        ]
    )
    with serving_in_thread(create_app(settings)) as url, httpx.Client(base_url=url, timeout=60) as client:
        assert client.get("/readyz").status_code == 200  # the worker loaded all three models
        form = {"speed": "8", "hazards": hazards, **{key: repr(value) for key, value in sample.intrinsics.items()}}
        response = client.post("/riskmap", files={"image": ("f.jpg", sample.jpeg, "image/jpeg")}, data=form)
        assert response.status_code == 200, response.text
        body = response.json()
    assert body["segmenter"] == "grounded-sam"
    assert (body["width"], body["height"]) == (sample.scene.depth.shape[1], sample.scene.depth.shape[0])
    found = {h["label"] for h in body["hazards"]} | set(body["reason"]["unlocalized"])
    assert found == {"pothole", "traffic cone"}  # every label is either mapped or reported unlocalized
    for hazard in body["hazards"]:
        assert hazard["depth_status"] in statuses
        assert 0.0 <= hazard["confidence_score"] <= 1.0 and hazard["pixels"] > 0
        assert (hazard["depth_m"] is None) == (hazard["depth_status"] != "ok")
    assert body["hazards"], "the tiny detector scores every query near 1.0, so something is mapped"
