"""The reasoning a risk map uses, without ever making the map wait for the reasoner (issue 27).

A VLM takes seconds; a risk map is made every 50 ms. So /riskmap waits for the reasoner at most
``ARAS_REASON_WAIT_MS`` from the moment the scene's call started: the maps that come while it is still pending
after that do not wait at all. On a miss it starts one background call (single flight in this process and, through the
store's lock, across replicas) and maps meanwhile with the freshest answer it has: this scene's, else the stream's
latest (``stream_id``), else the known vocabulary without a contextual term. A kind the answer used does not name
keeps the risk that the stream's latest answer naming it gave (service/serving/stream_reasoning.py). Answers are
kept per scene in any ride state, with the state they were given in and when: the risk is carried to the current
state and fades with age (service/core/context.py). A degraded answer is not kept; the scene is not asked again for
``ARAS_REASON_RETRY_S``, so a reasoner that is down is not called once a frame.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections.abc import Callable

import numpy as np

from service.backends.base import ReasonedHazard
from service.cache.keys import perceptual_hash
from service.core.context import Fading, in_state
from service.serving.context import Deadline, ReasonContext, Services, Source
from service.serving.reason import Recalled, any_state_key, call_reasoner
from service.serving.stream_reasoning import StreamReasoning

logger = logging.getLogger(__name__)

MAX_BACKGROUND = 32
"""Background calls in flight in one replica; past it a miss starts none (and says so): a burst of new scenes
must not queue unbounded work behind a slow model."""


STREAM_KEY = "reason-stream-kinds:"
"""The store's key prefix of a stream's StreamReasoning."""


class AsyncReasoning:
    """The background reasoner calls of one replica, and how their answers are found again."""

    def __init__(
        self,
        wait_s: float,
        retry_s: float,
        fading: Fading,
        clock: Callable[[], float] = time.time,
    ) -> None:
        self.wait_s = wait_s
        self.retry_s = retry_s
        self.fading = fading
        self.clock = clock
        self._tasks: dict[str, tuple[asyncio.Task[Recalled | None], float]] = {}
        """key → the call in flight, and when it started (time.monotonic)"""

    async def context(
        self,
        services: Services,
        image: bytes,
        frame: np.ndarray,
        speed: float,
        lean: float,
        scene_id: str | None,
        stream_id: str | None,
    ) -> ReasonContext:
        key = await any_state_key(services, scene_id, None if scene_id is not None else perceptual_hash(frame))
        context = await self._find(services, key, frame, speed, lean, stream_id)
        if context.age_ms is not None:
            services.metrics.reason_age_seconds.labels(source=context.source).observe(context.age_ms / 1e3)
        return context

    async def _find(
        self, services: Services, key: str, frame: np.ndarray, speed: float, lean: float, stream_id: str | None
    ) -> ReasonContext:
        stream = await self._stream(services, stream_id)
        kept = await services.store.get(key)
        if kept is not None:
            recalled = Recalled.decode(kept)
            carried = [] if stream is None else stream.carried(recalled)
            return self._recalled("reasoner", recalled, carried, speed, lean, key, cached=True, pending=False)
        failed = await services.store.get("reason-failed:" + key) is not None
        call = None if failed else self._start(services, key, frame, speed, lean, stream_id)
        task = None
        started = time.perf_counter()
        answer = None
        if call is not None:
            task, call_started = call
            # The wait is the call's, not each map's: a map of a scene whose call has been pending longer than
            # wait_s already knows the answer is not coming soon.
            left_s = self.wait_s - (time.monotonic() - call_started)
            # Shielded: the wait ending (or this request being cancelled) must not cancel the call.
            done, _ = await asyncio.wait([asyncio.shield(task)], timeout=max(left_s, 0.0))
            answer = task.result() if done and not task.cancelled() else None
        services.metrics.reason_wait_seconds.observe(time.perf_counter() - started)
        if answer is not None:
            carried = [] if stream is None else stream.carried(answer)
            return self._recalled("reasoner", answer, carried, speed, lean, key, cached=False, pending=False)
        pending = task is not None and not task.done()
        degraded = failed or (task is not None and task.done())
        if stream is not None:
            latest, earlier = stream.latest, list(stream.earlier)
            return self._recalled("stream", latest, earlier, speed, lean, key, True, pending, degraded)
        return ReasonContext("vocabulary", [], 0.0, None, pending, degraded, False, key)

    async def _stream(self, services: Services, stream_id: str | None) -> StreamReasoning | None:
        kept = None if stream_id is None else await services.store.get(STREAM_KEY + stream_id)
        return None if kept is None else StreamReasoning.decode(kept)

    def _recalled(
        self,
        source: Source,
        recalled: Recalled,
        carried: list[Recalled],
        speed: float,
        lean: float,
        key: str,
        cached: bool,
        pending: bool,
        degraded: bool = False,
    ) -> ReasonContext:
        """The context of ``recalled`` and of the older answers' kinds it does not name (``carried``), in the state
        (speed, lean). The map weighs the contextual term by ``recalled``'s age; an older answer's risks are scaled
        by how much less its own age lets it count, so each kind fades with the answer that named it."""
        now = self.clock()
        age_s = now - recalled.answered_at
        weight = self.fading.weight(age_s)
        hazards = _in_state(recalled, speed, lean, 1.0, "")
        for earlier in carried:
            earlier_age_s = now - earlier.answered_at
            share = min(self.fading.weight(earlier_age_s) / weight, 1.0) if weight > 0 else 1.0
            why = f" (named by this stream's answer of {max(earlier_age_s, 0.0):.1f} s ago; counts {share:.2f})"
            hazards += _in_state(earlier, speed, lean, share, why)
        return ReasonContext(source, hazards, weight, max(age_s, 0.0) * 1e3, pending, degraded, cached, key)

    def _start(
        self, services: Services, key: str, frame: np.ndarray, speed: float, lean: float, stream_id: str | None
    ) -> tuple[asyncio.Task[Recalled | None], float] | None:
        """The background call for ``key`` and when it started: the one in flight, a new one, or None when too
        many are."""
        call = self._tasks.get(key)
        if call is not None:
            return call
        if len(self._tasks) >= MAX_BACKGROUND:
            services.metrics.reason_background.labels(outcome="refused").inc()
            return None
        services.metrics.reason_background.labels(outcome="started").inc()
        task = asyncio.create_task(self._background(services, key, frame, speed, lean, stream_id))
        self._tasks[key] = (task, time.monotonic())
        task.add_done_callback(lambda _: self._tasks.pop(key, None))
        return self._tasks[key]

    async def _background(
        self, services: Services, key: str, frame: np.ndarray, speed: float, lean: float, stream_id: str | None
    ) -> Recalled | None:
        """Ask the reasoner (once across replicas), keep a good answer for the scene and the stream; None when it
        failed or degraded, after which the scene is left alone for retry_s."""
        metrics = services.metrics.reason_background
        deadline = Deadline(services.settings.request_timeout_s)

        async def ask() -> bytes:
            reasoning = await call_reasoner(services, frame, speed, lean, deadline)
            return Recalled(reasoning, self.clock(), speed, lean).encode()

        try:
            value, _ = await services.scenes.get_or_compute(
                key, ask, store_if=lambda data: not Recalled.decode(data).reasoning.degraded
            )
            recalled = Recalled.decode(value)
            if recalled.reasoning.degraded:
                metrics.labels(outcome="degraded").inc()
                await services.store.set("reason-failed:" + key, b"1", self.retry_s)
                return None
            if stream_id is not None:
                stream = await self._stream(services, stream_id)
                kept = StreamReasoning(recalled) if stream is None else stream.after(recalled, self.fading.max_age_s)
                await services.store.set(STREAM_KEY + stream_id, kept.encode(), self.fading.max_age_s)
        except Exception:  # the request that started the call is gone: nobody else would log it
            logger.exception("background reasoner call failed for %s", key)
            metrics.labels(outcome="failed").inc()
            with contextlib.suppress(Exception):  # the store may be what failed
                await services.store.set("reason-failed:" + key, b"1", self.retry_s)
            return None
        metrics.labels(outcome="answered").inc()
        return recalled

    async def close(self) -> None:
        """Cancel the calls still in flight (the service is stopping)."""
        tasks = [task for task, _ in self._tasks.values()]
        for task in tasks:
            task.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)


def _in_state(recalled: Recalled, speed: float, lean: float, share: float, why: str) -> list[ReasonedHazard]:
    """``recalled``'s hazards with their risk carried to the state (speed, lean) and scaled by ``share``."""
    asked = (recalled.speed, recalled.lean)
    return [
        ReasonedHazard(h.label, share * in_state(h.label, h.risk, asked, (speed, lean)), h.reasoning + why)
        for h in recalled.reasoning.hazards
    ]
