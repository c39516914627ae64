"""docker/k8s/: every manifest validates strictly (unknown fields are errors) against the Kubernetes API schemas
that kubernetes-validate ships (offline), and the pieces fit: probes on the service's health routes, a GPU per
replica, settings that the service accepts, and names that point at each other."""

from __future__ import annotations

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
    settings = settings_from_env(settings_data)
    assert settings.port == aras["ports"][0]["containerPort"]
    assert settings.host == "0.0.0.0"
    assert settings.segmenter == "grounded-sam" and settings.depth == "depth-anything"

    (volume,) = pod["volumes"]
    assert ("PersistentVolumeClaim", volume["persistentVolumeClaim"]["claimName"]) in manifests
    (mount,) = aras["volumeMounts"]
    assert mount["readOnly"] and all(
        path.startswith(mount["mountPath"] + "/")
        for path in (settings.gdino_path, settings.sam_path, settings.depth_model_path)
    )

    redis = urlsplit(settings.redis_url.get_secret_value() if settings.redis_url else "")
    service = manifests[("Service", redis.hostname)]
    assert redis.port in [port["port"] for port in service["spec"]["ports"]]
    assert service["spec"]["selector"] == manifests[("Deployment", redis.hostname)]["spec"]["selector"]["matchLabels"]


def test_the_api_key_is_a_secret_reference_never_a_value() -> None:
    manifests = resources()
    (key,) = container(manifests[("Deployment", "aras")])["env"]
    assert key["name"] == "ARAS_OPENAI_API_KEY" and "value" not in key
    assert key["valueFrom"]["secretKeyRef"]["optional"] is True  # the embedded reasoner needs none
    assert not [kind for kind, _ in manifests if kind == "Secret"]
    assert not [name for name in manifests[("ConfigMap", "aras-settings")]["data"] if "KEY" in name]


def test_the_service_selects_the_replicas_and_redis_is_a_bounded_lru_cache() -> None:
    manifests = resources()
    deployment = manifests[("Deployment", "aras")]
    service = manifests[("Service", "aras")]
    assert service["spec"]["selector"] == deployment["spec"]["selector"]["matchLabels"]
    assert deployment["spec"]["template"]["metadata"]["labels"] == deployment["spec"]["selector"]["matchLabels"]
    assert [port["targetPort"] for port in service["spec"]["ports"]] == [container(deployment)["ports"][0]["name"]]

    args = container(manifests[("Deployment", "aras-redis")])["args"]
    assert args[args.index("--maxmemory-policy") + 1] == "allkeys-lru" and "--maxmemory" in args
