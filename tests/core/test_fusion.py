import math

import numpy as np
import pytest
import torch

from service.core.errors import InputError
from service.core.fusion import FusionWeights, Hazard, area_score, fuse_risk_map

H, W = 10, 20


def _box(top: int, left: int, bottom: int, right: int) -> np.ndarray:
    mask = np.zeros((H, W), dtype=bool)
    mask[top:bottom, left:right] = True
    return mask


def _sigmoid(z: float) -> float:
    return 1.0 / (1.0 + math.exp(-z))


def test_overlapping_hazards_fuse_to_the_hand_computed_maximum():
    weights = FusionWeights(
        alpha_vlm=1.0,
        alpha_area=0.5,
        alpha_conf=0.25,
        alpha_depth=2.0,
        kappa_area=10.0,
        eta_area=0.1,
        depth_ref_m=0.1,
        c_max=5.0,
    )
    pothole = Hazard("pothole", _box(0, 0, 5, 10), vlm_risk=0.6, confidence=0.8, depth_m=0.05)  # 50 px
    puddle = Hazard("puddle", _box(3, 5, 10, 15), vlm_risk=0.9, confidence=0.4)  # 70 px, no depth
    risk = fuse_risk_map([pothole, puddle], H, W, weights)

    c_pothole = 0.6 + 0.5 * _sigmoid(10 * (50 / 200 - 0.1)) + 0.25 * 0.8 + 2.0 * 0.5
    c_puddle = 0.9 + 0.5 * _sigmoid(10 * (70 / 200 - 0.1)) + 0.25 * 0.4
    assert c_pothole > c_puddle  # so the overlap takes the pothole's cost
    cost = risk.cost.numpy()
    assert cost[0, 0] == pytest.approx(c_pothole, rel=1e-6)
    assert cost[4, 7] == pytest.approx(c_pothole, rel=1e-6)  # the overlap
    assert cost[9, 14] == pytest.approx(c_puddle, rel=1e-6)
    assert cost[9, 19] == 0.0 and cost[0, 15] == 0.0

    first, second = risk.hazards
    assert (first.pixels, first.bbox, first.area_ratio) == (50, (0, 0, 9, 4), 0.25)
    assert first.depth_m == 0.05 and first.depth_score == pytest.approx(0.5)
    assert second.depth_m is None and second.depth_score == 0.0
    assert second.bbox == (5, 3, 14, 9)
    assert first.total == pytest.approx(c_pothole)


def test_without_vlm_drops_only_the_contextual_term():
    hazard = Hazard("pothole", _box(0, 0, 5, 5), vlm_risk=0.9, confidence=0.5, depth_m=0.2)
    full = fuse_risk_map([hazard], H, W)
    ablated = fuse_risk_map([hazard], H, W, FusionWeights().without_vlm())
    assert full.hazards[0].total - ablated.hazards[0].total == pytest.approx(FusionWeights().alpha_vlm * 0.9)


def test_costs_are_clipped_to_zero_and_c_max():
    mask = _box(0, 0, 5, 5)
    high = fuse_risk_map([Hazard("a", mask, 1.0, 1.0, 1.0)], H, W, FusionWeights(c_max=1.5))
    assert high.cost.max().item() == pytest.approx(1.5) and high.hazards[0].total == 1.5
    negative = fuse_risk_map([Hazard("a", mask, 1.0, 0.0)], H, W, FusionWeights(alpha_vlm=-2.0, alpha_area=0.0))
    assert negative.cost.max().item() == 0.0


def test_sigmoid_area_score():
    weights = FusionWeights(kappa_area=500.0, eta_area=0.005)
    assert area_score(0.005, weights) == pytest.approx(0.5)
    assert area_score(0.001, weights) == pytest.approx(_sigmoid(-2.0))
    assert area_score(0.01, weights) == pytest.approx(_sigmoid(2.5))
    steep = FusionWeights(kappa_area=1e6, eta_area=0.5)
    assert area_score(0.0, steep) == 0.0 and area_score(1.0, steep) == 1.0  # no overflow


def test_no_hazards_give_an_all_zero_map():
    risk = fuse_risk_map([], H, W)
    assert risk.cost.shape == (H, W) and risk.cost.abs().sum().item() == 0.0 and risk.hazards == []


def test_empty_mask_has_no_bbox_and_paints_nothing():
    risk = fuse_risk_map([Hazard("ghost", np.zeros((H, W), bool), 1.0, 1.0)], H, W)
    assert risk.hazards[0].pixels == 0 and risk.hazards[0].bbox is None
    assert risk.cost.sum().item() == 0.0


def test_torch_and_integer_masks_are_accepted():
    mask = torch.zeros((H, W), dtype=torch.uint8)
    mask[2:4, 2:4] = 255
    risk = fuse_risk_map([Hazard("a", mask, 0.5, 0.5)], H, W)
    assert risk.hazards[0].pixels == 4


@pytest.mark.parametrize(
    ("hazard", "field"),
    [
        (Hazard("a", np.zeros((H + 1, W), bool), 0.5, 0.5), "hazards[0].mask"),
        (Hazard("a", np.zeros((H, W), bool), 1.5, 0.5), "hazards[0].vlm_risk"),
        (Hazard("a", np.zeros((H, W), bool), 0.5, float("nan")), "hazards[0].confidence"),
        (Hazard("a", np.zeros((H, W), bool), 0.5, 0.5, -0.1), "hazards[0].depth_m"),
        (Hazard("a", np.zeros((H, W), bool), 0.5, 0.5, float("inf")), "hazards[0].depth_m"),
    ],
)
def test_bad_hazards_name_the_field(hazard, field):
    with pytest.raises(InputError) as error:
        fuse_risk_map([hazard], H, W)
    assert error.value.field == field


def test_bad_weights_name_the_field():
    with pytest.raises(InputError, match=r"fusion\.depth_ref_m"):
        FusionWeights(depth_ref_m=0.0)
    with pytest.raises(InputError, match=r"fusion\.alpha_vlm"):
        FusionWeights(alpha_vlm=float("nan"))


def _halo_map(
    weights: FusionWeights = FusionWeights(),
    scale: tuple[float, float] | None = (10.0, 10.0),
    depth_m: float | None = 0.05,
):
    """A 40×60 frame, a 10×10 px hazard 5 cm deep in its middle, 10 px per metre of road each way unless told."""
    mask = np.zeros((40, 60), dtype=bool)
    mask[15:25, 25:35] = True
    hazard = Hazard("pothole", mask, vlm_risk=0.8, confidence=0.5, depth_m=depth_m, ground_scale=scale)
    return fuse_risk_map([hazard], 40, 60, weights)


def test_the_contextual_term_reaches_a_halo_metre_past_the_hazard_falling_to_zero():
    risk = _halo_map()
    cost, contextual = risk.cost.numpy(), FusionWeights().alpha_vlm * 0.8
    assert cost[20, 30] == pytest.approx(risk.hazards[0].total)  # inside: the hazard's whole cost
    assert cost[20, 39] == pytest.approx(contextual * (1 - 0.5), abs=0.03)  # 0.5 m right of its edge
    assert cost[29, 30] == pytest.approx(contextual * (1 - 0.5), abs=0.03)  # 0.5 m below it
    assert cost[20, 46] == 0.0 and cost[37, 30] == 0.0  # 1.2 m off
    assert risk.hazards[0].pixels == 100  # the breakdown still describes the mask alone


def test_the_halo_follows_the_road_scale_and_is_for_confirmed_hazards_and_the_contextual_term_alone():
    stretched = _halo_map(scale=(10.0, 2.5)).cost.numpy()  # rows 4× coarser: a row is 0.4 m of road
    contextual = FusionWeights().alpha_vlm * 0.8
    # 2 rows below the mask: 0.8 m between row centres, 0.6 m from the mask's edge (to within half a pixel).
    assert contextual * (1 - 0.8) - 0.01 <= stretched[26, 30] <= contextual * (1 - 0.6) + 0.01
    assert stretched[28, 30] == 0.0  # 1.6 m
    for no_halo in (
        _halo_map(FusionWeights().without_vlm()),
        _halo_map(scale=None),
        _halo_map(FusionWeights(halo_m=0)),
    ):
        cost = no_halo.cost.numpy()
        assert cost[20, 36] == 0.0 and cost[20, 30] > 0.0
    with pytest.raises(InputError):
        FusionWeights(halo_m=-1.0)


def test_off_road_pixels_cost_at_least_the_off_road_weight_and_hazards_keep_their_larger_cost():
    weights = FusionWeights(off_road=1.0)
    off_road = _box(0, 0, H, 5)
    cheap, dear = Hazard("cheap", _box(2, 3, 4, 8), 0.0, 0.2), Hazard("dear", _box(6, 2, 8, 9), 1.0, 1.0)
    risk = fuse_risk_map([cheap, dear], H, W, weights, off_road=off_road)
    cheap_total, dear_total = (h.total for h in risk.hazards)
    assert cheap_total < weights.off_road < dear_total
    cost = risk.cost.numpy()
    assert cost[2, 3] == pytest.approx(weights.off_road) and cost[2, 6] == pytest.approx(cheap_total)  # the floor
    assert cost[6, 2] == pytest.approx(dear_total) and cost[6, 7] == pytest.approx(dear_total)
    assert cost[0, 4] == pytest.approx(weights.off_road) and cost[0, 5] == 0.0  # the road itself costs nothing
    assert fuse_risk_map([], H, W, weights.without_vlm(), off_road=off_road).cost[0, 0] == pytest.approx(1.0)


def test_a_bad_off_road_mask_or_weight_names_the_field():
    with pytest.raises(InputError) as error:
        fuse_risk_map([], H, W, off_road=np.zeros((H, W + 1), bool))
    assert error.value.field == "off_road"
    with pytest.raises(InputError, match=r"fusion\.off_road"):
        FusionWeights(off_road=-1.0)
