"""Service settings, read from the environment (prefix ``ARAS_``); every one is documented in the README."""

from __future__ import annotations

import os
from typing import Literal

from pydantic import Field, SecretStr, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

Precision = Literal["auto", "float32", "bfloat16"]
"""A network's arithmetic (``ARAS_SEGMENTER_PRECISION``)."""


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="ARAS_", extra="forbid", frozen=True)

    host: str = "127.0.0.1"
    port: int = Field(8000, ge=1, le=65535)
    devices: str | None = None
    """Comma-separated torch devices, one worker each ("cpu,cpu", "cuda:0,cuda:1"); default: every CUDA device,
    else one CPU worker per core."""
    queue_size: int = Field(64, ge=1, le=100_000)
    """Jobs waiting per worker before requests are refused with 429."""
    max_batch: int = Field(32, ge=1, le=1024)
    max_wait_ms: float = Field(0.0, ge=0.0, le=1000.0)
    """How long a /plan batch stays open for more requests. 0: a batch is what queued while the worker was busy,
    which batches under load and adds no latency when idle; raise it to trade latency for larger batches."""
    max_backlog_ms: float | None = Field(500.0, gt=0.0)
    """Most expected work (recent handler time per job, summed) outstanding on a worker before requests are refused
    with 429: under overload the excess is shed at once rather than queued for seconds. None: the queue size only."""
    max_in_flight: int | None = Field(64, ge=1)
    """Requests in progress before new ones are answered 503 with Retry-After (health and metrics exempt), so that
    an event loop that cannot keep up sheds instead of queueing. None: no cap."""
    request_timeout_s: float = Field(10.0, gt=0.0, le=600.0)
    """Per-request deadline inside the service; past it the answer is 504."""
    max_body_bytes: int = Field(16 * 1024 * 1024, ge=1024)
    max_image_pixels: int = Field(12_000_000, ge=1)
    """Largest frame (width × height) decoded; checked from the header before any decoding."""
    cache_ttl_s: float = Field(300.0, gt=0.0)
    cache_max_entries: int = Field(4096, ge=1)
    hamming_k: int = Field(6, ge=0, le=64)
    """Perceptual-hash bits two frames may differ by and still be one scene."""
    speed_bucket_mps: float = Field(2.0, gt=0.0)
    lean_bucket_rad: float = Field(0.1, gt=0.0)
    riskmap_ttl_s: float = Field(600.0, gt=0.0)
    memory_ttl_s: float = Field(30.0, gt=0.0)
    """A stream's hazard memory is forgotten this long after its last frame (service/core/hazard_memory.py)."""
    corridor: bool = False
    """Experimental: search a corridor over 40-80 m before the DWA tracks it (service/core/corridor.py). Off: on the
    held-out benchmark it did no better than the DWA alone (docs/LOG.md), at 2-4x the planner's time."""
    reason_wait_ms: float = Field(30.0, ge=0.0, le=10_000.0)
    """The longest /riskmap waits for the reasoner on a scene it has no answer for; the call goes on in the
    background and later maps use it. Small: a control step must not wait for a VLM."""
    reason_fresh_s: float = Field(2.0, ge=0.0)
    """An answer this young counts fully (service/core/context.py): it describes the road the bike is on."""
    reason_half_life_s: float = Field(10.0, gt=0.0)
    """Past its fresh age, an answer's contextual term halves every this many seconds."""
    reason_max_age_s: float = Field(30.0, gt=0.0)
    """Past this age an answer's contextual term counts nothing."""
    reason_retry_s: float = Field(5.0, gt=0.0)
    """After a failed or degraded background call, how long /riskmap leaves that scene's reasoner alone."""
    redis_url: SecretStr | None = None
    """When set, the scene cache and risk maps live in Redis, shared by every replica. Secret: it may hold the
    password (``redis://:PASSWORD@host:6379/0``, ``rediss://`` for TLS)."""
    redis_retry_s: float = Field(1.0, gt=0.0, le=60.0)
    """While Redis is unreachable a replica caches in its own memory (and says so in /readyz and /metrics); this
    is how often it checks whether Redis is back."""
    reasoner: Literal["heuristic", "openai"] = "heuristic"
    """``heuristic``: the embedded classical-CV rules (not a VLM); ``openai``: any OpenAI-compatible server."""
    openai_base_url: str | None = None
    """e.g. ``https://api.openai.com/v1``, or a local vLLM / Ollama / llama.cpp server's ``.../v1``."""
    openai_model: str | None = None
    openai_api_key: SecretStr | None = None
    openai_timeout_s: float = Field(20.0, gt=0.0, le=600.0)
    openai_max_side: int = Field(768, ge=64, le=4096)
    """Longest side the frame is resized to before it is sent: image tokens dominate a VLM's latency."""
    segmenter: Literal["classical", "learned", "grounded-sam"] = "learned"
    """``learned``: the small network of our own, trained on simulated frames only, shipped with its weights
    (service/backends/learned.py; it beat the classical rules on the held-out benchmark); ``classical``: the
    classical-CV rules; ``grounded-sam``: Grounding DINO + SAM from local checkpoints."""
    segmenter_weights: str | None = None
    """A weights file for ``learned`` (``aras train segmenter``); default: the shipped one. Checked when the workers
    load: weights that do not load or have other classes keep /readyz at 503, and the log names the file."""
    segmenter_precision: Precision = "auto"
    """The ``learned`` network's arithmetic. ``auto``: bfloat16 on a CPU that computes it natively (AVX512-BF16 or
    AMX), the network in about 0.76× its float32 time at the same labels; float32 elsewhere, a GPU included."""
    gdino_path: str | None = None
    """Local directory of a Grounding DINO checkpoint (transformers format)."""
    sam_path: str | None = None
    """Local directory of a SAM checkpoint (transformers format)."""
    road_surface: Literal["classical", "none"] = "classical"
    """``classical``: the embedded classical-CV colour rule finds where the road ends, and a pixel off it costs
    ``FusionWeights.off_road`` (service/backends/road_surface.py); ``none``: the road's edges are not looked for."""
    depth: Literal["provided", "depth-anything", "none"] = "provided"
    """``provided``: a depth image sent with /riskmap; ``depth-anything``: estimated from the frame when none is
    sent; ``none``: depth unknown (its factor is 0)."""
    depth_model_path: str | None = None
    """Local directory of a Depth Anything checkpoint (transformers format)."""
    log_level: Literal["debug", "info", "warning", "error"] = "info"
    api_keys: SecretStr | None = None
    """A comma list of keys, or ``@/path/to/file`` with one key per line (a mounted Kubernetes Secret). Set, every
    endpoint but /livez, /readyz and the dashboard's page needs ``Authorization: Bearer <key>``; unset, the
    service is open (local development)."""
    feed_keys: SecretStr | None = None
    """The keys that may POST /dashboard/feed (what the rider's dashboard shows next), in the form of
    ``api_keys``; an API key alone may not."""
    metrics_public: bool = False
    """True: /metrics needs no key, for a scraper that sends none."""
    cors_origins: str | None = None
    """Comma-separated origins (``https://dash.example.com``) whose pages may call the API from a browser, e.g. a
    dashboard served elsewhere; ``*`` for any. Unset: no CORS headers (same-origin pages, such as /dashboard/)."""

    @model_validator(mode="after")
    def _backends_are_configured(self) -> Settings:
        needs = {
            "ARAS_REASONER=openai": (
                self.reasoner == "openai",
                {"ARAS_OPENAI_BASE_URL": self.openai_base_url, "ARAS_OPENAI_MODEL": self.openai_model},
            ),
            "ARAS_SEGMENTER=grounded-sam": (
                self.segmenter == "grounded-sam",
                {"ARAS_GDINO_PATH": self.gdino_path, "ARAS_SAM_PATH": self.sam_path},
            ),
            "ARAS_DEPTH=depth-anything": (
                self.depth == "depth-anything",
                {"ARAS_DEPTH_MODEL_PATH": self.depth_model_path},
            ),
        }
        for choice, (chosen, required) in needs.items():
            missing = [name for name, value in required.items() if chosen and not value]
            if missing:
                raise ValueError(f"{choice} needs {', '.join(missing)}")
        return self

    def cors_origin_list(self) -> list[str]:
        return [origin.strip() for origin in (self.cors_origins or "").split(",") if origin.strip()]

    def device_list(self) -> list[str]:
        if self.devices:
            return [device.strip() for device in self.devices.split(",") if device.strip()]
        import torch

        count = torch.cuda.device_count() if torch.cuda.is_available() else 0
        return [f"cuda:{index}" for index in range(count)] or ["cpu"] * (os.cpu_count() or 1)
