"""docker/compose.yaml against the Compose Specification's JSON schema (vendored, schemas/README.md), as Docker
Compose would read it (variables interpolated, profiles applied) with no env file and with docker/vlm.env; then
the wiring the stack depends on: readiness, replicas that scale, an LRU Redis, the VLM on a GPU."""

from __future__ import annotations

import json
import re
import shlex
from typing import Any
from urllib.parse import urlsplit

import jsonschema
import pytest
import yaml

from tests.deploy.files import DOCKER, DOCKERFILES, REPO, dockerfile_env, settings_from_env

SCHEMA = json.loads((REPO / "tests/deploy/schemas/compose-spec.json").read_text())
_VARIABLE = re.compile(r"\$\{(\w+)(?::?([-?])([^}]*))?\}")
CALLER = {"ARAS_API_KEYS": "api-key-1", "ARAS_FEED_KEYS": "feed-key-1", "ARAS_REDIS_PASSWORD": "0123abcd"}
"""What the shell that runs compose exports (README, Authentication)."""


def env_file(name: str) -> dict[str, str]:
    lines = (DOCKER / name).read_text().splitlines()
    return dict(line.split("=", 1) for line in lines if line.strip() and not line.startswith("#"))


def interpolate(node: Any, variables: dict[str, str]) -> Any:
    """Compose's ${NAME}, ${NAME:-default}, ${NAME-default} and ${NAME:?error} in every string value, from
    `variables` ($$ is a literal $)."""
    if isinstance(node, dict):
        return {key: interpolate(value, variables) for key, value in node.items()}
    if isinstance(node, list):
        return [interpolate(value, variables) for value in node]
    if isinstance(node, str):

        def value(match: re.Match[str]) -> str:
            name, kind, text = match.groups()
            if kind == "?" and name not in variables:
                raise ValueError(f"compose stops: {text}")
            return variables.get(name, text if kind == "-" else "")

        done = _VARIABLE.sub(value, node.replace("$$", "\0"))
        assert "$" not in done, f"interpolation this test does not know: {node!r}"
        return done.replace("\0", "$")
    return node


def project(variables: dict[str, str]) -> dict[str, Any]:
    """The compose file as `docker compose config` would see it: interpolated, inactive profiles left out."""
    document = interpolate(yaml.safe_load((DOCKER / "compose.yaml").read_text()), variables)
    active = set(filter(None, variables.get("COMPOSE_PROFILES", "").split(",")))
    services = document["services"]
    document["services"] = {name: s for name, s in services.items() if set(s.get("profiles", [])) <= active}
    return document


VARIANTS = {"defaults": CALLER, "vlm.env": CALLER | env_file("vlm.env")}


@pytest.fixture(params=list(VARIANTS), ids=str)
def stack(request: pytest.FixtureRequest) -> dict[str, Any]:
    return project(VARIANTS[request.param])


def test_the_compose_file_matches_the_compose_specification(stack: dict[str, Any]) -> None:
    errors = [f"{error.json_path}: {error.message}" for error in jsonschema.Draft7Validator(SCHEMA).iter_errors(stack)]
    assert errors == []


def test_the_schema_catches_a_typo() -> None:
    """The vendored schema is strict: a misspelt key is an error, not silently ignored."""
    stack = project(CALLER)
    stack["services"]["aras"]["healthchek"] = stack["services"]["aras"].pop("healthcheck")
    assert not jsonschema.Draft7Validator(SCHEMA).is_valid(stack)


def test_readiness_gates_the_stack(stack: dict[str, Any]) -> None:
    services = stack["services"]
    assert "/readyz" in " ".join(services["aras"]["healthcheck"]["test"])
    assert services["nginx"]["depends_on"]["aras"] == {"condition": "service_healthy"}
    assert services["aras"]["depends_on"]["redis"] == {"condition": "service_healthy"}
    for name, service in services.items():  # waiting on a service's health needs one to wait on
        for dependency, condition in service.get("depends_on", {}).items():
            if condition["condition"] == "service_healthy":
                assert "healthcheck" in services[dependency], f"{name} waits on {dependency}, which has none"


def test_the_replicas_scale_behind_nginx(stack: dict[str, Any]) -> None:
    aras = stack["services"]["aras"]
    assert aras["build"] == {"context": "..", "dockerfile": "docker/Dockerfile"}  # the repository root, as documented
    assert aras["deploy"]["replicas"] >= 2
    assert "ports" not in aras and "container_name" not in aras  # either would clash on --scale
    nginx_conf = (DOCKER / "nginx.conf").read_text()
    port = aras["environment"].get("ARAS_PORT") or dockerfile_env(DOCKERFILES[0])["ARAS_PORT"]
    assert f"//127.0.0.1:{port}/readyz" in " ".join(aras["healthcheck"]["test"])
    assert re.search(rf"^\s*server aras:{port} resolve;$", nginx_conf, re.MULTILINE)
    (listen,) = re.findall(r"^\s*listen (\d+);$", nginx_conf, re.MULTILINE)
    assert [mapping.rsplit(":", 1)[1] for mapping in stack["services"]["nginx"]["ports"]] == [listen]
    mounted = {volume.split(":")[0] for volume in stack["services"]["nginx"]["volumes"]}
    assert mounted == {"./nginx.conf"}  # relative to docker/, where it is


def _redis_command(stack: dict[str, Any]) -> list[str]:
    shell, flag, script = stack["services"]["redis"]["command"]
    assert (shell, flag) == ("sh", "-c")
    command = shlex.split(script)
    assert command[:3] == ["exec", "docker-entrypoint.sh", "redis-server"]  # the entrypoint drops root for redis
    return command


def test_redis_is_a_bounded_lru_cache_the_replicas_point_at(stack: dict[str, Any]) -> None:
    command = _redis_command(stack)
    assert command[command.index("--maxmemory-policy") + 1] == "allkeys-lru"
    assert re.fullmatch(r"\d+[kmg]b", command[command.index("--maxmemory") + 1])
    url = urlsplit(stack["services"]["aras"]["environment"]["ARAS_REDIS_URL"])
    assert (url.hostname, url.port) == ("redis", 6379)


def test_redis_asks_for_the_password_the_replicas_send(stack: dict[str, Any]) -> None:
    services, secrets = stack["services"], stack["secrets"]
    command = _redis_command(stack)
    assert command[command.index("--requirepass") + 1] == "$(cat /run/secrets/redis_password)"
    assert services["redis"]["secrets"] == ["redis_password"]
    assert secrets["redis_password"] == {"environment": "ARAS_REDIS_PASSWORD"}
    assert "/run/secrets/redis_password" in " ".join(services["redis"]["healthcheck"]["test"])  # ping with it
    url = urlsplit(services["aras"]["environment"]["ARAS_REDIS_URL"])
    assert url.password == CALLER["ARAS_REDIS_PASSWORD"]


def test_compose_stops_without_a_redis_password() -> None:
    with pytest.raises(ValueError, match="export ARAS_REDIS_PASSWORD"):
        project({name: value for name, value in CALLER.items() if name != "ARAS_REDIS_PASSWORD"})


def test_the_replicas_take_their_keys_from_secrets(stack: dict[str, Any]) -> None:
    aras, secrets = stack["services"]["aras"], stack["secrets"]
    settings = settings_from_env(aras["environment"])
    for setting, value, variable in (
        ("ARAS_API_KEYS", settings.api_keys, "ARAS_API_KEYS"),
        ("ARAS_FEED_KEYS", settings.feed_keys, "ARAS_FEED_KEYS"),
    ):
        assert value is not None, setting
        mounted = value.get_secret_value()
        name = mounted.removeprefix("@/run/secrets/")  # compose mounts a service's secrets there
        assert name in aras["secrets"] and secrets[name] == {"environment": variable}


def test_the_replicas_settings_are_valid_and_hold_no_secret(stack: dict[str, Any]) -> None:
    environment = stack["services"]["aras"]["environment"]
    settings_from_env(environment)
    raw = yaml.safe_load((DOCKER / "compose.yaml").read_text())["services"]["aras"]["environment"]
    secrets = {name: value for name, value in raw.items() if re.search("KEY|TOKEN|SECRET|PASSWORD", name)}
    # Passed through from the caller's environment, or files of secrets: never a value written here.
    assert secrets == {
        "ARAS_OPENAI_API_KEY": None,
        "ARAS_API_KEYS": "@/run/secrets/api_keys",
        "ARAS_FEED_KEYS": "@/run/secrets/feed_keys",
    }
    assert re.fullmatch(r"redis://:\$\{ARAS_REDIS_PASSWORD:\?[^}]+\}@redis:6379/0", raw["ARAS_REDIS_URL"])


def test_without_the_profile_the_embedded_reasoner_serves() -> None:
    stack = project(VARIANTS["defaults"])
    assert set(stack["services"]) == {"aras", "nginx", "redis"}
    assert settings_from_env(stack["services"]["aras"]["environment"]).reasoner == "heuristic"


def test_the_vlm_profile_serves_qwen_on_a_gpu_and_points_the_replicas_at_it() -> None:
    services = project(VARIANTS["vlm.env"])["services"]
    vllm = services["vllm"]
    assert vllm["profiles"] == ["vlm"]
    (device,) = vllm["deploy"]["resources"]["reservations"]["devices"]
    assert (device["driver"], device["capabilities"]) == ("nvidia", ["gpu"])
    served = vllm["command"][vllm["command"].index("--model") + 1]
    assert served == "Qwen/Qwen2.5-VL-3B-Instruct"
    assert "/health" in " ".join(vllm["healthcheck"]["test"])

    settings = settings_from_env(services["aras"]["environment"])
    assert settings.reasoner == "openai"
    assert settings.openai_model == served  # vLLM answers to the name it serves, and only to it
    url = urlsplit(settings.openai_base_url or "")
    assert (url.hostname, url.port, url.path) == ("vllm", 8000, "/v1")  # vLLM's default port
