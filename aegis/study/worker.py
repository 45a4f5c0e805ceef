"""A study worker process: `python -m aegis.study.worker WORKER_DIR/job.json`.

Started by the same machinery as sweep jobs (a `WorkItem` whose module is this one). It limits
threads before torch is imported, dies with its runner, and pulls trials from the shared storage
until the study holds the asked number of COMPLETE or PRUNED trials.

Exactly that number, not more: a worker takes the slot lock (a file lock beside the trial
directories), counts the finished and running trials, and only asks for a new trial when they
fall short; it lets go of the lock once the trial exists (RUNNING, so the others count it).
A worker whose trials keep failing stops after `MAX_CONSECUTIVE_FAILURES`.
"""

from __future__ import annotations

import json
import os
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

from aegis.logs import log_to_stderr

MAX_CONSECUTIVE_FAILURES = 3
WAIT_SECONDS = 1.0
HEARTBEAT_STALE = "its worker's heartbeat stopped (died, on any host): failed by a live worker"


@dataclass(frozen=True)
class WorkerSpec:
    """What the runner tells a worker (its job.json)."""

    study_file: str
    study_name: str
    storage: str
    trials: int
    index: int
    tracking_uri: str
    experiment_id: str
    parent_run_id: str
    out: str
    token: str
    threads: int = 1
    device: str = "auto"
    overrides: tuple[str, ...] = ()
    """The study's command-line overrides, applied to the file as the runner did."""
    secrets: str = ""
    """Where `storage` or `tracking_uri` holds a password, both are redacted here and this file
    (mode 600, removed when the runner ends) holds them in full (storage.write_secrets)."""

    def urls(self) -> tuple[str, str]:
        """The full (storage, tracking URI)."""
        if not self.secrets:
            return self.storage, self.tracking_uri
        from aegis.study.storage import read_secrets

        full = read_secrets(self.secrets)
        return full["storage"], full["tracking_uri"]

    def write(self, path: Path) -> None:
        from aegis.atomic import atomic_write

        atomic_write(path, lambda tmp: tmp.write_text(json.dumps(asdict(self), indent=2)))

    @classmethod
    def read(cls, path: Path) -> WorkerSpec:
        return cls(**json.loads(Path(path).read_text()))


class SlotLock:
    """An flock on a file beside the trial directories (shared by every worker of the study)."""

    def __init__(self, path: Path):
        self.path = path
        self._file = None

    def acquire(self) -> None:
        import fcntl

        if self._file is None:
            self._file = open(self.path, "a+")
            fcntl.flock(self._file, fcntl.LOCK_EX)

    def release(self, *_args) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None


def counts(study) -> tuple[int, int, int]:
    """(COMPLETE + PRUNED, RUNNING, FAIL) trials of `study`."""
    from optuna.trial import TrialState

    states = [t.state for t in study.get_trials(deepcopy=False)]
    done = sum(s in (TrialState.COMPLETE, TrialState.PRUNED) for s in states)
    return done, states.count(TrialState.RUNNING), states.count(TrialState.FAIL)


def fail_heartbeat_stale(study, storage, objective) -> list[int]:
    """Optuna's reaping of heartbeat-stale trials (FAIL, and a retry: storage.retry_stale_trial),
    and what Optuna cannot do: end each one's MLflow run FAILED, which would stay RUNNING."""
    import optuna

    from aegis.study.objective import RUN_ATTR, end_orphaned_run
    from aegis.tracking import runs as R

    callback = storage.get_heartbeat_stale_trial_callback()  # open_storage's: it records them
    optuna.storages.fail_stale_trials(study)
    reaped, callback.reaped[:] = list(callback.reaped), []
    for _, attrs in reaped:
        if attrs.get(RUN_ATTR):
            end_orphaned_run(objective.client, attrs[RUN_ATTR], "FAIL", R.FAILED, HEARTBEAT_STALE)
    return [number for number, _ in reaped]


def run_worker(spec: WorkerSpec) -> dict:
    """Pull trials until the study is full; returns what this worker did."""
    import optuna
    from optuna.trial import TrialState

    from aegis.study.objective import TrialContext, TrialObjective
    from aegis.study.storage import has_heartbeat, open_storage, redact
    from aegis.study.studyfile import load_study

    study_def = load_study(spec.study_file, spec.overrides)
    storage_url, tracking_uri = spec.urls()
    storage = open_storage(storage_url)
    study = optuna.load_study(study_name=spec.study_name, storage=storage,
                              sampler=study_def.sampler.make(spec.index),
                              pruner=study_def.pruner.make())
    out = Path(spec.out)
    slot = SlotLock(out / ".trials.lock")
    context = TrialContext(tracking_uri, spec.experiment_id, spec.parent_run_id, out,
                           redact(storage_url), spec.device)
    objective = TrialObjective(study_def, context, before_trial=slot.release)
    done_here: dict[str, int] = {}
    failures = 0
    while True:
        slot.acquire()
        try:
            if has_heartbeat(storage):
                for number in fail_heartbeat_stale(study, storage, objective):
                    print(f"trial {number}: FAIL ({HEARTBEAT_STALE})", flush=True)
            done, running, _ = counts(study)
            if done >= spec.trials:
                break
            if done + running >= spec.trials:
                slot.release()
                time.sleep(WAIT_SECONDS)  # a running trial may yet fail and free its slot
                continue
            before = {t.number for t in study.get_trials(deepcopy=False)}
            study.optimize(objective, n_trials=1, catch=(Exception,), gc_after_trial=False)
        finally:
            slot.release()
        mine = [t for t in study.get_trials(deepcopy=False) if t.number not in before
                and (t.user_attrs.get("aegis_worker") or {}).get("pid") == os.getpid()]
        for t in mine:
            done_here[t.state.name] = done_here.get(t.state.name, 0) + 1
            print(f"trial {t.number}: {t.state.name}"
                  f"{'' if t.values is None else ' values ' + str(t.values)}"
                  f"  params {t.params}", flush=True)
            failures = failures + 1 if t.state == TrialState.FAIL else 0
        if failures >= MAX_CONSECUTIVE_FAILURES:
            raise RuntimeError(f"{failures} trials in a row failed in this worker; stopping "
                               f"(see the trials' aegis.error tags)")
    return {"token": spec.token, "trials": done_here}


def run_spec(spec_path: Path) -> dict:
    from aegis.jobs.worker import limit_threads

    spec = WorkerSpec.read(spec_path)
    limit_threads(spec.threads)
    result = run_worker(spec)
    from aegis.atomic import atomic_write

    atomic_write(Path(spec_path).parent / "result.json",
                 lambda tmp: tmp.write_text(json.dumps(result, indent=2)))
    return result


def run_redirected(spec_path: str) -> dict:
    """Entry point for submitit (Slurm): output goes to the worker's job.log."""
    from aegis.jobs.worker import redirect_output

    redirect_output(Path(spec_path).parent / "job.log")
    log_to_stderr()
    return run_spec(Path(spec_path))


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 1:
        print("usage: python -m aegis.study.worker WORKER_DIR/job.json", file=sys.stderr)
        return 2
    from aegis.jobs.worker import start_worker_process
    start_worker_process()
    log_to_stderr()
    print(f"aegis study worker pid {os.getpid()}: {argv[0]}", flush=True)
    result = run_spec(Path(argv[0]))
    print(f"aegis study worker: done, {result['trials']}", flush=True)
    return 0


if __name__ == "__main__":
    from aegis.jobs.worker import run_as_main

    run_as_main(main)
