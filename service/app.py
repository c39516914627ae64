"""``create_app(settings)``: the FastAPI app, with a lifespan that starts and stops the worker pool and the cache."""

from __future__ import annotations

from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

from fastapi import FastAPI
from fastapi.middleware.cors import CORSMiddleware

from service import __version__
from service.api.auth import AccessPolicy, AuthMiddleware, install_openapi_security
from service.api.errors import install_error_handlers
from service.api.keys import load_keys
from service.api.middleware import BodyLimitMiddleware, InFlightLimitMiddleware, ObservabilityMiddleware
from service.api.routes import dashboard, health, plan, reason, riskmap
from service.cache.fallback import FallbackStore
from service.cache.hazard_memories import HazardMemoryStore
from service.cache.riskmaps import RiskMapStore
from service.cache.scene_cache import CacheSettings, SceneCache
from service.cache.stores import MemoryStore, RedisStore, Store
from service.core.context import Fading
from service.engine import DeviceEngine, batched_kinds, build_remote_reasoner, local_reasoner_names, segmenter_name
from service.observability import Metrics, new_metrics
from service.pool import PoolSettings, WorkerPool
from service.serving.context import Services
from service.serving.reasoning import AsyncReasoning
from service.settings import Settings

DESCRIPTION = """Rider assistance from a motorcycle's front camera: hazards with contextual risk (/reason), a
per-pixel risk map (/riskmap), and the recommended throttle and steering (/plan). Every error answers
`{"error": {"code", "message", "field"}}`. The embedded default reasoner and segmenter are classical computer
vision, not a VLM."""


def _store(settings: Settings, metrics: Metrics) -> Store:
    local = MemoryStore(max_entries=settings.cache_max_entries)
    if settings.redis_url:
        shared = RedisStore(settings.redis_url.get_secret_value())
        return FallbackStore(shared, local, settings.redis_retry_s, metrics)
    return local


def _access_policy(settings: Settings) -> AccessPolicy:
    public = health.PUBLIC_PATHS | ({health.METRICS_PATH} if settings.metrics_public else set())
    return AccessPolicy(open_paths=frozenset(public | dashboard.PAGE_PATHS), feed_route=dashboard.FEED_ROUTE)


def create_app(settings: Settings | None = None) -> FastAPI:
    settings = settings or Settings()
    # Read here, not in the lifespan: a key file that cannot be read stops the service before it listens.
    api_keys, feed_keys = load_keys("ARAS_API_KEYS", settings.api_keys), load_keys("ARAS_FEED_KEYS", settings.feed_keys)
    policy = _access_policy(settings)
    metrics = new_metrics()

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        store = _store(settings, metrics)
        await store.ping()  # so that a password Redis refuses is logged at start-up, not at the first request
        devices = settings.device_list()
        pool = WorkerPool(
            devices,
            lambda device: DeviceEngine(device, settings).handlers(),
            PoolSettings(
                queue_size=settings.queue_size,
                max_batch=settings.max_batch,
                max_wait_s=settings.max_wait_ms / 1e3,
                max_backlog_s=None if settings.max_backlog_ms is None else settings.max_backlog_ms / 1e3,
                batchable=batched_kinds(settings, devices),
            ),
            metrics,
        )
        await pool.start()
        remote = build_remote_reasoner(settings)
        model, prompt_version = (remote.model, remote.prompt_version) if remote else local_reasoner_names(settings)
        cache_settings = CacheSettings(
            ttl_s=settings.cache_ttl_s,
            hamming_k=settings.hamming_k,
            speed_bucket_mps=settings.speed_bucket_mps,
            lean_bucket_rad=settings.lean_bucket_rad,
            lock_ttl_s=settings.request_timeout_s,  # no computation outlives the request that started it
        )
        fading = Fading(settings.reason_fresh_s, settings.reason_half_life_s, settings.reason_max_age_s)
        reasoning = AsyncReasoning(settings.reason_wait_ms / 1e3, settings.reason_retry_s, fading)
        app.state.services = Services(
            settings=settings,
            metrics=metrics,
            pool=pool,
            store=store,
            scenes=SceneCache(store, cache_settings, metrics),
            riskmaps=RiskMapStore(store, settings.riskmap_ttl_s, metrics),
            memories=HazardMemoryStore(store, settings.memory_ttl_s),
            reasoner_model=model,
            prompt_version=prompt_version,
            segmenter_name=segmenter_name(settings),
            remote_reasoner=remote,
            reasoning=reasoning,
        )
        try:
            yield
        finally:
            await reasoning.close()
            await pool.stop()
            await store.close()
            if remote is not None:
                await remote.aclose()

    app = FastAPI(title="ARAS", version=__version__, description=DESCRIPTION, lifespan=lifespan)
    install_error_handlers(app)
    for module in (reason, riskmap, plan, health):
        app.include_router(module.router)
    dashboard.install(app)
    install_openapi_security(app, policy)
    app.add_middleware(BodyLimitMiddleware, max_bytes=settings.max_body_bytes)
    if settings.max_in_flight is not None:
        app.add_middleware(InFlightLimitMiddleware, max_in_flight=settings.max_in_flight)
    # Outside the limits, so a caller without a key learns nothing about them; inside CORS, so a browser can read
    # its 401 (and a preflight, which carries no key, is answered by CORS).
    app.add_middleware(AuthMiddleware, policy=policy, api_keys=api_keys, feed_keys=feed_keys)
    if settings.cors_origin_list():  # outside the limits: a browser can read their 413 and 503 answers too
        app.add_middleware(
            CORSMiddleware,
            allow_origins=settings.cors_origin_list(),
            allow_methods=["GET", "POST"],
            allow_headers=["*"],
            expose_headers=["X-Request-ID", "X-Riskmap-Id", "X-Max-Cost", "Retry-After"],
        )
    app.add_middleware(ObservabilityMiddleware, metrics=metrics)  # outermost: sees every answer, 413s included
    return app
