"""The one job loop: submit up to `workers` attempts, poll them, time them out, retry the failed
ones, and stop them all on SIGINT/SIGTERM, telling a driver (a sweep, a study) what happens.

The driver says what to run and hears what became of it; it owns everything the scheduler does
not (MLflow runs, Optuna trials, the display):

    next_work() -> work | None       new work to start now; None: nothing (more) for now
    prepare(work, attempt) -> WorkItem   set up attempt number `attempt` (its job.json); may
                                     raise, which stops the loop (a failing store is not the
                                     job's fault)
    on_start(attempt)                the attempt was submitted; `attempt.detail` holds the
                                     backend's first facts (a local process's pid)
    on_event(attempt, event) -> str | None
                                     one line of its events file, in order; a string returned is a
                                     reason to cancel the attempt (a pruned trial)
    on_finish(end)                   the attempt ended: how, why, its result, whether it retries
    on_tick(active)                  once per round of polls (progress, heartbeats)

New work comes before retries, so a failed attempt runs again after the work queued before it.
State lives in one `Scheduler` per launch, never globally.
"""

from __future__ import annotations

import collections
import contextlib
import enum
import signal
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Protocol

from aegis.jobs.backend import Backend, JobState, WorkItem
from aegis.jobs.events import EventTail
from aegis.jobs.guards import stop_signals


class Ending(enum.Enum):
    """What became of one attempt."""

    SUCCEEDED = "succeeded"
    """Exited cleanly with this attempt's result."""
    FAILED = "failed"
    """Raised, crashed, was killed by the OS, outlived the timeout, or could not be submitted."""
    CANCELLED = "cancelled"
    """Cancelled because the driver asked (`on_event` gave a reason)."""
    STOPPED = "stopped"
    """Stopped with the loop: a signal, or an error of the parent itself."""


@dataclass
class Attempt:
    work: Any
    """The driver's object (a sweep job, a trial)."""
    number: int
    """1 for the first attempt."""
    item: WorkItem
    handle: Any = None
    submitted: float = field(default_factory=time.monotonic)
    running_since: float | None = None
    detail: dict[str, Any] = field(default_factory=dict)
    """The backend's latest facts about the job (a pid, a Slurm job id)."""
    cancel_reason: str = ""
    tail: EventTail = field(init=False)

    def __post_init__(self) -> None:
        self.tail = EventTail(self.item.events_path)


@dataclass(frozen=True)
class End:
    attempt: Attempt
    ending: Ending
    error: str = ""
    """One line: why it did not succeed."""
    result: dict[str, Any] | None = None
    """The worker's result when SUCCEEDED."""
    seconds: float = 0.0
    """Submit to end, as the parent saw it."""
    retry: bool = False
    """Another attempt of the same work follows."""


@dataclass(frozen=True)
class SchedulerOptions:
    workers: int = 1
    retries: int = 0
    """Extra attempts for work whose attempt FAILED."""
    timeout: float = 0.0
    """Seconds an attempt may run (from when the backend says RUNNING); 0: no limit."""
    poll_seconds: float = 0.2
    parent: str = "the launcher"
    """Who runs the loop, for the reason given when it fails ('the launcher failed')."""


class Driver(Protocol):
    def next_work(self) -> Any | None: ...

    def prepare(self, work: Any, attempt: int) -> WorkItem: ...

    def on_start(self, attempt: Attempt) -> None: ...

    def on_event(self, attempt: Attempt, event: dict[str, Any]) -> str | None: ...

    def on_finish(self, end: End) -> None: ...

    def on_tick(self, active: list[Attempt]) -> None: ...


class Scheduler:
    def __init__(self, backend: Backend, driver: Driver, options: SchedulerOptions):
        self.backend, self.driver, self.options = backend, driver, options
        self.active: list[Attempt] = []
        self.waiting: collections.deque[tuple[Any, int]] = collections.deque()
        """Work whose next attempt is due (retries)."""
        self.signal: int | None = None

    def run(self) -> None:
        """Run until the driver has no more work and nothing is active, or a signal arrives.
        However it ends, every active attempt is cancelled and reported STOPPED."""
        ok = False
        with stop_signals(self._on_signal):
            try:
                while self.signal is None:
                    self._fill()
                    if not self.active:
                        break
                    for attempt in list(self.active):
                        self._check(attempt)
                    self.driver.on_tick(self.active)
                    if self.active and self.signal is None:
                        time.sleep(self.options.poll_seconds)
                ok = True
            finally:
                self._stop_all(ok)

    def _on_signal(self, signum: int) -> None:
        self.signal = signum

    # ---- starting -----------------------------------------------------------------------------

    def _fill(self) -> None:
        while len(self.active) < self.options.workers and self.signal is None:
            work = self.driver.next_work()
            number = 1
            if work is None:
                if not self.waiting:
                    return
                work, number = self.waiting.popleft()
            self._start(work, number)

    def _start(self, work: Any, number: int) -> None:
        attempt = Attempt(work, number, self.driver.prepare(work, number))
        try:
            attempt.handle = self.backend.submit(attempt.item)
        except Exception as err:  # e.g. the cluster refused the job
            self._finish(attempt, Ending.FAILED, f"could not start: {type(err).__name__}: {err}")
            return
        self.active.append(attempt)
        attempt.detail = dict(self.backend.poll(attempt.handle).detail)
        self.driver.on_start(attempt)

    # ---- watching -----------------------------------------------------------------------------

    def _check(self, attempt: Attempt) -> None:
        self._relay(attempt)
        if attempt.cancel_reason:
            self._cancel(attempt, Ending.CANCELLED, attempt.cancel_reason)
            return
        status = self.backend.poll(attempt.handle)
        attempt.detail = dict(status.detail)
        now = time.monotonic()
        if status.state is JobState.RUNNING and attempt.running_since is None:
            attempt.running_since = now
        if not status.state.done:
            timeout = self.options.timeout
            since = attempt.running_since
            if timeout and since is not None and now - since > timeout:
                self._cancel(attempt, Ending.FAILED, f"timed out after {timeout:g} s")
            return
        if status.state is JobState.SUCCEEDED:
            self._finish(attempt, Ending.SUCCEEDED, result=status.result)
        elif status.state is JobState.FAILED:
            error = status.failure.error if status.failure else "failed"
            self._finish(attempt, Ending.FAILED, error)
        else:  # cancelled, though not by us
            self._finish(attempt, Ending.STOPPED, "cancelled")

    def _relay(self, attempt: Attempt) -> None:
        for event in attempt.tail.read():
            reason = self.driver.on_event(attempt, event)
            if reason and not attempt.cancel_reason:
                attempt.cancel_reason = reason

    def _cancel(self, attempt: Attempt, ending: Ending, why: str) -> None:
        self.backend.cancel(attempt.handle)
        self._finish(attempt, ending, why)

    def _finish(self, attempt: Attempt, ending: Ending, error: str = "",
                result: dict[str, Any] | None = None) -> None:
        if attempt.handle is not None:
            self._relay(attempt)  # what the worker wrote before it ended
        if attempt in self.active:
            self.active.remove(attempt)
        retry = ending is Ending.FAILED and attempt.number <= self.options.retries
        if retry:
            self.waiting.append((attempt.work, attempt.number + 1))
        self.driver.on_finish(End(attempt, ending, error, result,
                                  time.monotonic() - attempt.submitted, retry))

    # ---- stopping -----------------------------------------------------------------------------

    def _stop_all(self, ok: bool) -> None:
        """Stop every worker first, then report them (if the loop itself failed, the driver's
        store may be what failed: best effort)."""
        why = ("interrupted by signal " + signal.Signals(self.signal).name if self.signal
               else f"{self.options.parent} failed")
        for attempt in self.active:
            with contextlib.suppress(Exception):
                self.backend.cancel(attempt.handle)
        for attempt in list(self.active):
            with contextlib.suppress(*(() if ok else (Exception,))):
                self._finish(attempt, Ending.STOPPED, why)


def quiet_unless(ok: bool):
    """Where the loop failed, errors while closing up are swallowed: the loop's own propagates."""
    return contextlib.suppress(*(() if ok else (Exception,)))


def drive(backend: Backend, driver: Driver, options: SchedulerOptions, display,
          finish: Callable[[bool, int | None], None]) -> int | None:
    """Run `driver`'s work on a Scheduler under `display` (a context manager), then always
    `finish(ok, signal)` (ok: the loop ended without raising). Returns the signal that stopped
    it, if one did."""
    scheduler = Scheduler(backend, driver, options)
    ok = False
    try:
        with display:
            scheduler.run()
        ok = True
    finally:
        with quiet_unless(ok):
            finish(ok, scheduler.signal)
    return scheduler.signal


def exit_code(signal_number: int | None, ok: bool) -> int:
    """A parent's exit status: 128+N when stopped by signal N, else 0 when all went well, else 1."""
    if signal_number is not None:
        return 128 + signal_number
    return 0 if ok else 1
