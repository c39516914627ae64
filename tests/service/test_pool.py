"""WorkerPool on real threads: routing, dynamic batching, failure isolation, restarts and shutdown.

Handlers are held at a threading.Event gate so that queues fill deterministically; every wait is bounded.
"""

from __future__ import annotations

import asyncio
import contextlib
import threading
from collections.abc import AsyncIterator, Coroutine, Mapping, Sequence
from functools import partial
from typing import Any

import pytest

from service.observability import Metrics, new_metrics
from service.pool import (
    BackendError,
    BatchHandler,
    DeadlineExceeded,
    Overloaded,
    PoolSettings,
    WorkerFatal,
    WorkerPool,
    WorkerUnavailable,
)

WAIT_S = 5.0  # the bound on every wait: a broken pool fails a test instead of hanging it


class Backend:
    """A handler factory: ints are doubled, negative ints come back as ValueError results, "raise" makes the
    handler raise, "fatal" makes it raise WorkerFatal. Every call is recorded; closing ``gate`` holds calls."""

    def __init__(self, broken: Sequence[str] = ()) -> None:
        self.broken = set(broken)
        self.calls: list[tuple[str, str, list[Any]]] = []
        """(thread name, kind, payloads) per handler call."""
        self.loads: list[str] = []
        self.gate = threading.Event()
        self.gate.set()
        self.loading = threading.Event()
        """Cleared: the factory waits (to hold a restarting worker mid-load)."""
        self.loading.set()
        self._changed = threading.Condition()

    def factory(self, device: str) -> Mapping[str, BatchHandler]:
        assert self.loading.wait(WAIT_S), "test never let the worker load"
        self.loads.append(device)
        if device in self.broken:
            raise RuntimeError(f"no such device: {device}")
        return {"plan": partial(self._handle, "plan"), "detect": partial(self._handle, "detect")}

    def _handle(self, kind: str, payloads: list[Any]) -> list[Any]:
        with self._changed:
            self.calls.append((threading.current_thread().name, kind, list(payloads)))
            self._changed.notify_all()
        assert self.gate.wait(WAIT_S), "test never opened the gate"
        if "fatal" in payloads:
            raise WorkerFatal("device lost")
        if "raise" in payloads:
            raise RuntimeError("backend bug")
        return [ValueError(f"bad payload {p}") if p < 0 else 2 * p for p in payloads]

    def wait_calls(self, count: int) -> None:
        with self._changed:
            assert self._changed.wait_for(lambda: len(self.calls) >= count, WAIT_S), f"{self.calls} < {count} calls"

    def batches(self) -> list[tuple[str, list[Any]]]:
        return [(kind, payloads) for _, kind, payloads in self.calls]


def run(test: Coroutine[Any, Any, None]) -> None:
    asyncio.run(asyncio.wait_for(test, 4 * WAIT_S))


@contextlib.asynccontextmanager
async def started(
    backend: Backend, devices: Sequence[str] = ("cpu", "cpu"), metrics: Metrics | None = None, **settings: Any
) -> AsyncIterator[WorkerPool]:
    pool = WorkerPool(devices, backend.factory, PoolSettings(**settings), metrics)
    await pool.start()
    try:
        yield pool
    finally:
        backend.gate.set()
        backend.loading.set()
        await pool.stop()


async def admit(*submits: Coroutine[Any, Any, Any]) -> list[asyncio.Task[Any]]:
    """Start the submits as tasks and give the loop one turn, in which each routes and queues its job."""
    tasks = [asyncio.ensure_future(submit) for submit in submits]
    await asyncio.sleep(0)
    return tasks


async def held(backend: Backend, pool: WorkerPool, *payloads: Any) -> list[asyncio.Task[Any]]:
    """Submit plan jobs while the gate is closed and return once each worker has one stuck in its handler."""
    backend.gate.clear()
    tasks = await admit(*(pool.submit("plan", payload, WAIT_S) for payload in payloads))
    await asyncio.to_thread(backend.wait_calls, len(payloads))
    return tasks


def sample(metrics: Metrics, name: str, **labels: str) -> float | None:
    return metrics.registry.get_sample_value(name, labels)


def test_results_come_back_in_order_for_single_and_concurrent_jobs() -> None:
    async def main() -> None:
        async with started(Backend()) as pool:
            assert pool.ready
            assert await pool.submit("plan", 21, WAIT_S) == 42
            kinds = ["plan", "detect"]
            results = await asyncio.gather(*(pool.submit(kinds[i % 2], i, WAIT_S) for i in range(50)))
            assert results == [2 * i for i in range(50)]

    run(main())


def test_concurrent_jobs_are_spread_over_both_workers() -> None:
    backend = Backend()

    async def main() -> None:
        async with started(backend) as pool:
            # wait_calls(2) can only succeed if each worker holds one job: a worker stuck at the gate takes no more.
            tasks = await held(backend, pool, 1, 2)
            backend.gate.set()
            assert await asyncio.gather(*tasks) == [2, 4]
        assert {thread for thread, _, _ in backend.calls} == {"pool-cpu/0", "pool-cpu/1"}

    run(main())


def test_queued_plan_jobs_are_batched_up_to_max_batch() -> None:
    backend = Backend()
    metrics = new_metrics()

    async def main() -> None:
        async with started(backend, ["cpu"], metrics, max_batch=8) as pool:
            tasks = await held(backend, pool, 0)
            tasks += await admit(*(pool.submit("plan", i, WAIT_S) for i in range(1, 32)))
            assert pool.status()["queue_depth"] == 31
            assert sample(metrics, "aras_queue_depth", worker="cpu/0") == 31
            backend.gate.set()
            assert await asyncio.gather(*tasks) == [2 * i for i in range(32)]
            assert sample(metrics, "aras_queue_depth", worker="cpu/0") == 0

    run(main())
    assert [len(payloads) for _, payloads in backend.batches()] == [1, 8, 8, 8, 7]
    assert [p for _, payloads in backend.batches() for p in payloads] == list(range(32))
    assert sample(metrics, "aras_batch_size_count", kind="plan") == 5
    assert sample(metrics, "aras_batch_size_sum", kind="plan") == 32
    assert sample(metrics, "aras_inference_seconds_count", backend="pool:plan") == 5


def test_a_batch_closes_as_soon_as_it_is_full() -> None:
    backend = Backend()

    async def main() -> None:
        # A window far past the jobs' deadlines: had the batch sat it out, they would fail with DeadlineExceeded.
        async with started(backend, ["cpu"], max_batch=2, max_wait_s=3600.0) as pool:
            first = await admit(pool.submit("plan", 1, WAIT_S))
            assert await asyncio.gather(*first, pool.submit("plan", 2, WAIT_S)) == [2, 4]

    run(main())
    assert backend.batches() == [("plan", [1, 2])]


def test_other_kinds_run_one_job_per_call_and_wait_aside_in_order() -> None:
    backend = Backend()

    async def main() -> None:
        async with started(backend, ["cpu"]) as pool:
            tasks = await held(backend, pool, 0)
            kinds = ["plan", "detect", "detect", "plan"]
            tasks += await admit(*(pool.submit(kind, i, WAIT_S) for i, kind in enumerate(kinds, start=1)))
            backend.gate.set()
            assert await asyncio.gather(*tasks) == [0, 2, 4, 6, 8]

    run(main())
    assert backend.batches() == [("plan", [0]), ("plan", [1, 4]), ("detect", [2]), ("detect", [3])]


def test_an_exception_result_fails_only_its_job() -> None:
    backend = Backend()

    async def main() -> None:
        async with started(backend, ["cpu"]) as pool:
            tasks = await held(backend, pool, 0)
            tasks += await admit(*(pool.submit("plan", p, WAIT_S) for p in (2, -3, 4)))
            backend.gate.set()
            results = await asyncio.gather(*tasks, return_exceptions=True)
            assert results[:2] == [0, 4] and results[3] == 8
            assert isinstance(results[2], ValueError) and str(results[2]) == "bad payload -3"

    run(main())
    assert backend.batches()[1] == ("plan", [2, -3, 4])  # one batch, one failure


def test_a_raising_handler_fails_its_batch_with_backend_error_and_the_worker_goes_on() -> None:
    backend = Backend()

    async def main() -> None:
        async with started(backend, ["cpu"]) as pool:
            tasks = await held(backend, pool, 0)
            tasks += await admit(*(pool.submit("plan", p, WAIT_S) for p in (1, "raise", 2)))
            backend.gate.set()
            assert await tasks[0] == 0
            for task in tasks[1:]:
                with pytest.raises(BackendError, match="plan backend failed") as info:
                    await task
                assert isinstance(info.value.__cause__, RuntimeError)
            assert await pool.submit("plan", 5, WAIT_S) == 10
            assert pool.status()["workers"] == [
                {"name": "cpu/0", "device": "cpu", "alive": True, "queue_depth": 0, "restarts": 0}
            ]

    run(main())


def test_full_queues_refuse_with_overloaded_and_admitted_jobs_complete() -> None:
    backend = Backend()
    metrics = new_metrics()

    async def main() -> None:
        async with started(backend, metrics=metrics, queue_size=2) as pool:
            tasks = await held(backend, pool, 0, 1)
            tasks += await admit(*(pool.submit("plan", i, WAIT_S) for i in range(2, 6)))
            assert [w["queue_depth"] for w in pool.status()["workers"]] == [2, 2]
            with pytest.raises(Overloaded) as info:
                await pool.submit("plan", 6, WAIT_S)
            assert isinstance(info.value.retry_after_s, int) and info.value.retry_after_s >= 1
            assert sample(metrics, "aras_queue_depth", worker="cpu/0") == 2
            assert sample(metrics, "aras_queue_depth", worker="cpu/1") == 2
            backend.gate.set()
            assert await asyncio.gather(*tasks) == [2 * i for i in range(6)]

    run(main())


def test_a_job_past_its_deadline_fails_promptly_and_is_never_run() -> None:
    backend = Backend()

    async def main() -> None:
        async with started(backend, ["cpu"]) as pool:
            tasks = await held(backend, pool, 0)
            # The worker is held until the gate opens below, so the job could only fail by its own deadline.
            with pytest.raises(DeadlineExceeded, match=r"within 0\.05s"):
                await pool.submit("plan", 1, 0.05)
            (cancelled,) = await admit(pool.submit("plan", 2, WAIT_S))
            cancelled.cancel()
            with pytest.raises(asyncio.CancelledError):
                await cancelled
            backend.gate.set()
            assert await tasks[0] == 0
            assert await pool.submit("plan", 3, WAIT_S) == 6  # queued behind 1 and 2, so they were skipped

    run(main())
    assert [p for _, payloads in backend.batches() for p in payloads] == [0, 3]


def test_a_fatal_handler_error_restarts_the_worker_and_keeps_its_queue() -> None:
    backend = Backend()
    metrics = new_metrics()

    async def main() -> None:
        async with started(backend, ["cpu"], metrics) as pool:
            (fatal,) = await held(backend, pool, "fatal")
            (behind,) = await admit(pool.submit("plan", 7, WAIT_S))
            backend.loading.clear()  # hold the restarted worker while it loads
            backend.gate.set()
            with pytest.raises(WorkerUnavailable, match="worker cpu/0 died; retry"):
                await fatal
            assert not pool.ready and pool.status()["alive"] == 0
            assert sample(metrics, "aras_workers_alive") == 0
            with pytest.raises(WorkerUnavailable):
                await pool.submit("plan", 8, WAIT_S)

            backend.loading.set()
            assert await behind == 14  # the fresh thread served the queue the dead one left
            assert pool.ready and pool.status()["alive"] == 1
            assert pool.status()["workers"][0]["restarts"] == 1
            assert sample(metrics, "aras_worker_restarts_total", worker="cpu/0") == 1
            assert sample(metrics, "aras_workers_alive") == 1
            assert await pool.submit("plan", 9, WAIT_S) == 18

    run(main())
    assert backend.loads == ["cpu", "cpu"]


def test_a_worker_whose_models_fail_to_load_is_not_alive() -> None:
    async def main() -> None:
        async with started(Backend(broken=["gpu"]), ["cpu", "gpu"]) as pool:
            assert pool.ready
            assert [w["alive"] for w in pool.status()["workers"]] == [True, False]
            assert await asyncio.gather(*(pool.submit("plan", i, WAIT_S) for i in range(4))) == [0, 2, 4, 6]

        async with started(Backend(broken=["gpu"]), ["gpu", "gpu"]) as pool:
            assert not pool.ready and pool.status()["alive"] == 0
            with pytest.raises(WorkerUnavailable, match="no worker is alive"):
                await pool.submit("plan", 1, WAIT_S)

    run(main())


def test_unknown_kinds_and_unstarted_pools_are_refused_at_submit() -> None:
    backend = Backend()

    async def main() -> None:
        pool = WorkerPool(["cpu"], backend.factory)
        assert not pool.ready
        with pytest.raises(WorkerUnavailable, match="not started"):
            await pool.submit("plan", 1, WAIT_S)
        async with started(backend, ["cpu"]) as pool:
            with pytest.raises(ValueError, match="'segment'"):
                await pool.submit("segment", 1, WAIT_S)
            assert pool.status()["queue_depth"] == 0

    run(main())
    assert backend.calls == []


def test_stop_returns_despite_a_stuck_handler_and_fails_pending_jobs() -> None:
    backend = Backend()
    metrics = new_metrics()

    async def main() -> None:
        async with started(backend, ["cpu"], metrics, stop_timeout_s=0.2) as pool:
            tasks = await held(backend, pool, 0)
            tasks += await admit(pool.submit("plan", 1, WAIT_S))
            await asyncio.wait_for(pool.stop(), WAIT_S)  # the handler stays stuck: only stop's own timeout ends it
            for task in tasks:
                with pytest.raises(WorkerUnavailable, match="stopping"):
                    await task
            assert not pool.ready and sample(metrics, "aras_workers_alive") == 0
            with pytest.raises(WorkerUnavailable, match="stopping"):
                await pool.submit("plan", 2, WAIT_S)

    run(main())
    assert backend.batches() == [("plan", [0])]
