"""The dashboard in a real browser: an uploaded simulator frame shows the service's own answer, and the page
follows a running ``aras sim --publish``."""

from __future__ import annotations

import json
import math
import os
import re
import subprocess
import sys
from pathlib import Path

import cv2
import httpx
import numpy as np
import pytest
from playwright.sync_api import Page, expect

from clients.sim.render import Renderer
from clients.sim.scenario import load_scenario
from service.imaging import encode_depth_png
from tests.dashboard.conftest import enter_key, screenshot
from tests.service.conftest import API_KEY, FEED_KEY

SCENARIOS = Path(__file__).parents[2] / "clients" / "sim" / "scenarios"
PAPER_1 = SCENARIOS / "paper-1-small-pothole-in-lane.json"
SPEED, LEAN, GOAL_AHEAD_M = 8.0, 0.0, 40.0
WAIT_MS = 60_000


@pytest.fixture
def frame_files(tmp_path: Path) -> tuple[Path, Path]:
    """Paper scenario 1, trial 0, rendered 12 m before the pothole: the frame (JPEG) and its depth (16-bit PNG)."""
    trial = load_scenario(PAPER_1).trial(0)
    pothole = trial.world.hazards[0]
    _, y, yaw, _ = trial.start
    frame = Renderer(trial.intrinsics, trial.mount).render(
        trial.world, trial.appearance, pothole.x - 12.0, y, yaw, jpeg=True
    )
    image, depth = tmp_path / "frame.jpg", tmp_path / "depth.png"
    image.write_bytes(cv2.imencode(".jpg", frame.image)[1].tobytes())
    depth.write_bytes(encode_depth_png(frame.depth))
    return image, depth


def _api_answer(api: httpx.Client, image: Path, depth: Path) -> dict:
    """The service's own /plan answer for the inputs the page sends (README, Dashboard)."""
    data = image.read_bytes()
    height, width = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR).shape[:2]
    camera = api.get("/dashboard/camera", params={"width": width, "height": height, "lean": LEAN}).json()
    fields = {"speed": str(SPEED), "lean": str(LEAN)}
    riskmap = api.post(
        "/riskmap",
        files={"image": ("f.jpg", data, "image/jpeg"), "depth": ("d.png", depth.read_bytes(), "image/png")},
        data=fields | {k: str(v) for k, v in camera["intrinsics"].items()},
    ).json()
    body = {
        "state": {"x": 0.0, "y": 0.0, "yaw": 0.0, "v": SPEED, "steer": 0.0, "lean": LEAN},
        "goal": {"x": GOAL_AHEAD_M, "y": 0.0},
        "intrinsics": camera["intrinsics"],
        "extrinsics": camera["extrinsics"],
        "riskmap_id": riskmap["riskmap_id"],
        "planner": {"desired_speed": SPEED},
    }
    response = api.post("/plan", json=body)
    response.raise_for_status()
    return response.json()


def _shown_value(text: str) -> float:
    return float(re.search(r"-?\d+\.\d+", text).group())


def test_an_uploaded_frame_shows_the_heat_overlay_trajectory_hazards_and_the_apis_action(
    page: Page, service_url: str, api: httpx.Client, frame_files: tuple[Path, Path], tmp_path: Path
):
    image, depth = frame_files
    page.goto(f"{service_url}/dashboard")
    enter_key(page)
    page.set_input_files("#image", str(image))
    page.fill("#speed", str(SPEED))
    page.fill("#lean", str(LEAN))
    page.locator("details summary").click()
    page.set_input_files("#depth", str(depth))
    page.click("#analyse")

    trajectory = page.locator("#trajectory")
    expect(trajectory).not_to_have_attribute("data-points", "0", timeout=WAIT_MS)
    assert int(trajectory.get_attribute("data-visible")) > 0
    overlay = page.locator("#frame-image")
    expect(overlay).to_have_attribute("src", re.compile(r"^blob:"))  # the heat view, fetched with the key
    assert overlay.evaluate("img => img.complete && img.naturalWidth") == 640
    expect(page.locator("#hazards tbody tr.hazard").filter(has_text="pothole").first).to_be_visible()
    expect(page.locator("#reasoner-model")).to_contain_text("heuristic")  # the embedded default, not a VLM
    expect(page.locator("#road-surface")).to_contain_text(re.compile(r"classical-cv: seen; \d+ % of the frame off it"))

    answer = _api_answer(api, image, depth)
    throttle, steer = page.locator("#action-throttle"), page.locator("#action-steer")
    assert float(throttle.get_attribute("data-a")) == pytest.approx(answer["a"], abs=1e-9)
    assert float(steer.get_attribute("data-delta-dot")) == pytest.approx(answer["delta_dot"], abs=1e-9)
    a_sign = {"accelerate": 1, "brake": -1, "hold": 1}[throttle.get_attribute("data-action")]
    assert a_sign * _shown_value(throttle.inner_text()) == pytest.approx(answer["a"], abs=0.005)
    rate_sign = {"left": 1, "right": -1, "straight": 1}[steer.get_attribute("data-action")]
    assert rate_sign * _shown_value(steer.inner_text()) == pytest.approx(answer["delta_dot"], abs=0.0005)
    expect(page.locator("#health-ready")).to_have_text("ready", timeout=WAIT_MS)
    expect(page.locator("#health-latency")).to_contain_text(re.compile(r"/plan \d+\.\d ms"), timeout=WAIT_MS)
    screenshot(page, tmp_path, "dashboard-upload.png")


@pytest.fixture
def short_scenario(tmp_path: Path) -> Path:
    """Paper scenario 1 cut short: the goal at 25 m, one trial."""
    scenario = json.loads(PAPER_1.read_text())
    scenario |= {"name": "dashboard-paper-1", "trials": 1}
    scenario["goal"]["s_m"] = 25.0
    path = tmp_path / "short.json"
    path.write_text(json.dumps(scenario))
    return path


def test_the_watch_view_follows_aras_sim_publish(page: Page, service_url: str, short_scenario: Path, tmp_path: Path):
    page.goto(f"{service_url}/dashboard/?view=watch")
    enter_key(page)
    counter = page.locator("#frame-count")
    expect(counter).to_have_attribute("data-count", "0")
    command = [sys.executable, "-m", "service.cli", "sim", "--scenario", str(short_scenario), "--url", service_url]
    keys = {"ARAS_API_KEY": API_KEY, "ARAS_FEED_KEY": FEED_KEY}  # from the environment: not in the process list
    sim = subprocess.Popen(
        [*command, "--publish", "--json"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, env={**os.environ, **keys}
    )
    try:
        page.wait_for_function(
            "() => Number(document.querySelector('#frame-count').dataset.count) >= 1", timeout=WAIT_MS
        )
        first = int(counter.get_attribute("data-count"))
        page.wait_for_function(
            f"() => Number(document.querySelector('#frame-count').dataset.count) >= {first + 3}", timeout=WAIT_MS
        )
        expect(page.locator("#feed-run")).to_contain_text("dashboard-paper-1")
        expect(page.locator("#trajectory")).not_to_have_attribute("data-points", "0")
        expect(page.locator("#road-surface")).to_contain_text("classical-cv: seen")
        screenshot(page, tmp_path, "dashboard-watch.png")
        out, err = sim.communicate(timeout=120)
    finally:
        if sim.poll() is None:
            sim.kill()
            sim.wait()
    assert sim.returncode == 0, err.decode()
    assert API_KEY.encode() not in out + err and FEED_KEY.encode() not in out + err
    report = json.loads(out)
    assert report["trials"] == 1
    assert int(page.locator("#feed-step").inner_text()) > 0
    assert math.isfinite(float(page.locator("#action-throttle").get_attribute("data-a")))
