"""docker/k8s/: every manifest validates strictly (unknown fields are errors) against the Kubernetes API schemas
that kubernetes-validate ships (offline), and the pieces fit: probes on the service's health routes, a GPU per
replica, settings that the service accepts, and names that point at each other."""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

import kubernetes_validate
import pytest

from tests.deploy.files import DOCKER, settings_from_env, yaml_documents

MANIFESTS = sorted((DOCKER / "k8s").glob("*.yaml"))
OLDEST = "1.30.0"
"""The oldest Kubernetes release the manifests are checked against (every field they use is older); the newest the
package knows is checked too."""


def resources() -> dict[tuple[str, str], dict[str, Any]]:
    """(kind, name) → the manifest's resource, over every file."""
    return {
        (document["kind"], document["metadata"]["name"]): document
        for path in MANIFESTS
        for document in yaml_documents(path)
    }


def container(deployment: dict[str, Any]) -> dict[str, Any]:
    (only,) = deployment["spec"]["template"]["spec"]["containers"]
    return only


def env(container: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """name → the container's env entry."""
    return {entry["name"]: entry for entry in container.get("env", [])}


def by_name(entries: list[dict[str, Any]], name: str) -> dict[str, Any]:
    (entry,) = [entry for entry in entries if entry["name"] == name]
    return entry


def secret_ref(entry: dict[str, Any]) -> tuple[str, str]:
    assert "value" not in entry, entry["name"]
    reference = entry["valueFrom"]["secretKeyRef"]
    return reference["name"], reference["key"]


@pytest.mark.parametrize("version", [OLDEST, kubernetes_validate.latest_version()])
@pytest.mark.parametrize("path", MANIFESTS, ids=lambda path: path.name)
def test_the_manifest_validates_strictly(path: Path, version: str) -> None:
    documents = yaml_documents(path)
    assert documents
    for document in documents:
        kubernetes_validate.validate(document, version, strict=True)


def test_validation_is_strict() -> None:
    deployment = resources()[("Deployment", "aras")]
    container(deployment)["readinesProbe"] = container(deployment).pop("readinessProbe")
    with pytest.raises(kubernetes_validate.ValidationError):
        kubernetes_validate.validate(deployment, OLDEST, strict=True)


def test_each_replica_gets_a_gpu_and_the_health_probes() -> None:
    aras = container(resources()[("Deployment", "aras")])
    assert aras["resources"]["limits"]["nvidia.com/gpu"] == 1
    (port,) = aras["ports"]
    probes = {kind: aras[kind]["httpGet"] for kind in ("startupProbe", "livenessProbe", "readinessProbe")}
    assert {kind: probe["path"] for kind, probe in probes.items()} == {
        "startupProbe": "/livez",
        "livenessProbe": "/livez",
        "readinessProbe": "/readyz",
    }
    assert {probe["port"] for probe in probes.values()} == {port["name"]}


def test_the_settings_are_valid_and_wired_to_what_is_deployed() -> None:
    manifests = resources()
    deployment = manifests[("Deployment", "aras")]
    pod, aras = deployment["spec"]["template"]["spec"], container(deployment)
    # Service links would add ARAS_PORT=tcp://... for the Service named aras, which the settings would read.
    assert pod["enableServiceLinks"] is False
    (source,) = aras["envFrom"]
    settings_data = manifests[("ConfigMap", source["configMapRef"]["name"])]["data"]
    # The container's own values override the ConfigMap's; $(REDIS_PASSWORD) as Kubernetes expands it.
    values = {name: e["value"] for name, e in env(aras).items() if name.startswith("ARAS_") and "value" in e}
    values = {name: value.replace("$(REDIS_PASSWORD)", "0123abcd") for name, value in values.items()}
    settings = settings_from_env(settings_data | values)
    assert settings.port == aras["ports"][0]["containerPort"]
    assert settings.host == "0.0.0.0"
    assert settings.segmenter == "grounded-sam" and settings.depth == "depth-anything"

    volume = by_name(pod["volumes"], "models")
    assert ("PersistentVolumeClaim", volume["persistentVolumeClaim"]["claimName"]) in manifests
    mount = by_name(aras["volumeMounts"], "models")
    assert mount["readOnly"] and all(
        path.startswith(mount["mountPath"] + "/")
        for path in (settings.gdino_path, settings.sam_path, settings.depth_model_path)
    )

    redis = urlsplit(settings.redis_url.get_secret_value() if settings.redis_url else "")
    assert redis.password == "0123abcd"
    service = manifests[("Service", redis.hostname)]
    assert redis.port in [port["port"] for port in service["spec"]["ports"]]
    assert service["spec"]["selector"] == manifests[("Deployment", redis.hostname)]["spec"]["selector"]["matchLabels"]


def test_the_secrets_are_references_never_values() -> None:
    manifests = resources()
    aras = container(manifests[("Deployment", "aras")])
    variables = env(aras)
    assert secret_ref(variables["ARAS_OPENAI_API_KEY"]) == ("aras-openai", "api-key")
    assert variables["ARAS_OPENAI_API_KEY"]["valueFrom"]["secretKeyRef"]["optional"] is True  # embedded: none
    assert not [kind for kind, _ in manifests if kind == "Secret"]  # made with kubectl, never in the manifests
    data = manifests[("ConfigMap", "aras-settings")]["data"]
    assert not [name for name in data if re.search("KEY|PASSWORD|REDIS_URL", name)]


def test_the_replicas_api_keys_are_files_of_a_secret() -> None:
    deployment = resources()[("Deployment", "aras")]
    pod, aras = deployment["spec"]["template"]["spec"], container(deployment)
    volume = by_name(pod["volumes"], "keys")
    mount = by_name(aras["volumeMounts"], "keys")
    assert volume["secret"]["secretName"] == "aras-keys" and mount["readOnly"]
    for setting, key in (("ARAS_API_KEYS", "api-keys"), ("ARAS_FEED_KEYS", "feed-keys")):
        assert env(aras)[setting]["value"] == f"@{mount['mountPath']}/{key}"


def test_redis_asks_for_the_password_from_the_secret_the_replicas_send() -> None:
    manifests = resources()
    aras = env(container(manifests[("Deployment", "aras")]))
    redis = container(manifests[("Deployment", "aras-redis")])
    names = list(aras)
    # Kubernetes expands $(REDIS_PASSWORD) only from a variable defined before the one that uses it.
    assert names.index("REDIS_PASSWORD") < names.index("ARAS_REDIS_URL")
    assert "$(REDIS_PASSWORD)@" in aras["ARAS_REDIS_URL"]["value"]
    assert secret_ref(aras["REDIS_PASSWORD"]) == ("aras-redis", "password")
    args = redis["args"]
    assert args[args.index("--requirepass") + 1] == "$(REDIS_PASSWORD)"
    assert secret_ref(env(redis)["REDIS_PASSWORD"]) == ("aras-redis", "password")
    assert secret_ref(env(redis)["REDISCLI_AUTH"]) == ("aras-redis", "password")  # the probe's redis-cli
    assert redis["readinessProbe"]["exec"]["command"] == ["redis-cli", "ping"]


def test_the_service_selects_the_replicas_and_redis_is_a_bounded_lru_cache() -> None:
    manifests = resources()
    deployment = manifests[("Deployment", "aras")]
    service = manifests[("Service", "aras")]
    assert service["spec"]["selector"] == deployment["spec"]["selector"]["matchLabels"]
    assert deployment["spec"]["template"]["metadata"]["labels"] == deployment["spec"]["selector"]["matchLabels"]
    assert [port["targetPort"] for port in service["spec"]["ports"]] == [container(deployment)["ports"][0]["name"]]

    args = container(manifests[("Deployment", "aras-redis")])["args"]
    assert args[args.index("--maxmemory-policy") + 1] == "allkeys-lru" and "--maxmemory" in args
