"""How a worker reports to its parent: a JSON-lines file of tracker calls in the job directory.

Workers never open the experiment store themselves. The parent (a sweep's launcher, a study's
runner) tails each running job's events file and replays it into that job's MLflow run
(`aegis.tracking.relay`), so the store has one writer (no SQLite lock contention, no schema
race) and a worker does not pay MLflow's import (~4 s here).

Kinds: `params`, `metrics`, `artifact`, `dataset` (tracker calls, `replay` makes them again),
`worker` (who runs the job: host, pid, start time; written first) and whatever a worker adds
for its parent alone (a trial's `report`); `replay` ignores kinds it does not know.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path
from typing import Any


class EventWriter:
    """An `aegis.learner.hooks.Tracker` that appends each call to a JSON-lines file, flushed per line."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self._file = open(self.path, "a", encoding="utf-8")

    def log_params(self, params: dict[str, object]) -> None:
        self._write({"kind": "params", "params": {k: _jsonable(v) for k, v in params.items()}})

    def log_metrics(self, metrics: dict[str, float], step: int) -> None:
        self._write({"kind": "metrics", "step": int(step), "time": int(time.time() * 1000),
                     "metrics": {k: float(v) for k, v in metrics.items()}})

    def log_artifact(self, path: str, artifact_path: str | None = None) -> None:
        self._write({"kind": "artifact", "path": str(Path(path).resolve()),
                     "artifact_path": artifact_path})

    def log_dataset(self, dataset: dict[str, Any]) -> None:
        """The data the job learned from (`aegis.run.dataset_input`), for its run's inputs."""
        self._write({"kind": "dataset", "dataset": {k: _jsonable(v) for k, v in dataset.items()}})

    def log_source(self, digest: str, step: int) -> None:
        self._write({"kind": "source", "digest": str(digest), "step": int(step)})

    def write_event(self, kind: str, **fields: Any) -> None:
        """An event of another kind, for the parent (`fields` must be JSON values)."""
        self._write({"kind": kind, **fields})

    def close(self) -> None:
        self._file.close()

    def __enter__(self) -> EventWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _write(self, event: dict[str, Any]) -> None:
        # json writes NaN as the token NaN and reads it back: CRR with no feasible episode survives.
        self._file.write(json.dumps(event, allow_nan=True) + "\n")
        self._file.flush()


def announce(path: str | Path) -> None:
    """Write this process's identity to the events file (the parent learns who runs the job,
    and on Slurm on which node)."""
    from aegis.jobs.liveness import ProcessIdentity

    with EventWriter(path) as events:
        events.write_event("worker", **ProcessIdentity.current().as_record())


class EventTail:
    """Reads the complete lines appended to an events file since the last read."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self._offset = 0
        self._partial = b""
        self.bad_lines = 0

    def read(self) -> list[dict[str, Any]]:
        try:
            with open(self.path, "rb") as f:
                f.seek(self._offset)
                data = f.read()
        except FileNotFoundError:
            return []
        self._offset += len(data)
        lines = (self._partial + data).split(b"\n")
        self._partial = lines.pop()  # a line still being written
        events = []
        for line in lines:
            if not line.strip():
                continue
            try:
                events.append(json.loads(line))
            except json.JSONDecodeError:
                self.bad_lines += 1
        return events


def replay(event: dict[str, Any], tracker) -> tuple[str, str | None] | None:
    """Make `tracker` the call that `event` records. An artifact is returned as (path,
    artifact_path) instead, for the caller to send when the job ends, when its files are final."""
    kind = event.get("kind")
    if kind == "metrics":
        tracker.log_metrics(event["metrics"], event["step"], event.get("time"))
    elif kind == "params":
        tracker.log_params(event["params"])
    elif kind == "dataset":
        tracker.log_dataset(event["dataset"])
    elif kind == "source":
        tracker.log_source(event["digest"], event["step"])
    elif kind == "artifact":
        return event["path"], event.get("artifact_path")
    return None


def _jsonable(value: object) -> object:
    if isinstance(value, float) and not math.isfinite(value):
        return value
    if isinstance(value, (str, int, float, bool)) or value is None:
        return value
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    return str(value)
