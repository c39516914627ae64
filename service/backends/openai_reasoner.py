"""The VLM stage behind any OpenAI-compatible chat-completions server (OpenAI, vLLM, Ollama, llama.cpp).

One call per scene: the frame (downscaled, JPEG) and the rider's state go out with a versioned chain-of-thought
prompt and a strict JSON schema; the answer is re-validated here, since not every server enforces the schema.
A failing model never raises: the answer is then ``degraded`` with the reason, and the service carries on.
"""

from __future__ import annotations

import asyncio
import base64
import logging
import math
from dataclasses import dataclass, replace
from pathlib import Path
from string import Template
from typing import Any

import cv2
import httpx
import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from service.backends.base import ReasonedHazard, Reasoning
from service.core.errors import require_finite

log = logging.getLogger(__name__)

PROMPT_FILE = Path(__file__).parent / "prompts" / "hazards-v1.txt"
"""The current prompt; its file name is its version, which goes into the scene-cache key."""
MAX_TOKENS = 1024
"""Bounds the answer (at most 8 hazards of a few sentences each) and so the latency of a runaway model."""
JPEG_QUALITY = 85

ANSWER_SCHEMA: dict[str, Any] = {
    "type": "object",
    "properties": {
        "hazards": {
            "type": "array",
            "items": {
                "type": "object",
                # "reasoning" before "risk": a model writes the fields in order, so it reasons before it scores.
                "properties": {
                    "label": {"type": "string", "description": "Short noun phrase a segmentation model can find."},
                    "reasoning": {"type": "string", "description": "Step by step: what, where, speed, lean."},
                    "risk": {"type": "number", "description": "Contextual risk in [0, 1] for this rider now."},
                },
                "required": ["label", "reasoning", "risk"],
                "additionalProperties": False,
            },
        },
        "summary": {"type": "string"},
    },
    "required": ["hazards", "summary"],
    "additionalProperties": False,
}
"""Strict mode needs every property required and no additional ones, at every level."""

# The nested form: llama.cpp silently ignores the flat {"type": "json_schema", "schema": ...} one.
RESPONSE_FORMAT = {
    "type": "json_schema",
    "json_schema": {"name": "road_hazards", "strict": True, "schema": ANSWER_SCHEMA},
}


@dataclass(frozen=True)
class _Prompt:
    system: str
    user: Template
    """Placeholders: $speed_ms, $speed_kmh, $lean_deg, $lean_side (string.Template: the JSON example's braces
    need no escaping)."""
    repair: str
    """The user turn that asks for JSON again after a malformed answer."""


def _load_prompt(path: Path) -> _Prompt:
    """Sections ``[system]``, ``[user]``, ``[repair]``, in that order, each on a line of its own."""
    text = path.read_text(encoding="utf-8")
    _, system = text.split("[system]\n", 1)
    system, user = system.split("[user]\n", 1)
    user, repair = user.split("[repair]\n", 1)
    return _Prompt(system.strip(), Template(user.strip()), repair.strip())


_PROMPT = _load_prompt(PROMPT_FILE)


def _user_text(speed: float, lean: float) -> str:
    """The user turn's text for a state: speed in m/s, lean in rad (> 0 left)."""
    side = "to the left" if lean > 0 else "to the right" if lean < 0 else "(upright)"
    return _PROMPT.user.substitute(
        speed_ms=f"{speed:.1f}",
        speed_kmh=f"{speed * 3.6:.0f}",
        lean_deg=f"{math.degrees(abs(lean)):.1f}",
        lean_side=side,
    )


def encode_frame(frame: np.ndarray, max_side: int) -> str:
    """An (H, W, 3) uint8 BGR frame as a JPEG data URL, its longest side at most ``max_side`` (never upscaled):
    image tokens dominate a VLM's latency, and a road hazard survives a 768-pixel frame."""
    height, width = frame.shape[:2]
    scale = max_side / max(height, width)
    if scale < 1.0:
        size = (max(1, round(width * scale)), max(1, round(height * scale)))
        frame = cv2.resize(frame, size, interpolation=cv2.INTER_AREA)
    ok, jpeg = cv2.imencode(".jpg", frame, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
    if not ok:
        raise ValueError(f"OpenCV could not JPEG-encode a frame of shape {frame.shape}")
    return "data:image/jpeg;base64," + base64.b64encode(jpeg.tobytes()).decode("ascii")


def build_request(
    model: str, image_url: str, speed: float, lean: float, max_tokens: int = MAX_TOKENS
) -> dict[str, Any]:
    """The chat-completions request body for one frame (``image_url`` from ``encode_frame``) and state."""
    return {
        "model": model,
        "messages": [
            {"role": "system", "content": _PROMPT.system},
            {
                "role": "user",
                "content": [
                    {"type": "image_url", "image_url": {"url": image_url}},
                    {"type": "text", "text": _user_text(speed, lean)},
                ],
            },
        ],
        "response_format": RESPONSE_FORMAT,
        "temperature": 0,
        # max_tokens, deprecated by OpenAI but still accepted there, is the one Ollama and older llama.cpp read.
        "max_tokens": max_tokens,
    }


def with_repair_turn(body: dict[str, Any], bad_answer: str) -> dict[str, Any]:
    """``body`` again, with the bad answer as the assistant's turn and a user turn asking for JSON only."""
    repair = [{"role": "assistant", "content": bad_answer}, {"role": "user", "content": _PROMPT.repair}]
    return {**body, "messages": [*body["messages"], *repair]}


class _Hazard(BaseModel):
    model_config = ConfigDict(extra="ignore", strict=True)

    label: str
    reasoning: str
    risk: float


class _Answer(BaseModel):
    model_config = ConfigDict(extra="ignore", strict=True)

    hazards: list[_Hazard]
    summary: str


class _Message(BaseModel):
    content: str


class _Choice(BaseModel):
    message: _Message


class _Completion(BaseModel):
    choices: list[_Choice] = Field(min_length=1)


def read_answer(content: str) -> Reasoning:
    """The model's JSON answer as a Reasoning, or ValidationError when it is malformed as a whole.

    Per hazard: the label is normalised (trimmed, lowercase, single spaces); an empty label or a non-finite risk
    drops the hazard; a risk outside [0, 1] is clamped and noted; duplicates keep the highest risk.
    """
    answer = _Answer.model_validate_json(content)
    kept: dict[str, ReasonedHazard] = {}
    clamped: dict[str, None] = {}  # an ordered set
    dropped = 0
    for hazard in answer.hazards:
        label = " ".join(hazard.label.split()).lower()
        if not label or not math.isfinite(hazard.risk):
            dropped += 1
            continue
        risk = min(max(hazard.risk, 0.0), 1.0)
        if risk != hazard.risk:
            clamped[label] = None
        if label not in kept or risk > kept[label].risk:
            kept[label] = ReasonedHazard(label=label, risk=risk, reasoning=hazard.reasoning.strip())
    details: dict[str, object] = {}
    if clamped:
        details["clamped"] = list(clamped)
    if dropped:
        details["dropped"] = dropped
    return Reasoning(hazards=list(kept.values()), summary=answer.summary.strip(), details=details)


def _what_failed(error: ValidationError) -> str:
    if any(item["type"] == "json_invalid" for item in error.errors()):
        return "malformed JSON"
    first = error.errors()[0]
    return f"an answer off the schema ({'.'.join(map(str, first['loc']))}: {first['msg']})"


def _attempts(count: int) -> str:
    return f"{count} attempt" if count == 1 else f"{count} attempts"


def _retry_after(response: httpx.Response) -> float | None:
    """The ``Retry-After`` header in seconds; None when absent or an HTTP date (then our own backoff applies)."""
    try:
        seconds = float(response.headers.get("retry-after", ""))
    except ValueError:
        return None
    return seconds if math.isfinite(seconds) and seconds >= 0.0 else None


class _ModelError(Exception):
    """Why the model gave no usable answer; becomes ``degraded_reason``."""


class OpenAIReasoner:
    """RemoteReasoner on an OpenAI-compatible ``POST {base_url}/chat/completions``.

    The whole call, retries and the repair turn included, stays within ``timeout_s``. 429, 5xx and connection
    errors are retried up to ``max_retries`` times, after ``Retry-After`` when given, else after ``backoff_s``
    doubling each time; a retry that could not finish before the deadline is not started. Other statuses are
    final. The HTTP client is made on first use and belongs to that event loop (the app's).
    """

    def __init__(
        self,
        base_url: str,
        model: str,
        api_key: str | None = None,
        timeout_s: float = 20.0,
        max_side: int = 768,
        max_retries: int = 2,
        backoff_s: float = 0.2,
    ) -> None:
        self.model = model
        self.prompt_version = PROMPT_FILE.stem
        self.url = base_url.rstrip("/") + "/chat/completions"
        self.timeout_s = timeout_s
        self.max_side = max_side
        self.max_retries = max_retries
        self.backoff_s = backoff_s
        self._headers = {"Authorization": f"Bearer {api_key}"} if api_key else {}
        self._client: httpx.AsyncClient | None = None

    async def reason(self, frame: np.ndarray, speed: float, lean: float) -> Reasoning:
        speed = require_finite("speed", speed)
        lean = require_finite("lean", lean)
        deadline = asyncio.get_running_loop().time() + self.timeout_s
        try:
            async with asyncio.timeout_at(deadline):
                return await self._ask(frame, speed, lean, deadline)
        except TimeoutError:
            return self._degraded(f"timed out after {self.timeout_s:g} s")
        except _ModelError as failure:
            return self._degraded(str(failure))

    async def aclose(self) -> None:
        if self._client is not None:
            await self._client.aclose()
            self._client = None

    async def _ask(self, frame: np.ndarray, speed: float, lean: float, deadline: float) -> Reasoning:
        # Resizing and encoding take milliseconds; off the event loop they stall no other request.
        image_url = await asyncio.to_thread(encode_frame, frame, self.max_side)
        body = build_request(self.model, image_url, speed, lean)
        content = await self._complete(body, deadline)
        try:
            return read_answer(content)
        except ValidationError as error:
            log.warning("%s gave %s; asking once more for JSON only", self.model, _what_failed(error))
        content = await self._complete(with_repair_turn(body, content), deadline)
        try:
            answer = read_answer(content)
        except ValidationError as error:
            raise _ModelError(f"{_what_failed(error)} after a repair retry") from None
        return replace(answer, details={**answer.details, "repaired": True})

    async def _complete(self, body: dict[str, Any], deadline: float) -> str:
        """The answer's content, retrying what may pass (429, 5xx, connection errors) while the deadline allows."""
        if self._client is None:
            self._client = httpx.AsyncClient(timeout=None)  # the deadline in reason() bounds every call
        loop = asyncio.get_running_loop()
        attempts = 1 + self.max_retries
        attempt = 0
        while True:
            attempt += 1
            backoff = self.backoff_s * 2 ** (attempt - 1)
            try:
                response = await self._client.post(self.url, json=body, headers=self._headers)
            except httpx.TransportError as error:
                failure, wait = f"connection failed ({type(error).__name__})", backoff
            else:
                if response.is_success:
                    return _content(response)
                failure = f"HTTP {response.status_code}"
                if response.status_code != 429 and response.status_code < 500:
                    log.warning("%s answered %s, not retried: %.200s", self.url, failure, response.text)
                    raise _ModelError(f"{failure}, not retried")
                retry_after = _retry_after(response)
                wait = backoff if retry_after is None else retry_after
            failure = f"{failure} after {_attempts(attempt)}"
            if attempt == attempts:
                raise _ModelError(failure)
            if loop.time() + wait >= deadline:
                raise _ModelError(f"{failure}; a retry in {wait:g} s would pass the {self.timeout_s:g} s deadline")
            log.warning("%s: %s; retrying in %g s", self.url, failure, wait)
            await asyncio.sleep(wait)

    def _degraded(self, reason: str) -> Reasoning:
        log.warning("reasoner %s degraded: %s", self.model, reason)
        summary = f"The VLM reasoner ({self.model}) gave no usable answer: {reason}."
        return Reasoning(hazards=[], summary=summary, degraded=True, degraded_reason=reason)


def _content(response: httpx.Response) -> str:
    """``choices[0].message.content`` of a successful response; a reply without one is the server's fault."""
    try:
        return _Completion.model_validate_json(response.content).choices[0].message.content
    except ValidationError:
        raise _ModelError("a response without choices[0].message.content") from None
