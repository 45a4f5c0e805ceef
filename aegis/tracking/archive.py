"""Finished runs out of an MLflow store into a folder, and back into another store.

A machine and its store may not outlive a session, while a reproduction takes many: each
session's FINISHED job runs (with their configs' KILLED or FAILED earlier attempts, and their
sweeps' parent runs) are exported into a folder that is
committed, and imported into the next session's store, where the launcher sees the jobs as done
(`runs.finished_jobs`) and tables, curves and reports read them like any other run.

One folder per run, `DIR/<experiment>/<run id>/`: `run.json` (name, status, times, params, tags,
dataset inputs), `metrics.csv` (every metric's full history) and `artifacts/` (each artifact up to
`max_artifact_bytes`; checkpoints stay behind, and run.json names what was left out). run.json is
written last, so a folder without it is an export that did not finish. Imported runs keep their
times, their provenance tags and their parent (mapped to the parent's imported copy), and carry
`aegis.archived_from` = the run id they came from, so importing twice adds nothing; nor does
importing a FINISHED job whose config already has a FINISHED run there, nor exporting an imported
copy back into the folder that holds its original.

A sweep's parent run is exported with its jobs while its launcher may still run (a session ends
mid-sweep). Such a record is exported again by each later export until it has ended, and it is
imported as KILLED (tag `aegis.archived_while_running`): the store it lands in has no launcher
for it, so it is what a later launcher marks the runs of a gone one, never a RUNNING orphan.
"""

from __future__ import annotations

import csv
import json
import os
import shutil
import tempfile
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from aegis.errors import DataError
from aegis.tracking import names as N
from aegis.tracking.runs import finished_jobs, search
from aegis.tracking.store import ensure_experiment, require_experiment
from aegis.tracking.tracker import with_lock_retries

FORMAT = 1
RUN_FILE, METRICS_FILE, ARTIFACTS = "run.json", "metrics.csv", "artifacts"
ARCHIVED_FROM = "aegis.archived_from"
ARCHIVED_WHILE_RUNNING = "aegis.archived_while_running"
MAX_ARTIFACT_BYTES = 1 << 20
"""Artifacts above 1 MiB (checkpoints) are left out: the tables, curves and reports read none."""
_PARAMS_PER_BATCH, _TAGS_PER_BATCH, _METRICS_PER_BATCH = 100, 100, 1000


@dataclass
class Outcome:
    """What an export or import did, run by run (folder or run id, and why where skipped)."""

    done: list[str] = field(default_factory=list)
    skipped: list[tuple[str, str]] = field(default_factory=list)


# ---- export -------------------------------------------------------------------------------------

def _configs_to_keep(runs) -> set[str]:
    """The digests of the configs with a FINISHED job run, and of those such a config trained on
    from (its runs' CONTINUED_FROM, `<digest>@<step>`, followed back): the start of a trained-on
    job's curve lies in its source's runs (`aegis.curves.source_curve`), FINISHED or not."""
    keep = {r.data.tags.get(N.DIGEST) for r in runs if r.info.status == N.RunStatus.FINISHED} - {None}
    sources: dict[str, set[str]] = {}
    for r in runs:
        found = N.source_of(r.data.tags.get(N.CONTINUED_FROM))
        if found and r.data.tags.get(N.DIGEST):
            sources.setdefault(r.data.tags[N.DIGEST], set()).add(found[0])
    frontier = set(keep)
    while frontier:
        frontier = set().union(*(sources.get(d, set()) for d in frontier)) - keep
        keep |= frontier
    return keep


def export_runs(client, experiments: Sequence[str], folder: Path, uri: str,
                max_artifact_bytes: int = MAX_ARTIFACT_BYTES,
                on_run: Callable[[str], None] = lambda name: None) -> Outcome:
    """Export every FINISHED job run of `experiments`, the KILLED and FAILED earlier attempts
    of its config (a resumed job's run logs only the steps after its checkpoint, so its curve's
    start is in those: `aegis.curves.stitch`) and of the configs it trained on from
    (`_configs_to_keep`), and the parent runs of their sweeps. A run
    already in `folder` is left as it is (an ended run does not change), unless it was exported
    while RUNNING: then it is exported again, in its present state."""
    outcome = Outcome()
    for name in dict.fromkeys(experiments):
        experiment = require_experiment(client, name, uri)
        runs = search(client, experiment.experiment_id, N.tag_is(N.KIND, N.Kind.JOB))
        done = _configs_to_keep(runs)
        jobs = [r for r in runs if r.info.status == N.RunStatus.FINISHED
                or (r.info.status in (N.RunStatus.KILLED, N.RunStatus.FAILED)
                    and r.data.tags.get(N.DIGEST) in done)]
        parent_ids = {r.data.tags[N.PARENT] for r in jobs if N.PARENT in r.data.tags}
        parents = [r for r in search(client, experiment.experiment_id, N.tag_is(N.KIND, N.Kind.SWEEP))
                   if r.info.run_id in parent_ids]
        for run in [*parents, *jobs]:
            target = folder / name / run.info.run_id
            if (target / RUN_FILE).is_file() and not _exported_running(target):
                outcome.skipped.append((str(target), "already exported"))
                continue
            origin = run.data.tags.get(ARCHIVED_FROM)
            if origin and (folder / name / origin / RUN_FILE).is_file():
                # imported from this folder: exporting the copy would add it twice
                outcome.skipped.append((str(folder / name / origin), "imported from here"))
                continue
            _export_run(client, run, name, target, max_artifact_bytes)
            outcome.done.append(str(target))
            on_run(run.info.run_name)
    return outcome


def _export_run(client, run, experiment: str, target: Path, max_artifact_bytes: int) -> None:
    target.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{target.name}.", dir=target.parent))
    try:
        with open(staging / METRICS_FILE, "w", newline="") as f:
            w = csv.writer(f, lineterminator="\n")
            w.writerow(["key", "step", "timestamp", "value"])
            for key in sorted(run.data.metrics):
                for m in client.get_metric_history(run.info.run_id, key):
                    w.writerow([key, m.step, m.timestamp, repr(float(m.value))])
        left_out = _download_artifacts(client, run.info.run_id, staging / ARTIFACTS, max_artifact_bytes)
        record = {"format": FORMAT, "experiment": experiment, "run_id": run.info.run_id,
                  "run_name": run.info.run_name, "status": run.info.status,
                  "start_time": run.info.start_time, "end_time": run.info.end_time,
                  "params": dict(run.data.params), "tags": dict(run.data.tags),
                  "inputs": [_input_record(d) for d in (run.inputs.dataset_inputs if run.inputs else [])],
                  "left_out": left_out}
        (staging / RUN_FILE).write_text(json.dumps(record, indent=1, sort_keys=True) + "\n")
        if target.exists():  # an export that stopped before its run.json, or one of a live run
            # Moved aside, not deleted, until the new one is in place: a stop between the two
            # leaves it in a dot folder, which the next export clears once it has the run again.
            old = Path(tempfile.mkdtemp(prefix=f".{target.name}.old.", dir=target.parent))
            os.replace(target, old / target.name)
            os.replace(staging, target)
        else:
            os.replace(staging, target)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    _clear_stopped_exports(target)


def _clear_stopped_exports(target: Path) -> None:
    """Delete the dot folders that exports of this run left beside `target` (the copy one moved
    aside, or the staging folder of one killed outright): the run is now in place, so they hold
    nothing the folder needs. Two exports into one folder at once are not supported."""
    for leftover in target.parent.glob(f".{target.name}.*"):
        if leftover.is_dir():
            shutil.rmtree(leftover, ignore_errors=True)


def _exported_running(target: Path) -> bool:
    """Whether the record in `target` is of a run that was RUNNING when it was exported."""
    try:
        return json.loads((target / RUN_FILE).read_text()).get("status") == N.RunStatus.RUNNING
    except (OSError, ValueError, AttributeError):
        return False


def _download_artifacts(client, run_id: str, into: Path, max_bytes: int, path: str = "") -> list[str]:
    """Download the run's artifacts up to max_bytes each; the paths of those left out."""
    left_out = []
    for info in client.list_artifacts(run_id, path or None):
        if info.is_dir:
            left_out += _download_artifacts(client, run_id, into, max_bytes, info.path)
        elif info.file_size is not None and info.file_size > max_bytes:
            left_out.append(info.path)
        else:
            (into / info.path).parent.mkdir(parents=True, exist_ok=True)
            client.download_artifacts(run_id, info.path, str((into / info.path).parent))
    return left_out


def _input_record(dataset_input) -> dict:
    d = dataset_input.dataset
    return {"name": d.name, "digest": d.digest, "source_type": d.source_type, "source": d.source,
            "profile": d.profile, "tags": {t.key: t.value for t in dataset_input.tags}}


# ---- import -------------------------------------------------------------------------------------

@dataclass(frozen=True)
class ArchivedRun:
    folder: Path
    record: dict

    @property
    def kind(self) -> str:
        return self.record["tags"].get(N.KIND, "")


def read_archive(folder: Path) -> list[ArchivedRun]:
    """Every exported run under `folder`, sweeps' parent runs first; a run folder without its
    run.json, or with one that cannot be read, is a DataError naming it."""
    if not folder.is_dir():
        raise DataError(f"no archive folder {folder}")
    runs = []
    for run_dir in sorted(p for p in folder.glob("*/*") if p.is_dir() and not p.name.startswith(".")):
        path = run_dir / RUN_FILE
        if not path.is_file():
            raise DataError(f"{run_dir}: no {RUN_FILE} (an export that did not finish: export it again)")
        try:
            record = json.loads(path.read_text())
            missing = [k for k in ("experiment", "run_id", "status", "params", "tags") if k not in record]
        except (OSError, ValueError) as err:
            raise DataError(f"{path}: not a run record ({err})") from None
        if missing or record.get("format") != FORMAT:
            raise DataError(f"{path}: not a run record of format {FORMAT} "
                            f"({'lacks ' + ', '.join(missing) if missing else 'format ' + repr(record.get('format'))})")
        if not (run_dir / METRICS_FILE).is_file():
            raise DataError(f"{run_dir}: no {METRICS_FILE}")
        runs.append(ArchivedRun(run_dir, record))
    if not runs:
        raise DataError(f"{folder} holds no exported run (<experiment>/<run id>/{RUN_FILE})")
    return sorted(runs, key=lambda r: (r.kind != N.Kind.SWEEP, str(r.folder)))


def import_runs(client, folder: Path, on_run: Callable[[str], None] = lambda name: None) -> Outcome:
    """Import every run of the archive `folder` that the store does not hold yet
    (`import_archived`)."""
    return import_archived(client, read_archive(folder), on_run)


def import_archived(client, archive: Sequence[ArchivedRun],
                    on_run: Callable[[str], None] = lambda name: None) -> Outcome:
    """Import the runs of `archive` (`read_archive`, parents first) that the store does not
    hold yet (by aegis.archived_from, and for FINISHED jobs by config digest). A run whose
    import fails is deleted again, so the store never keeps half of one."""
    outcome = Outcome()
    new_ids: dict[str, str] = {}
    for archived in archive:
        record = archived.record
        experiment_id = ensure_experiment(client, record["experiment"])
        source_id = record["run_id"]
        present = search(client, experiment_id, N.tag_is(ARCHIVED_FROM, source_id))
        for half in [r for r in present if r.info.status == N.RunStatus.RUNNING]:
            client.delete_run(half.info.run_id)  # an import killed before its end: redo it
        present = [r for r in present if r.info.status != N.RunStatus.RUNNING]
        if present:
            new_ids[source_id] = present[0].info.run_id
            outcome.skipped.append((str(archived.folder), "imported before"))
            continue
        digest = record["tags"].get(N.DIGEST)
        if (archived.kind == N.Kind.JOB and record["status"] == N.RunStatus.FINISHED and digest
                and digest in finished_jobs(client, experiment_id)):
            outcome.skipped.append((str(archived.folder), f"a FINISHED run of config {digest} is there"))
            continue
        new_ids[source_id] = _import_run(client, experiment_id, archived, new_ids)
        outcome.done.append(str(archived.folder))
        on_run(record.get("run_name") or source_id)
    return outcome


def _import_run(client, experiment_id: str, archived: ArchivedRun, new_ids: dict[str, str]) -> str:
    from mlflow.entities import Metric, Param, RunTag

    record = archived.record
    tags = {k: v for k, v in record["tags"].items() if k != N.PARENT}
    parent = record["tags"].get(N.PARENT)
    if parent in new_ids:
        tags[N.PARENT] = new_ids[parent]
    tags[ARCHIVED_FROM] = record["run_id"]
    status, end_time = record["status"], record.get("end_time")
    metrics = _read_metrics(archived.folder / METRICS_FILE, Metric)
    if status == N.RunStatus.RUNNING:  # module docstring: its launcher is not in this store
        status, tags[ARCHIVED_WHILE_RUNNING] = N.RunStatus.KILLED, "true"
        end_time = max((m.timestamp for m in metrics), default=record.get("start_time"))
    run = with_lock_retries(lambda: client.create_run(experiment_id, start_time=record.get("start_time"),
                                                      run_name=record.get("run_name")))
    run_id = run.info.run_id
    try:
        params = [Param(k, str(v)) for k, v in record["params"].items()]
        tag_items = [RunTag(k, str(v)) for k, v in tags.items()]
        for batch in _batches(params, _PARAMS_PER_BATCH):
            with_lock_retries(lambda b=batch: client.log_batch(run_id, params=b))
        for batch in _batches(tag_items, _TAGS_PER_BATCH):
            with_lock_retries(lambda b=batch: client.log_batch(run_id, tags=b))
        for batch in _batches(metrics, _METRICS_PER_BATCH):
            with_lock_retries(lambda b=batch: client.log_batch(run_id, metrics=b))
        if record.get("inputs"):
            with_lock_retries(lambda: client.log_inputs(run_id, datasets=[_input_entity(d) for d in record["inputs"]]))
        artifacts = archived.folder / ARTIFACTS
        if artifacts.is_dir():
            with_lock_retries(lambda: client.log_artifacts(run_id, str(artifacts)))
        with_lock_retries(lambda: client.set_terminated(run_id, status, end_time))
    except BaseException as err:
        client.delete_run(run_id)
        if isinstance(err, (KeyboardInterrupt, SystemExit)):
            raise
        raise DataError(f"{archived.folder}: import failed, nothing kept: {err}") from err
    return run_id


def _read_metrics(path: Path, metric_type) -> list:
    try:
        with open(path, newline="") as f:
            return [metric_type(row["key"], float(row["value"]), int(row["timestamp"]), int(row["step"]))
                    for row in csv.DictReader(f)]
    except (KeyError, ValueError) as err:
        raise DataError(f"{path}: not a metrics history ({err})") from None


def _input_entity(d: dict):
    from mlflow.entities import Dataset, DatasetInput, InputTag

    return DatasetInput(Dataset(name=d["name"], digest=d["digest"], source_type=d["source_type"],
                                source=d["source"], profile=d.get("profile")),
                        tags=[InputTag(k, v) for k, v in d.get("tags", {}).items()])


def _batches(items: Sequence, size: int) -> Iterable[Sequence]:
    for i in range(0, len(items), size):
        yield items[i:i + size]
