"""What a benchmark reads off the service it measures (``service.server.serving_in_process``): its memory and
its Prometheus metrics."""

from __future__ import annotations

import httpx
from prometheus_client.parser import text_string_to_metric_families


def memory_kib(pid: int) -> dict[str, int]:
    """The process's resident memory now (VmRSS) and at its peak (VmHWM), in KiB, from /proc (Linux)."""
    fields = {}
    with open(f"/proc/{pid}/status", encoding="ascii") as status:
        for line in status:
            name, _, value = line.partition(":")
            if name in ("VmRSS", "VmHWM"):
                fields[name] = int(value.split()[0])
    return fields


def metric_sample(text: str, name: str, **labels: str) -> float:
    """One sample of a Prometheus exposition, its labels exactly ``labels``; 0 when it has not been recorded yet
    (as Prometheus counters start)."""
    for family in text_string_to_metric_families(text):
        for sample in family.samples:
            if sample.name == name and sample.labels == labels:
                return sample.value
    return 0.0


def metric_value(client: httpx.Client, name: str, **labels: str) -> float:
    """One sample of the service's /metrics, as ``metric_sample``."""
    return metric_sample(client.get("/metrics").text, name, **labels)
