"""The contract: the checked-in OpenAPI is the app's own, and schemathesis (v4, default checks) finds no failure."""

from __future__ import annotations

import json
from pathlib import Path

import schemathesis
from hypothesis import HealthCheck, settings
from schemathesis.config import SchemathesisConfig

from service.server import openapi_document
from tests.service.conftest import API_KEY, FEED_KEY, LiveServer, bearer

ROOT = Path(__file__).parents[2]
SPEC = ROOT / "openapi" / "openapi.json"


def test_checked_in_openapi_equals_the_apps():
    assert json.loads(SPEC.read_text()) == openapi_document(), "regenerate it: aras openapi"


def test_the_live_openapi_equals_the_checked_in_file(live_server: LiveServer):
    assert live_server.client.get("/openapi.json").json() == json.loads(SPEC.read_text())


# The checked-in spec, tested against the live service (the test above shows the two are the same document);
# schemathesis.toml says which schema-valid requests the service refuses by design, and why.
schema = schemathesis.openapi.from_path(SPEC, config=SchemathesisConfig.from_path(ROOT / "schemathesis.toml"))


def _key(case: schemathesis.Case) -> str:
    """The key of the scheme the operation declares (schemathesis also checks that it is refused without one)."""
    schemes = {name for requirement in case.operation.definition.raw.get("security", []) for name in requirement}
    return FEED_KEY if "feedKey" in schemes else API_KEY


@schema.parametrize()
@settings(max_examples=40, deadline=None, derandomize=True, suppress_health_check=list(HealthCheck))
def test_api_conforms_to_its_schema(case, live_server: LiveServer):
    case.call_and_validate(base_url=live_server.url, headers=bearer(_key(case)))
