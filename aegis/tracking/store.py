"""Where runs are stored: MLflow's own rules, resolved once and made absolute.

`MLFLOW_TRACKING_URI` if set, else `sqlite:///mlflow.db` in the working directory. A relative
SQLite or file path is made absolute, so processes with another working directory agree.

Writers open the store with `open_store` (creating its schema); readers (`aegis table`, `aegis
curves`, the UI, a dry run) never create one: `read_store` fails in one line on a missing,
unreadable or unreachable store, `find_experiment` finds only active experiments.
"""

from __future__ import annotations

import contextlib
import os
from pathlib import Path

from aegis.errors import DataError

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

    Concurrent first uses of a fresh SQLite file race on MLflow's schema migration (measured:
    three launchers started at once, two died with "duplicate column name: step"), so for a
    SQLite store the first query, which creates or migrates the schema, runs under an
    exclusive lock on `<db>.lock` beside the database. A tracking server that does not answer
    is a DataError at once: MLflow's client would retry it for minutes, saying nothing."""
    from mlflow.tracking import MlflowClient

    uri = uri or tracking_uri()
    check_server(uri)
    with _schema_lock(sqlite_path(uri)):  # the client's store is built, and migrated, on first use
        client = MlflowClient(tracking_uri=uri)
        client.search_experiments(max_results=1)
    return client


@contextlib.contextmanager
def _schema_lock(db: Path | None):
    """An exclusive lock on `<db>.lock` beside a SQLite database; nothing for other stores."""
    if db is None:
        yield
        return
    import fcntl

    db.parent.mkdir(parents=True, exist_ok=True)
    with open(db.with_name(db.name + ".lock"), "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)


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


def store_exists(uri: str) -> bool:
    """False for a SQLite URI whose database file is missing (opening it would create one)."""
    db = sqlite_path(uri)
    return db is None or db.is_file()


def read_store(uri: str | None = None):
    """(client, uri) of an existing store that has answered once; a missing SQLite file, a server
    that does not answer or a store that cannot be read is a one-line DataError. Creates nothing."""
    from mlflow.exceptions import MlflowException
    from mlflow.tracking import MlflowClient
    from sqlalchemy.exc import SQLAlchemyError

    uri = uri or tracking_uri()
    check_store(uri)
    check_server(uri)
    try:
        client = MlflowClient(tracking_uri=uri)
        client.search_experiments(max_results=1)
    except (MlflowException, SQLAlchemyError) as err:
        first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise DataError(f"cannot read the MLflow store {uri}: {first}") from None
    return client, uri


def check_store(uri: str) -> None:
    """A SQLite store must exist: opening a missing one would create an empty database."""
    if not store_exists(uri):
        raise DataError(f"no MLflow store at {sqlite_path(uri)} (set MLFLOW_TRACKING_URI or run "
                        "where the sweep ran)")


def check_server(uri: str) -> None:
    """Fail at once on an http(s) tracking server that does not answer (MLflow's client would
    retry for minutes); other stores pass."""
    import urllib.error
    import urllib.request

    if not uri.startswith(("http://", "https://")):
        return
    try:
        urllib.request.urlopen(f"{uri.rstrip('/')}/health", timeout=10).close()
    except (urllib.error.URLError, OSError) as err:
        raise DataError(f"cannot reach the MLflow server {uri}: {err}") from None


def find_experiment(client, name: str):
    """The active experiment `name`, else None (a deleted one counts as absent)."""
    experiment = client.get_experiment_by_name(name)
    if experiment is None or experiment.lifecycle_stage != "active":
        return None
    return experiment


def require_experiment(client, name: str, uri: str):
    """The active experiment `name`; else a DataError listing the experiments there."""
    experiment = find_experiment(client, name)
    if experiment is None:
        names = sorted(e.name for e in client.search_experiments())
        raise DataError(f"no MLflow experiment '{name}' at {uri}; experiments there: "
                        f"{', '.join(names) or 'none'}")
    return experiment


def existing_experiment(uri: str, name: str):
    """(client, experiment id) if the store and the experiment exist, else (None, None) or
    (client, None). Creates nothing: a dry run must leave no database behind."""
    if not store_exists(uri):
        return None, None
    client = open_store(uri)
    experiment = find_experiment(client, name)
    return client, experiment.experiment_id if experiment is not None else None
