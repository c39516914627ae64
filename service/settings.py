"""Service settings, read from the environment (prefix ``ARAS_``); every one is documented in the README."""

from __future__ import annotations

import os
from typing import Literal

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict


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
    redis_url: str | None = None
    """When set, the scene cache and risk maps live in Redis, shared by every replica."""
    reasoner: Literal["heuristic"] = "heuristic"
    segmenter: Literal["classical"] = "classical"
    depth: Literal["provided", "none"] = "provided"
    """``provided``: use a depth image sent with /riskmap; ``none``: ignore depth (depth factor unknown)."""
    log_level: Literal["debug", "info", "warning", "error"] = "info"

    def device_list(self) -> list[str]:
        if self.devices:
            return [device.strip() for device in self.devices.split(",") if device.strip()]
        import torch

        count = torch.cuda.device_count() if torch.cuda.is_available() else 0
        return [f"cuda:{index}" for index in range(count)] or ["cpu"] * (os.cpu_count() or 1)
