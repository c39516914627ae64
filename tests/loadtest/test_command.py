"""``aras loadtest`` against the real service of tests/service (loopback, a few requests)."""

from __future__ import annotations

import json

import pytest

from service.cli import main
from tests.service.conftest import API_KEY, LiveServer

REQUIRED = {
    "offered_rps",
    "achieved_rps",
    "p50_ms",
    "p90_ms",
    "p99_ms",
    "p999_ms",
    "max_ms",
    "error_rate",
    "errors_by_class",
    "goodput_rps",
    "cache_hit_rate",
}


def _loadtest(capsys: pytest.CaptureFixture[str], url: str, *extra: str) -> dict:
    assert main(["loadtest", "--url", url, "--api-key", API_KEY, "--shots", "2", "--json", *extra]) == 0
    return json.loads(capsys.readouterr().out)


def test_a_mix_run_reports_every_documented_field(live_server: LiveServer, capsys: pytest.CaptureFixture[str]):
    report = _loadtest(capsys, live_server.url, "--endpoint", "mix", "--rate", "10", "--duration", "2")
    assert set(report) >= REQUIRED and report["endpoint"] == "mix"
    answered = sum(report["statuses"].values())
    assert report["requests"] == answered + report["errors_by_class"].get("timeout", 0)
    assert report["requests"] > 0 and report["offered_rps"] == 10.0
    assert report["p50_ms"] <= report["p99_ms"] <= report["max_ms"]


def test_step_mode_reports_the_highest_rate_that_held(live_server: LiveServer, capsys: pytest.CaptureFixture[str]):
    report = _loadtest(
        capsys, live_server.url, "--endpoint", "plan", "--rate", "5", "--duration", "1", "--step", "--max-rate", "5"
    )
    (step,) = report["steps"]
    assert step["offered_rps"] == 5.0
    assert report["highest_held_rps"] == (5.0 if step["held"] else None)
