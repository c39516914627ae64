"""The README's example inputs (docs/examples/) stay what its curl commands need: a decodable frame and depth of
one size, and a /plan body that the contract accepts once a risk map's id is put in it, with that frame's camera."""

from __future__ import annotations

from pathlib import Path

from service.api.schemas import PlanBody
from service.core.camera import Extrinsics
from service.imaging import decode_depth, decode_image

EXAMPLES = Path(__file__).parents[1] / "docs" / "examples"
LIMIT = 12_000_000


def test_the_frame_and_its_depth_decode_to_one_size():
    frame = decode_image((EXAMPLES / "frame.jpg").read_bytes(), "image", LIMIT)
    depth = decode_depth((EXAMPLES / "depth.png").read_bytes(), "depth", LIMIT)
    assert frame.shape[:2] == depth.shape == (360, 640)
    assert (depth > 0).mean() > 0.5  # the road ahead is measured


def test_the_plan_body_is_a_valid_request_with_a_rigid_camera():
    text = (EXAMPLES / "plan.json").read_text().replace("RISKMAP_ID", "0" * 32)
    body = PlanBody.model_validate_json(text)
    assert body.riskmap_id == "0" * 32 and body.intrinsics.cx == 319.5
    Extrinsics(body.extrinsics)  # raises unless rigid
