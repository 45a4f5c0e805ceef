"""Which jobs a launch skips as FINISHED although their run learned from other data than the
task's file holds now.

A job is skipped by its config digest, which names the task but not the file's bytes: a built-in
dataset rebuilt by a newer recipe, or a user's DSRL file replaced, leaves the old run standing
for the new data. Such a skip is kept (a fresh machine may rebuild the built-in data with other
floating-point rounding, and rerunning every imported run for it would be wrong) but said out
loud, so that a table never mixes data silently. Only files already on disk are read: checking
never builds a dataset.

The same holds for `precision = "auto"`: one digest on every machine, fp32 on an AVX2 CPU and
bf16 where bf16 is native. A run imported from another machine may have trained in the other
one, and that is said too (`precision_changes`).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

from aegis.sweep.sweepfile import Job


def current_file(cfg) -> Path | None:
    """The dataset file a job of `cfg` would learn from today, if it is on disk (None for a toy
    task, or where the file would first have to be built)."""
    from aegis.data.lookup import find_dataset
    from aegis.oracle.toy import is_toy

    if is_toy(cfg.task):
        return None
    if cfg.dataset:
        path = Path(cfg.dataset).expanduser()
        return path if path.is_file() else None
    return find_dataset(cfg.task)


def data_changes(jobs: Iterable[Job], finished: Mapping[str, Any]) -> dict[str, str]:
    """job key -> why its FINISHED run's data differs from today's file, for each job of `jobs`
    that `finished` (config digest -> run, `aegis.tracking.runs.finished_job_runs`) skips."""
    from aegis.run import file_digest
    from aegis.tracking.runs import logged_digest

    digests: dict[Path, str] = {}
    changes = {}
    for job in jobs:
        run = finished.get(job.digest)
        path = current_file(job.config) if run is not None else None
        if path is None:
            continue
        then = logged_digest(run)
        if path not in digests:
            digests[path] = file_digest(path)
        if then and then != digests[path]:
            changes[job.key] = (f"its FINISHED run {run.info.run_id} learned from data with "
                                f"digest {then}; {path} now has digest {digests[path]} (rebuilt "
                                f"or replaced)")
    return changes


def precision_changes(jobs: Iterable[Job], finished: Mapping[str, Any], device: str = "auto",
                      flags: frozenset[str] | None = None) -> dict[str, str]:
    """job key -> how its FINISHED run's precision differs from what `precision = "auto"` takes
    on `device` here, for each job asking for auto that `finished` skips."""
    import torch

    from aegis.learner.hardware import resolve_precision
    from aegis.run import resolve_device
    from aegis.tracking.names import precision_taken

    here = None
    changes = {}
    for job in jobs:
        run = finished.get(job.digest)
        then = precision_taken(run.data.metrics) if run is not None else None
        if then is None or job.config.precision != "auto":
            continue
        if here is None:
            here, why = resolve_precision("auto", torch.device(resolve_device(device)), flags)
        if then != here:
            changes[job.key] = f"its FINISHED run {run.info.run_id} trained in {then}; here {why}"
    return changes
