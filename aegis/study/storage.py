"""Where a study's trials live: an Optuna storage URL, opened the way Optuna's docs advise.

* Default: a JournalFileBackend file next to the MLflow store (`optuna-journal.log` beside
  `mlflow.db`), for parallel workers on one machine. SQLite is not used for Optuna: its docs
  advise against it for parallel workers.
* Any RDB URL (postgresql://, mysql://, sqlite://): an RDBStorage with heartbeats on, so a trial
  whose worker died is failed by the next worker that looks, and retried once.
* A plain path (or `journal:PATH`): a journal file there.

A URL's password never reaches a log, a tag or a message: use `redact`.
"""

from __future__ import annotations

import warnings
from pathlib import Path

from aegis.errors import ConfigError
from aegis.tracking.store import sqlite_path, tracking_uri

JOURNAL_NAME = "optuna-journal.log"
RDB_SCHEMES = ("postgresql", "postgres", "mysql", "sqlite", "oracle", "mssql")
HEARTBEAT_SECONDS = 60
GRACE_SECONDS = 180


def default_storage(mlflow_uri: str | None = None) -> str:
    """The journal file next to the MLflow store (in the working directory for a server URI)."""
    uri = mlflow_uri or tracking_uri()
    db = sqlite_path(uri)
    if db is not None:
        return str(db.parent / JOURNAL_NAME)
    if "://" not in uri and not uri.startswith("file:"):
        return str(Path(uri) / JOURNAL_NAME)
    return str(Path.cwd().resolve() / JOURNAL_NAME)


def is_rdb(url: str) -> bool:
    return url.split("://", 1)[0].split("+", 1)[0].lower() in RDB_SCHEMES and "://" in url


def journal_path(url: str) -> Path | None:
    """The journal file of a journal storage URL, else None."""
    if is_rdb(url):
        return None
    if url.startswith("journal:"):
        url = url[len("journal:"):]
    if "://" in url:
        raise ConfigError(f"--storage: unsupported storage URL {redact(url)!r}; give an RDB URL "
                          f"(postgresql://..., sqlite:///...) or a journal file path")
    return Path(url).expanduser().resolve()


def open_storage(url: str):
    """The Optuna storage behind `url` (module docstring)."""
    import optuna
    from optuna.storages import RetryHeartbeatStaleTrialCallback
    from optuna.storages.journal import JournalFileBackend, JournalStorage

    path = journal_path(url)
    if path is not None:
        if path.exists() and not path.is_file():
            raise ConfigError(f"--storage: journal path '{path}' is not a file")
        path.parent.mkdir(parents=True, exist_ok=True)
        return JournalStorage(JournalFileBackend(str(path)))
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
            return optuna.storages.RDBStorage(
                url, heartbeat_interval=HEARTBEAT_SECONDS, grace_period=GRACE_SECONDS,
                heartbeat_stale_trial_callback=RetryHeartbeatStaleTrialCallback(max_retry=1),
                engine_kwargs={"pool_pre_ping": True})
    except Exception as err:  # sqlalchemy's errors, a missing driver
        first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise ConfigError(f"--storage: cannot open {redact(url)}: {redact_text(first, url)}") from None


def has_heartbeat(storage) -> bool:
    """Heartbeats are an RDBStorage feature, on when opened by `open_storage`."""
    from optuna.storages import RDBStorage

    return isinstance(storage, RDBStorage) and storage.heartbeat_interval is not None


def redact(url: str) -> str:
    """`url` with any password replaced by ***."""
    if "://" not in url or "@" not in url:
        return url
    scheme, rest = url.split("://", 1)
    credentials, sep, host = rest.rpartition("@")
    if ":" in credentials:
        user = credentials.split(":", 1)[0]
        return f"{scheme}://{user}:***@{host}"
    return url


def redact_text(text: str, url: str) -> str:
    """`text` with the password of `url` blanked, wherever a driver's message repeats it."""
    if "://" in url and "@" in url:
        credentials = url.split("://", 1)[1].rpartition("@")[0]
        if ":" in credentials:
            password = credentials.split(":", 1)[1]
            if password:
                text = text.replace(password, "***")
    return text
