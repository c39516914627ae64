"""``aras carla`` without the carla package or without a server: one line on stderr, exit status 2, and no
service started."""

from __future__ import annotations

import socket
import sys
from pathlib import Path

import pytest

from clients.carla_bridge.frames import UePose
from clients.carla_bridge.world import parse_spawn_point
from service.cli import main

SCENARIO = str(Path(__file__).parents[2] / "clients" / "sim" / "scenarios" / "paper-1-small-pothole-in-lane.json")


@pytest.fixture(autouse=True)
def _no_service(monkeypatch: pytest.MonkeyPatch) -> None:
    """CARLA is connected to first: a failed connection must never get as far as starting the service."""

    def refuse(url: str | None, keys: object) -> None:
        raise AssertionError("the service was started before CARLA was reached")

    monkeypatch.setattr("clients.carla_bridge.run.service_url", refuse)


def _closed_port() -> int:
    """A loopback port nothing listens on (bound, then released)."""
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def _one_line(capsys: pytest.CaptureFixture[str]) -> str:
    captured = capsys.readouterr()
    assert captured.out == ""
    lines = captured.err.splitlines()
    assert len(lines) == 1, captured.err
    return lines[0]


def test_no_server_reachable_is_one_line_and_exit_status_2(capsys: pytest.CaptureFixture[str]):
    port = _closed_port()
    argv = ["carla", "--scenario", SCENARIO, "--port", str(port), "--timeout", "0.5"]
    assert main(argv) == 2
    line = _one_line(capsys)
    assert line.startswith(f"aras carla: no CARLA server reachable at 127.0.0.1:{port}")


def test_without_the_carla_package_it_is_one_line_and_exit_status_2(
    capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
):
    monkeypatch.setitem(sys.modules, "carla", None)  # what `import carla` meets when the extra is not installed
    assert main(["carla", "--scenario", SCENARIO]) == 2
    assert _one_line(capsys) == "aras carla: the carla package is not installed (pip install -e '.[carla]')"


def test_spawn_points_parse_as_an_index_or_a_carla_transform():
    assert parse_spawn_point("7") == 7
    assert parse_spawn_point("-12.5, 40, 0.3, 90") == UePose(-12.5, 40.0, 0.3, yaw=90.0)


@pytest.mark.parametrize("spawn_point", ["-1", "1,2,3", "north", "1,2,nan,0"])
def test_a_malformed_spawn_point_is_one_line(capsys: pytest.CaptureFixture[str], spawn_point: str):
    assert main(["carla", "--scenario", SCENARIO, f"--spawn-point={spawn_point}"]) == 2
    assert _one_line(capsys).startswith("aras carla: --spawn-point: ")
