"""Job slots: where trials are driven, one at a time each. One slot drives in this process; several drive each in a
process of its own, so that trials driven at once share no interpreter lock: threads of one process would
(rendering holds it much of the time), and the cores would then sit idle while they wait for it.

Every slot keeps to one service (slot k to ``bases[k % len(bases)]``), so a trial's risk map ids are always asked
of the replica that made them. Trials are taken from one queue: a slot that is free takes the next.
"""

from __future__ import annotations

import contextlib
import multiprocessing
import queue
import signal
import sys
import time
import traceback
from collections.abc import Iterator, Sequence
from multiprocessing.process import BaseProcess
from typing import Any

import cv2
import httpx

from clients.sim.loop import ClosedLoop, LoopSettings, Method, TrialOutcome
from clients.sim.publish import FeedPublisher
from clients.sim.scenario import Scenario
from service.runtime import tune_allocator

Trial = tuple[Scenario, int, Method]
"""A scenario, the index of one of its trials, and the method it is driven with."""

_POLL_S = 1.0
"""How often a wait for a slot process's message checks that the processes are still alive."""
_STOP_TIMEOUT_S = 30.0
_BAR = 24
"""The progress bar's width in characters."""


class TrialFailedError(RuntimeError):
    """A trial raised in a slot process; the message holds its traceback there."""


class SlotDiedError(RuntimeError):
    """A slot process ended without answering (killed, or crashed in native code)."""


def _closed_loop(stack: contextlib.ExitStack, base: str, settings: LoopSettings, publish: bool) -> ClosedLoop:
    """A slot's loop against ``base``, closed with ``stack``; with ``publish``, posting every step to its feed."""
    feed = settings.credentials.feed_headers()
    publisher = (
        FeedPublisher(stack.enter_context(httpx.Client(base_url=base, timeout=60.0, headers=feed))) if publish else None
    )
    return stack.enter_context(ClosedLoop(base, settings, on_step=publisher))


class Progress:
    """A progress line on stderr, redrawn in place as trials finish (nothing without a label)."""

    def __init__(self, label: str | None, count: int) -> None:
        self.label, self.count = label, count
        self._started, self._width = time.monotonic(), 0

    def advance(self, done: int) -> None:
        if self.label is None:
            return
        line = progress_line(self.label, done, self.count, time.monotonic() - self._started)
        self._width = max(self._width, len(line))  # a shorter line still covers the one before it
        print(f"\r{line:<{self._width}}", end="", file=sys.stderr, flush=True)

    def close(self) -> None:
        if self.label is not None:
            print(file=sys.stderr)


def progress_line(label: str, done: int, count: int, elapsed_s: float) -> str:
    """``label``'s progress after ``done`` of ``count`` trials, with the time the rest would take at the pace so
    far."""
    left_s = elapsed_s / done * (count - done)
    filled = round(_BAR * done / count)
    bar = "[" + "#" * filled + "." * (_BAR - filled) + "]"
    return f"{label}: {bar} trial {done}/{count}, {_clock(elapsed_s)} so far, about {_clock(left_s)} to go"


def _clock(seconds: float) -> str:
    minutes, seconds = divmod(round(seconds), 60)
    return f"{minutes}:{seconds:02d}"


class LocalSlot:
    """The one job slot, in this process."""

    pids: tuple[int, ...] = ()
    """Slot processes other than this one: none."""

    def __init__(self, loop: ClosedLoop) -> None:
        self._loop = loop

    def drive(self, trials: Sequence[Trial], progress_label: str | None = None) -> list[TrialOutcome]:
        """``trials`` one after the other, their outcomes in that order."""
        progress = Progress(progress_label, len(trials))
        outcomes = []
        for trial in trials:
            outcomes.append(self._loop.run(*trial))
            progress.advance(len(outcomes))
        progress.close()
        return outcomes


def _serve_slot(base: str, settings: LoopSettings, publish: bool, tasks: Any, results: Any) -> None:
    """A slot process: drive the trials taken from ``tasks`` until it says stop (None), answering on ``results``."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle: it stops the slots
    tune_allocator()  # as the CLI does: a spawned process does not run it
    # The cores are the services' and the other slots' too: OpenCV's threads (the renderer's remap) only add their
    # hand-offs. A frame and its uploads took 14.1 ms of CPU on one thread against 15.4 ms on two (medians of 8
    # interleaved blocks of 30 frames, on a busy host).
    cv2.setNumThreads(1)
    with contextlib.ExitStack() as stack:
        loop = _closed_loop(stack, base, settings, publish)
        results.put(("ready", None, None))
        for number, trial in iter(tasks.get, None):
            try:
                results.put(("done", number, loop.run(*trial)))
            except Exception:  # the parent raises it; this slot goes on with the next trial
                results.put(("failed", number, traceback.format_exc()))


class SlotProcesses:
    """Job slots in processes of their own, started and ready once built; ``close`` stops them."""

    def __init__(self, bases: Sequence[str], jobs: int, settings: LoopSettings, publish: bool) -> None:
        # Spawned, not forked: a fork would copy this process's threads' locks (torch's and OpenCV's pools) held.
        context = multiprocessing.get_context("spawn")
        self._tasks, self._results = context.Queue(), context.Queue()
        self._processes: list[BaseProcess] = []
        try:
            for slot in range(jobs):
                process = context.Process(
                    target=_serve_slot,
                    args=(bases[slot % len(bases)], settings, publish, self._tasks, self._results),
                    name=f"sim-slot-{slot}",
                    daemon=True,  # a parent that exits, even by an exception, takes its slots with it
                )
                process.start()
                self._processes.append(process)
            for _ in range(jobs):
                self._receive()
        except BaseException:
            self.close(at_once=True)
            raise

    @property
    def pids(self) -> tuple[int, ...]:
        return tuple(process.pid for process in self._processes if process.pid is not None)

    def drive(self, trials: Sequence[Trial], progress_label: str | None = None) -> list[TrialOutcome]:
        """``trials`` from one queue, as many at once as there are slots; their outcomes in the order given."""
        for number, trial in enumerate(trials):
            self._tasks.put((number, trial))
        progress = Progress(progress_label, len(trials))
        outcomes: dict[int, TrialOutcome] = {}
        failure: str | None = None
        while len(outcomes) < len(trials) and failure is None:
            kind, number, payload = self._receive()
            if kind == "failed":
                failure = f"trial {number + 1} of {len(trials)} ({_describe(trials[number])}) failed:\n{payload}"
            else:
                outcomes[number] = payload
                progress.advance(len(outcomes))
        progress.close()
        if failure is not None:
            raise TrialFailedError(failure)
        return [outcomes[number] for number in range(len(trials))]

    def _receive(self) -> tuple[str, Any, Any]:
        while True:
            try:
                return self._results.get(timeout=_POLL_S)
            except queue.Empty:
                dead = next((process for process in self._processes if not process.is_alive()), None)
                if dead is not None:
                    raise SlotDiedError(f"job slot process {dead.name} ended with exit code {dead.exitcode}") from None

    def close(self, at_once: bool = False) -> None:
        """Stop the slots: trials not yet taken are dropped, and each slot stops once its trial is done (one that
        does not stop in time is killed); ``at_once`` kills them without waiting (the run has failed)."""
        with contextlib.suppress(queue.Empty):
            while True:
                self._tasks.get_nowait()
        for process in self._processes:
            if at_once:
                process.kill()
            elif process.is_alive():
                self._tasks.put(None)
        for process in self._processes:
            process.join(_STOP_TIMEOUT_S)
            if process.is_alive():
                process.kill()
                process.join()
        self._tasks.close()
        self._results.close()


def _describe(trial: Trial) -> str:
    scenario, index, method = trial
    return f"{scenario.name} trial {index} with {method}"


@contextlib.contextmanager
def job_slots(
    bases: Sequence[str], jobs: int = 1, settings: LoopSettings = LoopSettings(), publish: bool = False
) -> Iterator[LocalSlot | SlotProcesses]:
    """``jobs`` job slots against the services at ``bases``: in this process for one, else a process each."""
    if jobs < 1:
        raise ValueError(f"jobs must be >= 1, got {jobs}")
    if jobs == 1:
        with contextlib.ExitStack() as stack:
            yield LocalSlot(_closed_loop(stack, bases[0], settings, publish))
        return
    slots = SlotProcesses(bases, jobs, settings, publish)
    try:
        yield slots
    except BaseException:
        slots.close(at_once=True)
        raise
    slots.close()
