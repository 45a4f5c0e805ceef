"""The one job loop (aegis.jobs.scheduler) with tiny real jobs on the local backend: at most N at
a time, events relayed in order, retries after the queued work, timeouts, a driver's cancel,
a signal and a parent's own failure stopping every worker. Sweeps and studies both run on it
(tests/test_launcher.py, tests/test_study.py end to end)."""

from __future__ import annotations

import json
import os
import signal
import time
from pathlib import Path

import pytest

from aegis.jobs.backend import WorkItem
from aegis.jobs.local import LocalBackend
from aegis.jobs.scheduler import Ending, Scheduler, SchedulerOptions, exit_code
from sweep_helpers import alive

WORKER = '''
import json, os, sys, time
from pathlib import Path

spec = json.loads(Path(sys.argv[1]).read_text())
job_dir = Path(sys.argv[1]).parent
events = open(job_dir / "events.jsonl", "a")
for i in range(3):
    events.write(json.dumps({"kind": "tick", "i": i, "pid": os.getpid()}) + "\\n")
    events.flush()
action = spec["action"]
if action == "fail" or (action == "fail-once" and not (job_dir / "failed").exists()):
    (job_dir / "failed").touch()
    raise SystemExit("ValueError: bad thing")
if action == "hang":
    time.sleep(300)
time.sleep(spec.get("seconds", 0))
(job_dir / "result.json").write_text(json.dumps({"token": spec["token"], "value": spec["key"]}))
'''


@pytest.fixture
def worker(tmp_path, monkeypatch):
    root = tmp_path / "modules"
    root.mkdir()
    (root / "scheduler_worker.py").write_text(WORKER)
    monkeypatch.setenv("PYTHONPATH", str(root))
    return "scheduler_worker"


class Recorder:
    """A driver that runs `works` (name -> action), records every callback, and can be told to
    cancel on an event or to fail."""

    def __init__(self, tmp_path: Path, module: str, works: dict[str, str], seconds: float = 0.0,
                 cancel_on=None, fail_on_tick: int = 0, on_tick=None):
        self.tmp_path, self.module, self.seconds = tmp_path, module, seconds
        self.queue = list(works.items())
        self.cancel_on, self.fail_on_tick, self.tick_hook = cancel_on, fail_on_tick, on_tick
        self.calls: list[tuple] = []
        self.ends = []
        self.events: dict[str, list[int]] = {}
        self.most_active = 0
        self.ticks = 0

    def next_work(self):
        return self.queue.pop(0) if self.queue else None

    def prepare(self, work, attempt):
        key, action = work
        job_dir = self.tmp_path / "jobs" / key
        job_dir.mkdir(parents=True, exist_ok=True)
        token = f"{key}-{attempt}"
        for stale in ("result.json", "events.jsonl"):
            (job_dir / stale).unlink(missing_ok=True)
        (job_dir / "job.json").write_text(json.dumps({"action": action, "token": token,
                                                      "key": key, "seconds": self.seconds}))
        self.calls.append(("prepare", key, attempt))
        return WorkItem(key, job_dir, token, module=self.module)

    def on_start(self, attempt):
        self.calls.append(("start", attempt.work[0], attempt.number, "pid" in attempt.detail))

    def on_event(self, attempt, event):
        self.events.setdefault(attempt.item.token, []).append(event["i"])
        if self.cancel_on and self.cancel_on(attempt, event):
            return "the driver said so"
        return None

    def on_finish(self, end):
        self.ends.append(end)
        self.calls.append(("finish", end.attempt.work[0], end.attempt.number, end.ending, end.retry))

    def on_tick(self, active):
        self.ticks += 1
        self.most_active = max(self.most_active, len(active))
        if self.tick_hook:
            self.tick_hook(active)
        if self.fail_on_tick and self.ticks == self.fail_on_tick:
            raise RuntimeError("lost the store")


def _options(**kw):
    return SchedulerOptions(**{"poll_seconds": 0.05, **kw})


def test_at_most_workers_at_a_time_every_result_and_every_event_in_order(tmp_path, worker):
    driver = Recorder(tmp_path, worker, {f"j{i}": "succeed" for i in range(4)}, seconds=1.0)
    scheduler = Scheduler(LocalBackend(grace_seconds=1), driver, _options(workers=2))
    scheduler.run()
    assert driver.most_active == 2 and scheduler.signal is None
    assert sorted((e.attempt.work[0], e.ending, e.result["value"]) for e in driver.ends) == [
        (f"j{i}", Ending.SUCCEEDED, f"j{i}") for i in range(4)]
    assert all(e.error == "" and not e.retry and e.seconds >= 1.0 for e in driver.ends)
    assert driver.events == {f"j{i}-1": [0, 1, 2] for i in range(4)}  # the last ones too
    starts = [c for c in driver.calls if c[0] == "start"]
    assert all(has_pid for *_, has_pid in starts)  # the backend's first facts, at once


def test_a_failed_attempt_is_retried_after_the_queued_work(tmp_path, worker):
    driver = Recorder(tmp_path, worker, {"a": "fail-once", "b": "succeed", "c": "fail"})
    Scheduler(LocalBackend(grace_seconds=1), driver, _options(workers=1, retries=1)).run()
    prepared = [c[1:] for c in driver.calls if c[0] == "prepare"]
    assert prepared == [("a", 1), ("b", 1), ("c", 1), ("a", 2), ("c", 2)]
    ends = {(e.attempt.work[0], e.attempt.number): (e.ending, e.retry) for e in driver.ends}
    assert ends == {("a", 1): (Ending.FAILED, True), ("b", 1): (Ending.SUCCEEDED, False),
                    ("c", 1): (Ending.FAILED, True), ("a", 2): (Ending.SUCCEEDED, False),
                    ("c", 2): (Ending.FAILED, False)}
    failed = next(e for e in driver.ends if e.attempt.work[0] == "c")
    assert failed.error.startswith("exited with code 1") and "bad thing" in failed.error


def test_an_attempt_past_the_timeout_fails_and_its_process_ends(tmp_path, worker):
    driver = Recorder(tmp_path, worker, {"h": "hang"})
    start = time.monotonic()
    Scheduler(LocalBackend(grace_seconds=1), driver, _options(timeout=1.0)).run()
    (end,) = driver.ends
    assert (end.ending, end.error, end.retry) == (Ending.FAILED, "timed out after 1 s", False)
    assert time.monotonic() - start < 30
    pid = _pid_of(driver, "h-1")
    assert not alive(pid)


def test_a_reason_from_on_event_cancels_the_attempt_without_a_retry(tmp_path, worker):
    driver = Recorder(tmp_path, worker, {"p": "hang", "q": "succeed"},
                      cancel_on=lambda attempt, event: attempt.work[0] == "p" and event["i"] == 1)
    Scheduler(LocalBackend(grace_seconds=1), driver, _options(workers=2, retries=2)).run()
    ends = {e.attempt.work[0]: e for e in driver.ends}
    assert (ends["p"].ending, ends["p"].error, ends["p"].retry) == (
        Ending.CANCELLED, "the driver said so", False)
    assert ends["q"].ending is Ending.SUCCEEDED
    assert [c for c in driver.calls if c[0] == "prepare" and c[1] == "p"] == [("prepare", "p", 1)]
    assert not alive(_pid_of(driver, "p-1"))


def test_a_signal_stops_every_worker_and_reports_them_stopped(tmp_path, worker):
    def signal_once_both_run(active):
        if len(active) == 2 and all(a.tail.path.exists() for a in active):
            os.kill(os.getpid(), signal.SIGTERM)  # the handler only sets the flag

    before = signal.getsignal(signal.SIGTERM)
    driver = Recorder(tmp_path, worker, {"x": "hang", "y": "hang", "z": "hang"},
                      on_tick=signal_once_both_run)
    scheduler = Scheduler(LocalBackend(grace_seconds=1), driver, _options(workers=2))
    scheduler.run()
    assert scheduler.signal == signal.SIGTERM
    assert sorted((e.attempt.work[0], e.ending, e.error) for e in driver.ends) == [
        ("x", Ending.STOPPED, "interrupted by signal SIGTERM"),
        ("y", Ending.STOPPED, "interrupted by signal SIGTERM")]
    assert driver.queue == [("z", "hang")]  # never started
    assert not alive(_pid_of(driver, "x-1")) and not alive(_pid_of(driver, "y-1"))
    assert signal.getsignal(signal.SIGTERM) == before  # the old handler is back
    assert exit_code(scheduler.signal, True) == 128 + signal.SIGTERM


def test_the_parents_own_failure_stops_the_workers_then_is_raised(tmp_path, worker):
    driver = Recorder(tmp_path, worker, {"x": "hang"}, fail_on_tick=3)
    scheduler = Scheduler(LocalBackend(grace_seconds=1), driver, _options(parent="the runner"))
    with pytest.raises(RuntimeError, match="lost the store"):
        scheduler.run()
    (end,) = driver.ends
    assert (end.ending, end.error) == (Ending.STOPPED, "the runner failed")
    assert not alive(end.attempt.detail["pid"])


def test_a_job_the_backend_refuses_fails_as_could_not_start_and_retries(tmp_path, worker):
    class Refuses(LocalBackend):
        def submit(self, item):
            raise OSError("the cluster said no")

    driver = Recorder(tmp_path, worker, {"r": "succeed"})
    Scheduler(Refuses(), driver, _options(retries=1)).run()
    assert [(e.ending, e.error, e.retry) for e in driver.ends] == [
        (Ending.FAILED, "could not start: OSError: the cluster said no", True),
        (Ending.FAILED, "could not start: OSError: the cluster said no", False)]
    assert not [c for c in driver.calls if c[0] == "start"]


def test_exit_codes():
    assert (exit_code(None, True), exit_code(None, False), exit_code(2, True)) == (0, 1, 130)


def _pid_of(driver: Recorder, token: str) -> int:
    job_dir = driver.tmp_path / "jobs" / token.rsplit("-", 1)[0]
    first = json.loads((job_dir / "events.jsonl").read_text().splitlines()[0])
    return first["pid"]
