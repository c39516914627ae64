"""What a benchmark reads off the service it measures (``service.server.serving_in_process``): its memory, its
CPU time and its Prometheus metrics."""

from __future__ import annotations

import os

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


def process_cpu_s(pid: int) -> float:
    """User plus system CPU seconds a process has used so far, from /proc/PID/stat (Linux)."""
    with open(f"/proc/{pid}/stat", encoding="ascii") as stat:
        # The fields after the command's closing parenthesis start at the third, the state; utime and stime are
        # the 14th and 15th.
        fields = stat.read().rpartition(")")[2].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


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
