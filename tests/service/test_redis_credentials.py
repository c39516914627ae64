"""A Redis that asks for a password (requirepass), reached over real HTTP through the service: the right password
shares the cache, a wrong or missing one is a clear start-up error and /readyz 503 naming the store; and
``rediss://`` (TLS) with a password works."""

from __future__ import annotations

import shutil
import subprocess
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import httpx
import pytest
import redis

from service.app import create_app
from service.server import serving_in_thread
from service.settings import Settings
from tests.service.conftest import RedisServer, Sample, running_redis

PASSWORD = "correct-horse-battery-" + uuid.uuid4().hex
WRONG = "wrong-staple-" + uuid.uuid4().hex


@pytest.fixture(scope="module")
def guarded(tmp_path_factory: pytest.TempPathFactory) -> Iterator[RedisServer]:
    with running_redis(tmp_path_factory.mktemp("redis-auth") / "redis.log", password=PASSWORD) as server:
        yield server


@pytest.fixture(scope="module")
def certificate(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """A self-signed certificate for 127.0.0.1 and its key (the certificate is its own CA)."""
    openssl = shutil.which("openssl")
    if openssl is None:
        pytest.fail("openssl is required to make the TLS test's certificate")
    folder = tmp_path_factory.mktemp("tls")
    cert, key = folder / "cert.pem", folder / "key.pem"
    request = ["req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "1", "-subj", "/CN=127.0.0.1"]
    subprocess.run(
        [openssl, *request, "-addext", "subjectAltName=IP:127.0.0.1", "-keyout", str(key), "-out", str(cert)],
        check=True,
        capture_output=True,
    )
    return cert, key


@contextmanager
def _service(redis_url: str) -> Iterator[httpx.Client]:
    app = create_app(Settings(devices="cpu", redis_url=redis_url, redis_retry_s=60.0))
    with serving_in_thread(app) as url, httpx.Client(base_url=url, timeout=30.0) as client:
        yield client


def test_the_right_password_shares_the_cache_in_redis(guarded: RedisServer, sample: Sample):
    scene_id = uuid.uuid4().hex
    with _service(guarded.url) as client:
        ready = client.get("/readyz")
        assert ready.status_code == 200 and ready.json()["cache"] == "redis"
        form = {"files": {"image": ("f.jpg", sample.jpeg, "image/jpeg")}, "data": {"speed": "5", "scene_id": scene_id}}
        assert client.post("/reason", **form).json()["cached"] is False
        assert client.post("/reason", **form).json()["cached"] is True
    stored = redis.Redis.from_url(guarded.url)
    try:
        assert stored.keys("aras:v:*"), "the answers were not stored in Redis"
    finally:
        stored.close()


@pytest.mark.parametrize("password", [WRONG, None], ids=["wrong-password", "no-password"])
def test_a_refused_password_is_a_start_up_error_and_readyz_503(
    guarded: RedisServer, password: str | None, caplog: pytest.LogCaptureFixture
):
    with caplog.at_level("INFO"), _service(guarded.url_with(password)) as client:
        started = [record for record in caplog.records if record.levelname == "ERROR"]
        ready = client.get("/readyz")
    assert any("refused the credentials of ARAS_REDIS_URL" in record.getMessage() for record in started), (
        "no start-up error says the credentials were refused"
    )
    assert ready.status_code == 503 and ready.headers["retry-after"] == "1"
    error = ready.json()["error"]
    assert error["code"] == "not_ready" and "redis refused the credentials" in error["message"]
    assert WRONG not in caplog.text and PASSWORD not in caplog.text


def test_rediss_with_a_password_works(tmp_path: Path, certificate: tuple[Path, Path]):
    with running_redis(tmp_path / "redis.log", password=PASSWORD, tls=certificate) as server:
        assert server.url.startswith("rediss://")
        with _service(server.url) as client:
            ready = client.get("/readyz")
            assert ready.status_code == 200 and ready.json()["cache"] == "redis"
