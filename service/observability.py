"""Prometheus metrics, one registry per app (so test apps never collide), shared by the pool and the cache."""

from __future__ import annotations

from dataclasses import dataclass

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram

LATENCY_BUCKETS = (0.0005, 0.001, 0.002, 0.003, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0)


@dataclass(frozen=True)
class Metrics:
    registry: CollectorRegistry
    requests: Counter
    """labels: route, method, status"""
    request_seconds: Histogram
    """labels: route, method, status"""
    queue_depth: Gauge
    """labels: worker"""
    batch_size: Histogram
    """labels: kind"""
    inference_seconds: Histogram
    """labels: backend (e.g. planner, reasoner:heuristic-cv, segmenter:classical-cv)"""
    cache_events: Counter
    """labels: cache (scene | riskmap), result (hit | miss)"""
    cache_fallback: Gauge
    """1 while the shared store (Redis) is unreachable and this replica caches in its own memory"""
    cache_fallbacks: Counter
    """Times the shared store was lost: a count that climbs while the gauge reads 0 means Redis is flapping"""
    worker_restarts: Counter
    """labels: worker"""
    workers_alive: Gauge
    reason_wait_seconds: Histogram
    """How long a /riskmap waited for the reasoner (at most ARAS_REASON_WAIT_MS): what it cost a control step"""
    reason_background: Counter
    """labels: outcome (started | answered | degraded | failed | refused): background reasoner calls of /riskmap"""
    reason_age_seconds: Histogram
    """labels: source (reasoner | stream): the age of the reasoning each risk map used"""


def new_metrics() -> Metrics:
    registry = CollectorRegistry()
    return Metrics(
        registry=registry,
        requests=Counter("aras_requests", "HTTP requests", ["route", "method", "status"], registry=registry),
        request_seconds=Histogram(
            "aras_request_seconds",
            "HTTP request latency",
            ["route", "method", "status"],
            buckets=LATENCY_BUCKETS,
            registry=registry,
        ),
        queue_depth=Gauge("aras_queue_depth", "Jobs waiting per worker", ["worker"], registry=registry),
        batch_size=Histogram(
            "aras_batch_size", "Jobs per batch", ["kind"], buckets=(1, 2, 4, 8, 16, 32, 64), registry=registry
        ),
        inference_seconds=Histogram(
            "aras_inference_seconds",
            "Backend time per batch",
            ["backend"],
            buckets=LATENCY_BUCKETS,
            registry=registry,
        ),
        cache_events=Counter("aras_cache", "Cache lookups", ["cache", "result"], registry=registry),
        cache_fallback=Gauge(
            "aras_cache_fallback", "1 while Redis is unreachable and the cache uses local memory", registry=registry
        ),
        cache_fallbacks=Counter(
            "aras_cache_fallbacks", "Times Redis was lost and the cache fell back to memory", registry=registry
        ),
        worker_restarts=Counter("aras_worker_restarts", "Workers restarted after dying", ["worker"], registry=registry),
        workers_alive=Gauge("aras_workers_alive", "Workers alive and loaded", registry=registry),
        reason_wait_seconds=Histogram(
            "aras_reason_wait_seconds",
            "Time /riskmap waited for the reasoner",
            buckets=LATENCY_BUCKETS,
            registry=registry,
        ),
        reason_background=Counter(
            "aras_reason_background", "Background reasoner calls started by /riskmap", ["outcome"], registry=registry
        ),
        reason_age_seconds=Histogram(
            "aras_reason_age_seconds",
            "Age of the reasoning a risk map used",
            ["source"],
            buckets=(0.05, 0.1, 0.25, 0.5, 1.0, 2.0, 5.0, 10.0, 20.0, 30.0, 60.0),
            registry=registry,
        ),
    )


def cache_counters(metrics: Metrics | None, cache: str) -> tuple[Counter, Counter]:
    """The hit and miss counters of one cache; a private registry counts them when nobody exports metrics."""
    events = (metrics or new_metrics()).cache_events
    return events.labels(cache=cache, result="hit"), events.labels(cache=cache, result="miss")
