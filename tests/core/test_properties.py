"""Invariants over generated inputs (hypothesis)."""

import numpy as np
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from service.core.fusion import FusionWeights, Hazard, fuse_risk_map
from service.core.planner import BikeState, Planner, PlannerConfig, PlanRequest
from service.synthetic import road_scene

H, W = 12, 16
unit = st.floats(0.0, 1.0)
box = st.tuples(st.integers(0, H - 1), st.integers(0, W - 1), st.integers(1, H), st.integers(1, W))
hazard = st.tuples(box, unit, unit, st.one_of(st.none(), st.floats(0.0, 0.5)))
weights = st.builds(
    FusionWeights,
    alpha_vlm=st.floats(-1.0, 3.0),
    alpha_area=st.floats(-1.0, 3.0),
    alpha_conf=st.floats(-1.0, 3.0),
    alpha_depth=st.floats(-1.0, 3.0),
    kappa_area=st.floats(0.0, 1e4),
    eta_area=unit,
    depth_ref_m=st.floats(0.01, 1.0),
    c_max=st.floats(0.1, 10.0),
)


def _hazards(specs) -> list[Hazard]:
    hazards = []
    for (top, left, height, width), vlm, confidence, depth in specs:
        mask = np.zeros((H, W), dtype=bool)
        mask[top : top + height, left : left + width] = True
        hazards.append(Hazard("h", mask, vlm, confidence, depth))
    return hazards


@settings(max_examples=150, deadline=None)
@given(st.lists(hazard, max_size=6), weights)
def test_fused_cost_is_within_bounds_and_the_max_of_covering_hazards(specs, fusion_weights):
    hazards = _hazards(specs)
    risk = fuse_risk_map(hazards, H, W, fusion_weights)
    cost = risk.cost.numpy()
    assert cost.min() >= 0.0 and cost.max() <= fusion_weights.c_max + 1e-6
    expected = np.zeros((H, W), dtype=np.float32)
    for item, breakdown in zip(hazards, risk.hazards):
        expected = np.maximum(expected, np.where(item.mask, np.float32(breakdown.total), 0.0))
    np.testing.assert_allclose(cost, expected, rtol=1e-6)


@settings(max_examples=150, deadline=None)
@given(st.lists(hazard, min_size=1, max_size=5), st.data())
def test_fused_cost_never_falls_when_a_hazard_gets_worse(specs, data):
    index = data.draw(st.integers(0, len(specs) - 1))
    bump = data.draw(st.floats(0.0, 1.0))
    factor = data.draw(st.sampled_from(["vlm", "confidence", "depth"]))
    (geometry, vlm, confidence, depth) = specs[index]
    if factor == "vlm":
        vlm = min(1.0, vlm + bump)
    elif factor == "confidence":
        confidence = min(1.0, confidence + bump)
    else:
        depth = (depth or 0.0) + bump
    worse = [*specs[:index], (geometry, vlm, confidence, depth), *specs[index + 1 :]]
    before = fuse_risk_map(_hazards(specs), H, W).cost
    after = fuse_risk_map(_hazards(worse), H, W).cost
    assert bool((after >= before - 1e-6).all())


SCENE = road_scene([])
PLANNER = Planner()


@settings(max_examples=40, deadline=None)
@given(
    st.floats(0.0, 30.0),
    st.floats(-0.2, 0.2),
    st.floats(-0.5, 0.5),
    st.floats(0.0, 3.0),
    st.floats(-30.0, 80.0),
    st.floats(-30.0, 30.0),
)
def test_plans_stay_finite_and_within_bounds(speed, steer, yaw, peak, goal_x, goal_y):
    risk = torch.rand(SCENE.depth.shape, generator=torch.Generator().manual_seed(0)) * peak
    config = PlannerConfig(accel_samples=5, steer_rate_samples=5)
    request = PlanRequest(
        BikeState(0.0, 0.0, yaw, speed, steer), goal_x, goal_y, SCENE.intrinsics, SCENE.extrinsics, risk, config=config
    )
    result = PLANNER.plan(request)
    assert all(np.isfinite(list(result.cost.values())))
    assert 0.0 <= result.terms["risk"] <= peak + 1e-5
    assert 0.0 <= result.terms["obstacle"] <= 1.0
    assert -PLANNER.bike.max_brake - 1e-5 <= result.accel <= PLANNER.bike.max_accel + 1e-5
    assert abs(result.steer_rate) <= PLANNER.bike.max_steer_rate + 1e-5
    assert result.feasible or "braking straight" in result.message
