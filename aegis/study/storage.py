"""Where a study's trials live: an Optuna storage URL, opened the way Optuna's docs advise.

* Default: a JournalFileBackend file next to the MLflow store (`optuna-journal.log` beside
  `mlflow.db`), for parallel workers on one machine. SQLite is not used for Optuna: its docs
  advise against it for parallel workers.
* Any RDB URL (postgresql://, mysql://, sqlite://): an RDBStorage with heartbeats on, so a trial
  whose worker stopped beating for GRACE_SECONDS (died, on any host) is failed by the next worker
  that looks, and retried once with the same params (`retry_stale_trial`).
* A plain path (or `journal:PATH`): a journal file there.

PostgreSQL URLs take the forms users type: `postgresql://` (SQLAlchemy 2.1 maps it to psycopg 3),
`postgresql+psycopg://`, `postgresql+psycopg2://` (the `[postgres]` extra installs both drivers)
and `postgres://`, which SQLAlchemy no longer accepts and is read as `postgresql://`.

A URL's password never reaches a log, a tag or a message: use `redact`. Workers never see a
storage URL at all: only the runner opens the storage (and the MLflow store).
"""

from __future__ import annotations

import warnings
from pathlib import Path
from urllib.parse import unquote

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


def sqlalchemy_url(url: str) -> str:
    """`url` as SQLAlchemy takes it: `postgres://` (Heroku's and libpq's spelling, dropped by
    SQLAlchemy 1.4) becomes `postgresql://`."""
    if url.lower().startswith("postgres://"):
        return "postgresql://" + url[len("postgres://"):]
    return url


def open_storage(url: str):
    """The Optuna storage behind `url` (module docstring)."""
    import optuna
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
                sqlalchemy_url(url), heartbeat_interval=HEARTBEAT_SECONDS, grace_period=GRACE_SECONDS,
                heartbeat_stale_trial_callback=retry_stale_trial(),
                engine_kwargs={"pool_pre_ping": True})
    except Exception as err:  # sqlalchemy's errors, a missing driver
        first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise ConfigError(f"--storage: cannot open {redact(url)}: {redact_text(first, url)}") from None


def retry_stale_trial():
    """Optuna's heartbeat-stale callback: the failed trial is retried once, as a fresh attempt,
    and recorded in the callback's `reaped` list (number, user attributes) for the caller, which
    ends its MLflow run (worker.fail_heartbeat_stale)."""
    from optuna.storages import RetryHeartbeatStaleTrialCallback

    class RetryAsNewAttempt(RetryHeartbeatStaleTrialCallback):
        """The WAITING copy keeps the params and Optuna's retry record (system attrs
        failed_trial, retry_history), not the dead attempt's user attributes (its worker, its
        MLflow run, its error), which Optuna would copy: the retry would pass for the dead
        worker's trial."""

        def __init__(self):
            super().__init__(max_retry=1)
            self.reaped: list[tuple[int, dict]] = []

        def __call__(self, study, trial) -> None:
            self.reaped.append((trial.number, dict(trial.user_attrs)))
            trial.user_attrs = {}  # `trial` is Optuna's deep copy of the failed trial
            super().__call__(study, trial)

    return RetryAsNewAttempt()


def shares_database(storage_url: str, tracking: str) -> bool:
    """Whether an RDB storage is the MLflow store's own database. Optuna and MLflow both keep
    their schema revision in one `alembic_version` table, so the second to arrive refuses the
    database (measured, PostgreSQL: Optuna's "no longer compatible with the table schema (set up
    by optuna 5.1.0)" after MLflow made its tables)."""
    if not (is_rdb(storage_url) and is_rdb(tracking)):
        return False
    from sqlalchemy.engine import make_url

    try:
        a, b = make_url(sqlalchemy_url(storage_url)), make_url(sqlalchemy_url(tracking))
    except Exception:  # a malformed URL fails where it is opened, with its own message
        return False
    if a.get_backend_name() != b.get_backend_name():
        return False
    if a.get_backend_name() == "sqlite":
        return bool(a.database) and Path(a.database).resolve() == Path(b.database or "").resolve()
    return ((a.host or "localhost"), a.port, a.database) == ((b.host or "localhost"), b.port, b.database)


def has_heartbeat(storage) -> bool:
    """Heartbeats are an RDBStorage feature, on when opened by `open_storage`."""
    from optuna.storages import RDBStorage

    return isinstance(storage, RDBStorage) and storage.heartbeat_interval is not None


def password(url: str) -> str:
    """The password in `url`'s netloc as written (percent-encoded), '' if none."""
    if "://" not in url:
        return ""
    netloc = url.split("://", 1)[1].split("/", 1)[0]
    credentials = netloc.rpartition("@")[0]
    return credentials.split(":", 1)[1] if ":" in credentials else ""


def redact(url: str) -> str:
    """`url` with any password replaced by ***."""
    secret = password(url)
    if not secret:
        return url
    scheme, rest = url.split("://", 1)
    netloc, slash, path = rest.partition("/")
    user = netloc.rpartition("@")[0].split(":", 1)[0]
    return f"{scheme}://{user}:***@{netloc.rpartition('@')[2]}{slash}{path}"


def redact_text(text: str, url: str) -> str:
    """`text` with the password of `url` blanked, as written or decoded, wherever a driver's
    message or a command line repeats it."""
    secret = password(url)
    for form in sorted({secret, unquote(secret)} - {""}, key=len, reverse=True):
        text = text.replace(form, "***")
    return text
