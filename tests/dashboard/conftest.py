"""A live service with keys (as deployed), Debian's chromium under Playwright, and a page on /dashboard/ for each
test."""

from __future__ import annotations

import os
import shutil
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
from playwright.sync_api import Browser, Page, expect, sync_playwright

from service.app import create_app
from service.server import serving_in_thread
from service.settings import Settings
from tests.service.conftest import API_KEY, FEED_KEY, bearer

CHROMIUM = "/usr/bin/chromium"
# Headless, and off the network: no QUIC, no first-run, background, component or sync traffic.
CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]
DOCS = Path(__file__).parents[2] / "docs"


@pytest.fixture(scope="session")
def service_url() -> Iterator[str]:
    """Takes ``API_KEY``, and ``FEED_KEY`` to publish."""
    with serving_in_thread(create_app(Settings(devices="cpu", api_keys=API_KEY, feed_keys=FEED_KEY))) as url:
        yield url


@pytest.fixture(scope="session")
def api(service_url: str) -> Iterator[httpx.Client]:
    """Sends ``API_KEY``."""
    with httpx.Client(base_url=service_url, timeout=60.0, headers=bearer(API_KEY)) as client:
        yield client


def enter_key(page: Page) -> None:
    """Type the API key in when the page asks for it, as a person would."""
    form = page.locator("#key-form")
    expect(form).to_be_visible(timeout=30_000)
    page.fill("#api-key", API_KEY)
    page.click("#save-key")
    expect(form).to_be_hidden()
    assert page.evaluate("() => sessionStorage.getItem('aras.apiKey')") == API_KEY
    assert API_KEY not in page.url


@pytest.fixture(scope="package")
def browser() -> Iterator[Browser]:
    # Package-scoped, not session: Playwright's sync API runs an event loop on this thread while it is open,
    # and later tests elsewhere that call asyncio.run would find it running.
    if not Path(CHROMIUM).exists():
        pytest.fail(f"{CHROMIUM} is required: apt-get install chromium (make system-deps)")
    with sync_playwright() as playwright:
        browser = playwright.chromium.launch(executable_path=CHROMIUM, headless=True, args=CHROMIUM_ARGS)
        yield browser
        browser.close()


@pytest.fixture
def page(browser: Browser) -> Iterator[Page]:
    context = browser.new_context(viewport={"width": 1400, "height": 1000})
    page = context.new_page()
    errors: list[str] = []
    page.on("pageerror", lambda error: errors.append(str(error)))
    yield page
    context.close()
    assert not errors, f"the page threw: {errors}"


def screenshot(page: Page, tmp_path: Path, name: str) -> Path:
    """A PNG of the whole page under tmp_path; also docs/NAME when ARAS_WRITE_SCREENSHOTS=1."""
    path = tmp_path / name
    page.screenshot(path=str(path), full_page=True)
    if os.environ.get("ARAS_WRITE_SCREENSHOTS") == "1":
        shutil.copyfile(path, DOCS / name)
    return path
