"""One place to add a critic: its class carries its name and default weight, and the planner's weights, the
request's ``planner.weights`` and the answer's ``cost`` / ``terms`` are derived from ``DEFAULT_CRITICS``."""

from __future__ import annotations

from dataclasses import fields

import pytest

from service.api.schemas import PlanCost, Weights
from service.core.critics import DEFAULT_CRITICS, CostWeights
from service.core.errors import InputError

NAMES = [critic.name for critic in DEFAULT_CRITICS]


def test_the_contract_keeps_its_names_and_order() -> None:
    # What clients rely on: these exact keys (the OpenAPI drift test checks the rest of the document).
    assert NAMES == ["goal", "speed", "risk", "lean", "obstacle", "continuity", "corridor", "peak_risk"]


def test_cost_weights_default_to_each_critics_weight() -> None:
    assert {item.name: item.default for item in fields(CostWeights)} == {
        critic.name: critic.default_weight for critic in DEFAULT_CRITICS
    }
    assert CostWeights(risk=3.0).risk == 3.0


def test_the_schemas_have_one_field_per_critic() -> None:
    assert list(Weights.model_fields) == NAMES
    assert list(PlanCost.model_fields) == ["total", *NAMES]
    assert Weights.model_json_schema()["properties"]["risk"]["description"] == "β_risk; default 20"


@pytest.mark.parametrize("value", [-1.0, float("nan")])
def test_a_bad_weight_names_its_field(value: float) -> None:
    with pytest.raises(InputError) as raised:
        CostWeights(obstacle=value)
    assert raised.value.field == "planner.weights.obstacle"
