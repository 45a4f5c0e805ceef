"""Where runs are stored: MLflow's own rules, resolved once and made absolute.

`MLFLOW_TRACKING_URI` if set, else `sqlite:///mlflow.db` in the working directory. A relative
SQLite or file path is made absolute, so processes with another working directory agree.
"""

from __future__ import annotations

import os
from pathlib import Path

DEFAULT_DB = "mlflow.db"


def tracking_uri(cwd: str | os.PathLike | None = None) -> str:
    uri = os.environ.get("MLFLOW_TRACKING_URI", "").strip()
    base = Path(cwd or os.getcwd())
    if not uri:
        return f"sqlite:///{(base / DEFAULT_DB).resolve()}"
    return absolute_uri(uri, base)


def absolute_uri(uri: str, base: Path) -> str:
    """`uri` with a relative SQLite path or plain directory made absolute against `base`."""
    if uri.startswith("sqlite:///"):
        path = uri[len("sqlite:///"):]
        if path and path != ":memory:" and not path.startswith("/"):
            return f"sqlite:///{(base / path).resolve()}"
        return uri
    if "://" not in uri and not uri.startswith("file:"):
        return str((base / uri).resolve())
    return uri


def sqlite_path(uri: str) -> Path | None:
    """The database file of a SQLite URI, else None."""
    if uri.startswith("sqlite:///"):
        path = uri[len("sqlite:///"):]
        return Path(path) if path and path != ":memory:" else None
    return None


def open_store(uri: str | None = None):
    """An MlflowClient on `uri` whose schema exists (created here on first use).

    Create it once, in one process, before workers start: concurrent first uses of a fresh
    SQLite file race on schema creation (measured: "duplicate column name: step")."""
    from mlflow.tracking import MlflowClient

    client = MlflowClient(tracking_uri=uri or tracking_uri())
    client.search_experiments(max_results=1)
    return client


def ensure_experiment(client, name: str) -> str:
    """The id of experiment `name`, created if needed (a deleted one is restored)."""
    from mlflow.exceptions import MlflowException

    experiment = client.get_experiment_by_name(name)
    if experiment is None:
        try:
            return client.create_experiment(name)
        except MlflowException:  # another launcher created it in between
            experiment = client.get_experiment_by_name(name)
            if experiment is None:
                raise
    if experiment.lifecycle_stage == "deleted":
        client.restore_experiment(experiment.experiment_id)
    return experiment.experiment_id


def find_experiment(uri: str, name: str):
    """(client, experiment id) if the store and the experiment exist, else (None, None).
    Creates nothing: a dry run must leave no database behind."""
    db = sqlite_path(uri)
    if db is not None and not db.exists():
        return None, None
    client = open_store(uri)
    experiment = client.get_experiment_by_name(name)
    if experiment is None or experiment.lifecycle_stage == "deleted":
        return client, None
    return client, experiment.experiment_id
