"""An `aegis.learner.hooks.Tracker` writing to one MLflow run.

Metrics are buffered and sent with `MlflowClient.log_batch` every `flush_every` calls or
`flush_seconds` seconds, whichever comes first, and on `flush`/`close`; one round trip per
batch instead of one per value keeps the cost to training small (benchmarks/sweep.py measures it).
NaN values (CRR when no episode is feasible) are stored as NaN.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

# MLflow's limits per log_batch call.
MAX_METRICS_PER_BATCH = 1000
MAX_PARAMS_PER_BATCH = 100
LOCK_RETRIES = 5


class MlflowTracker:
    def __init__(self, client, run_id: str, flush_every: int = 50, flush_seconds: float = 10.0,
                 clock: Callable[[], float] = time.monotonic):
        self.client, self.run_id = client, run_id
        self.flush_every, self.flush_seconds, self.clock = flush_every, flush_seconds, clock
        self._buffer: list[Any] = []
        self._calls = 0
        self._last_flush = clock()
        self._params: dict[str, str] = {}
        self.batches = 0
        """log_batch calls made for metrics (for tests and benchmarks)."""

    def log_params(self, params: dict[str, object]) -> None:
        """Params as strings (lists as their str(), as the conventions say); a param already
        logged with the same value is not sent again."""
        from mlflow.entities import Param

        new = {k: param_value(v) for k, v in params.items()}
        new = {k: v for k, v in new.items() if self._params.get(k) != v}
        items = [Param(k, v) for k, v in new.items()]
        for i in range(0, len(items), MAX_PARAMS_PER_BATCH):
            self._call(lambda chunk=items[i:i + MAX_PARAMS_PER_BATCH]:
                       self.client.log_batch(self.run_id, params=chunk))
        self._params.update(new)

    def log_metrics(self, metrics: dict[str, float], step: int,
                    timestamp_ms: int | None = None) -> None:
        from mlflow.entities import Metric

        stamp = int(time.time() * 1000) if timestamp_ms is None else int(timestamp_ms)
        self._buffer.extend(Metric(k, float(v), stamp, int(step)) for k, v in metrics.items())
        self._calls += 1
        self.flush_if_due()

    def flush_if_due(self) -> None:
        """Flush if `flush_every` calls or `flush_seconds` have passed since the last flush (a
        caller that goes quiet can call this so buffered values do not wait for the next log)."""
        if self._buffer and (self._calls >= self.flush_every
                             or self.clock() - self._last_flush >= self.flush_seconds):
            self.flush()

    def log_artifact(self, path: str, artifact_path: str | None = None) -> None:
        self._call(lambda: self.client.log_artifact(self.run_id, str(path), artifact_path))

    def log_dataset(self, dataset: dict[str, Any]) -> None:
        """Log the data the run learned from as an MLflow dataset input (the runs table's Dataset
        column): `dataset` as `aegis.run.dataset_input` makes it (name, digest, source_type,
        source, summary), with the context 'training'."""
        self._call(lambda: self.client.log_inputs(self.run_id, datasets=[dataset_entity(dataset)]))

    def log_source(self, digest: str, step: int) -> None:
        """Record that the run trains on from step `step` of a run of config `digest` (the
        CONTINUED_FROM tag), where the start of its curve lies (`aegis.curves.source_curve`)."""
        from aegis.tracking.names import CONTINUED_FROM, continued_from

        self.set_tags({CONTINUED_FROM: continued_from(digest, step)})

    def set_tags(self, tags: dict[str, str]) -> None:
        from mlflow.entities import RunTag

        items = [RunTag(k, str(v)) for k, v in tags.items()]
        if items:
            self._call(lambda: self.client.log_batch(self.run_id, tags=items))

    def flush(self) -> None:
        while self._buffer:
            chunk = self._buffer[:MAX_METRICS_PER_BATCH]
            self._call(lambda: self.client.log_batch(self.run_id, metrics=chunk))
            del self._buffer[:len(chunk)]
            self.batches += 1
        self._calls = 0
        self._last_flush = self.clock()

    def close(self) -> None:
        self.flush()

    def __enter__(self) -> MlflowTracker:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _call(self, fn: Callable[[], Any]) -> Any:
        return with_lock_retries(fn)


def dataset_entity(dataset: dict[str, Any]):
    """MLflow's DatasetInput of a dataset record: the source as mlflow.data writes one (JSON with
    its uri), the summary as the profile (JSON)."""
    import json

    from mlflow.entities import Dataset, DatasetInput, InputTag
    from mlflow.utils.mlflow_tags import MLFLOW_DATASET_CONTEXT

    from aegis.tracking.names import DATASET_CONTEXT

    entity = Dataset(name=str(dataset["name"]), digest=str(dataset["digest"]),
                     source_type=str(dataset.get("source_type", "local")),
                     source=json.dumps({"uri": str(dataset["source"])}),
                     profile=json.dumps(dataset.get("summary", {}), sort_keys=True))
    return DatasetInput(entity, tags=[InputTag(MLFLOW_DATASET_CONTEXT, DATASET_CONTEXT)])


def param_value(value: object) -> str:
    return str(list(value)) if isinstance(value, tuple) else str(value)


def with_lock_retries(fn: Callable[[], Any], tries: int = LOCK_RETRIES) -> Any:
    """Call fn, retrying while SQLite reports the database locked (a reader such as the UI may
    hold it for a moment)."""
    for attempt in range(tries):
        try:
            return fn()
        except Exception as err:  # MlflowException or sqlalchemy's OperationalError
            if "database is locked" not in str(err) or attempt == tries - 1:
                raise
            time.sleep(0.2 * 2 ** attempt)
