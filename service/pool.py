"""In-process worker pool: one thread per device entry, each owning its models and fed by its own bounded queue.

Threads are enough because torch and OpenCV release the GIL while they compute. They are not free on the CPU,
though: measured on a 2-core machine, a risk map and a plan computed side by side by two threads of one process
each took 30–55 % more CPU than one after the other (in two processes, side by side, nothing more), and a thread
running Python in bursts beside them (as the event loop does) added 15–18 %. Worker processes would save that but
copy each frame, its depth and its map across.

Jobs of a batchable kind that arrive close together are handed to the handler as one batch. Admission is bounded
twice: by each queue's length, and by the time its jobs are expected to take (recent handler time per job of each
kind), so that under overload the excess is refused at once instead of waiting in a queue longer than it is worth.

All pool bookkeeping (which jobs are outstanding, which workers are alive, their backlogs) lives on the event loop
thread; worker threads only report back through ``loop.call_soon_threadsafe``, so none of that state needs a lock.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import queue
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from service.observability import Metrics

BatchHandler = Callable[[list[Any]], list[Any]]
"""Runs on the worker thread: payloads in, results out, same length and order. An Exception result fails that job."""
HandlerFactory = Callable[[str], Mapping[str, BatchHandler]]
"""Called on the worker thread with its device ("cpu", "cuda:0") to load its models; returns handlers by job kind."""

log = logging.getLogger(__name__)

_EWMA_WEIGHT = 0.2  # weight of the newest batch in the per-job handler time that sizes the backlog


# The exception names are part of the API (the HTTP layer maps them), hence the noqa for the Error suffix.
class PoolError(Exception):
    """Base of the errors a caller of ``submit`` can turn into an HTTP status; the message is for humans."""


class Overloaded(PoolError):  # noqa: N818
    """Every alive worker's queue is full (HTTP 429); ``retry_after_s`` estimates when a slot frees up."""

    def __init__(self, message: str, retry_after_s: int) -> None:
        super().__init__(message)
        self.retry_after_s = retry_after_s


class DeadlineExceeded(PoolError):  # noqa: N818
    """The job did not finish within its timeout (HTTP 504)."""


class WorkerUnavailable(PoolError):  # noqa: N818
    """No worker alive, the pool is stopping, or the job's worker died with it in flight (HTTP 503)."""


class BackendError(PoolError):
    """The handler raised for the job's batch (HTTP 503); ``__cause__`` is what it raised."""


class WorkerFatal(Exception):  # noqa: N818
    """Raised by a handler when its worker is broken (e.g. CUDA device lost): the thread dies and is restarted."""


@dataclass(frozen=True)
class PoolSettings:
    queue_size: int = 64
    """Jobs waiting per worker before submit refuses with Overloaded."""
    max_batch: int = 32
    max_wait_s: float = 0.002
    """How long a batch stays open for more jobs of the same kind (jobs already queued join at once)."""
    max_backlog_s: float | None = None
    """Refuse with Overloaded when the expected time of a worker's outstanding jobs (queued and in flight) passes
    this; None: only ``queue_size`` bounds the queue. Jobs of a kind not yet timed count as free."""
    batchable: frozenset[str] = frozenset({"plan"})
    """Kinds that are batched; others run one job per handler call."""
    stop_timeout_s: float = 2.0
    """How long stop() waits for the threads; one stuck in a handler is left behind (it is a daemon)."""


@dataclass(eq=False)
class _Job:
    kind: str
    payload: Any
    deadline: float
    """time.monotonic() after which the worker skips the job."""
    future: asyncio.Future[Any]
    cost_s: float = 0.0
    """Its kind's expected handler time when it was admitted; counted in its worker's backlog until settled."""
    abandoned: bool = False
    """Set on the loop thread when nobody waits for the result any more; read by the worker before running it."""


@dataclass(eq=False)
class _Worker:
    index: int
    device: str
    queue: queue.Queue[_Job | None]
    """Unbounded: only the loop thread puts, and submit enforces the bound, so stop()'s wake-up never blocks."""
    aside: deque[_Job] = field(default_factory=deque)
    """Jobs of another kind met while collecting a batch, served next; owned by the worker's current thread."""
    handlers: Mapping[str, BatchHandler] = field(default_factory=dict)
    alive: bool = False
    restarts: int = 0
    outstanding: set[_Job] = field(default_factory=set)
    """Jobs admitted and not yet settled (queued, set aside or in flight); loop thread only."""
    cost_s: dict[str, float] = field(default_factory=dict)
    """Recent mean handler time per job, by kind; written by the worker thread only."""
    backlog_s: float = 0.0
    """Sum of the outstanding jobs' ``cost_s``; loop thread only."""
    thread: threading.Thread | None = None

    @property
    def name(self) -> str:
        return f"{self.device}/{self.index}"

    @property
    def depth(self) -> int:
        return self.queue.qsize() + len(self.aside)


class WorkerPool:
    def __init__(
        self,
        devices: Sequence[str],
        factory: HandlerFactory,
        settings: PoolSettings = PoolSettings(),
        metrics: Metrics | None = None,
    ) -> None:
        self._workers = [_Worker(index, device, queue.Queue()) for index, device in enumerate(devices)]
        self._factory = factory
        self._settings = settings
        self._metrics = metrics
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stopping = threading.Event()
        self._next_index = 0  # where the round robin between equally loaded workers resumes

    async def start(self) -> None:
        """Start every worker; return once each has loaded its models or failed to (a failed one is not alive)."""
        if self._loop is not None:
            raise RuntimeError("a WorkerPool can be started only once")
        self._loop = asyncio.get_running_loop()
        await asyncio.gather(*(self._spawn(worker) for worker in self._workers))
        log.info("worker pool started: %d of %d workers alive", self._alive_count(), len(self._workers))

    async def stop(self) -> None:
        """Fail every outstanding job with WorkerUnavailable and wait (bounded) for the threads to exit."""
        if self._loop is None or self._stopping.is_set():
            return
        self._stopping.set()
        for worker in self._workers:
            worker.alive = False
            self._fail_outstanding(worker, "the worker pool is stopping")
            worker.queue.put(None)  # wakes a thread blocked on an empty queue
        self._publish_alive()
        threads = [worker.thread for worker in self._workers if worker.thread is not None]
        await asyncio.to_thread(_join_all, threads, self._settings.stop_timeout_s)
        stuck = [thread.name for thread in threads if thread.is_alive()]
        if stuck:
            log.warning("worker threads still busy after stop, left behind: %s", ", ".join(stuck))

    async def submit(self, kind: str, payload: Any, timeout_s: float) -> Any:
        """Run one job on the least loaded worker and return its result; raises a PoolError or ValueError."""
        worker = self._route(kind)
        assert self._loop is not None  # _route refuses an unstarted pool
        job = _Job(
            kind, payload, time.monotonic() + timeout_s, self._loop.create_future(), worker.cost_s.get(kind, 0.0)
        )
        worker.outstanding.add(job)
        worker.backlog_s += job.cost_s
        worker.queue.put_nowait(job)
        self._publish_depth(worker)
        try:
            return await asyncio.wait_for(job.future, timeout_s)
        except TimeoutError:
            raise DeadlineExceeded(f"the {kind} job did not finish within {timeout_s:g}s") from None
        finally:
            job.abandoned = True  # nobody will read a result now, so a worker that has not started it skips it

    @property
    def ready(self) -> bool:
        return self._loop is not None and not self._stopping.is_set() and self._alive_count() > 0

    def status(self) -> dict[str, object]:
        workers = [
            {
                "name": worker.name,
                "device": worker.device,
                "alive": worker.alive,
                "queue_depth": worker.depth,
                "restarts": worker.restarts,
            }
            for worker in self._workers
        ]
        return {"workers": workers, "alive": self._alive_count(), "queue_depth": sum(w.depth for w in self._workers)}

    # --- loop thread ---------------------------------------------------------------------------------------------

    def _route(self, kind: str) -> _Worker:
        if self._loop is None:
            raise WorkerUnavailable("the worker pool is not started")
        if self._stopping.is_set():
            raise WorkerUnavailable("the worker pool is stopping")
        alive = [worker for worker in self._workers if worker.alive]
        if not alive:
            raise WorkerUnavailable("no worker is alive; retry later")
        able = [worker for worker in alive if kind in worker.handlers]
        if not able:
            raise ValueError(f"no worker handles jobs of kind {kind!r}")
        limit = self._settings.max_backlog_s
        open_ = [
            worker
            for worker in able
            if worker.depth < self._settings.queue_size and (limit is None or worker.backlog_s <= limit)
        ]
        if not open_:
            # The lightest backlog is about when a slot frees up; never advise less than a second.
            retry_after_s = max(1, math.ceil(min(worker.backlog_s for worker in able)))
            raise Overloaded(
                f"all {len(able)} workers' queues are full (or hold more work than allowed)", retry_after_s
            )
        # Least outstanding work (a worker busy with a batch counts it); ties rotate so idle workers share load.
        count = len(self._workers)
        chosen = min(open_, key=lambda w: (len(w.outstanding), (w.index - self._next_index) % count))
        self._next_index = (chosen.index + 1) % count
        return chosen

    def _spawn(self, worker: _Worker) -> asyncio.Future[None]:
        """Start a thread for ``worker``; the returned future resolves once it has loaded (or failed to)."""
        assert self._loop is not None
        loaded: asyncio.Future[None] = self._loop.create_future()
        worker.thread = threading.Thread(
            target=self._run, args=(worker, loaded), name=f"pool-{worker.name}", daemon=True
        )
        worker.thread.start()
        return loaded

    def _on_loaded(
        self, worker: _Worker, loaded: asyncio.Future[None], handlers: Mapping[str, BatchHandler] | None
    ) -> None:
        if handlers is None:
            # Its thread has exited, so nothing else touches its queue: whatever waits there cannot be served.
            self._fail_outstanding(worker, f"worker {worker.name} could not load its models")
            _drain(worker)
            self._publish_depth(worker)
        elif not self._stopping.is_set():
            worker.handlers = handlers
            worker.alive = True
        self._publish_alive()
        if not loaded.done():
            loaded.set_result(None)

    def _on_died(self, worker: _Worker, batch: list[_Job]) -> None:
        worker.alive = False
        self._finish(worker, batch, [WorkerUnavailable(f"worker {worker.name} died; retry") for _ in batch])
        if not self._stopping.is_set():
            # The fresh thread serves the same queue, so jobs waiting behind the fatal batch are not lost.
            worker.restarts += 1
            if self._metrics is not None:
                self._metrics.worker_restarts.labels(worker=worker.name).inc()
            log.warning("restarting worker %s (restart %d)", worker.name, worker.restarts)
            self._spawn(worker)
        self._publish_alive()

    def _finish(self, worker: _Worker, jobs: list[_Job], values: list[Any]) -> None:
        """Settle each job once: with its value, or failed when the value is an Exception."""
        for job, value in zip(jobs, values):
            if job not in worker.outstanding:
                continue  # already failed by stop() or a dead worker
            worker.outstanding.remove(job)
            worker.backlog_s = max(0.0, worker.backlog_s - job.cost_s)  # max: float sums drift below zero
            if job.future.done():
                continue  # the caller timed out or was cancelled
            if isinstance(value, Exception):
                job.future.set_exception(value)
            else:
                job.future.set_result(value)

    def _fail_outstanding(self, worker: _Worker, message: str) -> None:
        jobs = list(worker.outstanding)
        for job in jobs:
            job.abandoned = True
        self._finish(worker, jobs, [WorkerUnavailable(message) for _ in jobs])

    def _alive_count(self) -> int:
        return sum(worker.alive for worker in self._workers)

    def _publish_alive(self) -> None:
        if self._metrics is not None:
            self._metrics.workers_alive.set(self._alive_count())

    # --- worker threads ------------------------------------------------------------------------------------------

    def _run(self, worker: _Worker, loaded: asyncio.Future[None]) -> None:
        try:
            handlers = self._factory(worker.device)
        except BaseException:  # anything: start() must hear back from every worker
            log.exception("worker %s failed to load its models", worker.name)
            self._post(self._on_loaded, worker, loaded, None)
            return
        self._post(self._on_loaded, worker, loaded, handlers)
        batch: list[_Job] = []
        try:
            while not self._stopping.is_set():
                batch = self._next_batch(worker)
                self._serve(worker, handlers, batch)
        except BaseException:  # WorkerFatal, or anything else escaping a handler: this thread is done
            log.exception("worker %s died", worker.name)
            self._post(self._on_died, worker, batch)

    def _next_batch(self, worker: _Worker) -> list[_Job]:
        """Block for the next job; if its kind is batchable, gather more of that kind, keeping others aside."""
        first = worker.aside.popleft() if worker.aside else worker.queue.get()
        if first is None:
            return []  # stop() woke us
        batch = [first]
        if first.kind in self._settings.batchable:
            closes = time.monotonic() + self._settings.max_wait_s
            while len(batch) < self._settings.max_batch:
                remaining = closes - time.monotonic()
                try:
                    job = worker.queue.get(timeout=remaining) if remaining > 0 else worker.queue.get_nowait()
                except queue.Empty:
                    break
                if job is None:
                    break
                if job.kind == first.kind:
                    batch.append(job)
                else:
                    worker.aside.append(job)
        self._publish_depth(worker)
        return batch

    def _serve(self, worker: _Worker, handlers: Mapping[str, BatchHandler], batch: list[_Job]) -> None:
        now = time.monotonic()
        live: list[_Job] = []
        expired: list[_Job] = []
        for job in batch:
            (expired if job.abandoned or now >= job.deadline else live).append(job)
        if expired:
            late = [DeadlineExceeded(f"the {job.kind} job expired before it ran") for job in expired]
            self._post(self._finish, worker, expired, late)
        if not live:
            return
        kind = live[0].kind
        started = time.perf_counter()
        try:
            values = list(handlers[kind]([job.payload for job in live]))
            if len(values) != len(live):
                raise ValueError(f"handler returned {len(values)} results for {len(live)} jobs")
        except WorkerFatal:
            raise
        except Exception as exc:
            log.warning("%s handler failed on worker %s", kind, worker.name, exc_info=True)
            values = [_caused_by(BackendError(f"the {kind} backend failed ({type(exc).__name__})"), exc) for _ in live]
        elapsed = time.perf_counter() - started
        per_job_s = elapsed / len(live)
        previous = worker.cost_s.get(kind)
        # Before the results go back: a caller that submits again as soon as it has its answer must find the kind
        # timed, or its next job would count as free against max_backlog_s.
        worker.cost_s[kind] = (
            per_job_s if previous is None else (1 - _EWMA_WEIGHT) * previous + _EWMA_WEIGHT * per_job_s
        )
        self._post(self._finish, worker, live, values)
        if self._metrics is not None:
            self._metrics.batch_size.labels(kind=kind).observe(len(live))
            self._metrics.inference_seconds.labels(backend=f"pool:{kind}").observe(elapsed)

    def _post(self, callback: Callable[..., None], *args: Any) -> None:
        assert self._loop is not None
        # RuntimeError: the loop has closed (a handler outlived stop()), so nobody is waiting for this any more.
        with contextlib.suppress(RuntimeError):
            self._loop.call_soon_threadsafe(callback, *args)

    # --- either thread (prometheus metrics are thread-safe) --------------------------------------------------------

    def _publish_depth(self, worker: _Worker) -> None:
        if self._metrics is not None:
            self._metrics.queue_depth.labels(worker=worker.name).set(worker.depth)


def _caused_by(error: BackendError, cause: Exception) -> BackendError:
    error.__cause__ = cause
    return error


def _drain(worker: _Worker) -> None:
    worker.aside.clear()
    while True:
        try:
            worker.queue.get_nowait()
        except queue.Empty:
            return


def _join_all(threads: list[threading.Thread], timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    for thread in threads:
        thread.join(max(0.0, deadline - time.monotonic()))
