"""Optuna studies on a real PostgreSQL server (infra/ci/postgres.sh): the URL forms users type,
trials run as worker processes (and as Slurm jobs, where a cluster is up) by a runner holding
the study in one database, a worker killed mid-trial, a trial whose heartbeat stopped, and a
password that stays out of every tag, param, log line and job.json.

Each test makes its own database (and role) on the server and drops it afterwards."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import uuid
from pathlib import Path

import optuna
import pytest

from aegis.study.runner import StudyOptions, run_study
from aegis.study.storage import open_storage
from aegis.study.studyfile import load_study
from services import sacct_jobs, service
from sweep_helpers import _store_template, cheetah_dataset, mlflow_uri  # noqa: F401
from test_study import by_state, most_at_once, study_file, trial_runs

ROOT = Path(__file__).resolve().parent.parent
pytestmark = [pytest.mark.timeout(300),
              pytest.mark.filterwarnings("ignore:Heartbeat of storage:UserWarning")]  # ask/tell


def _admin(server: str, sql: str) -> None:
    import psycopg

    with psycopg.connect(server, autocommit=True) as conn:
        conn.execute(sql)


def _with_database(server: str, database: str, user: str = "", secret: str = "") -> str:
    """The server's URL with another database (and user, password)."""
    scheme, rest = server.split("://", 1)
    netloc, _, _ = rest.partition("/")
    host = netloc.rpartition("@")[2]
    credentials = f"{user}:{secret}@" if secret else f"{user}@" if user else netloc.rpartition("@")[0] + "@"
    return f"{scheme}://{credentials}{host}/{database}"


@pytest.fixture
def server() -> str:
    return service("postgres")


@pytest.fixture
def database(server):
    """postgresql://postgres@HOST:PORT/<a fresh database>, dropped after the test."""
    name = f"aegis_test_{uuid.uuid4().hex[:12]}"
    _admin(server, f"CREATE DATABASE {name}")
    try:
        yield _with_database(server, name)
    finally:
        _admin(server, f"DROP DATABASE IF EXISTS {name} WITH (FORCE)")


@pytest.fixture
def secret_databases(server):
    """(Optuna URL, MLflow URL, password): two fresh databases (Optuna and MLflow cannot share
    one) owned by a fresh role with a password (the server trusts loopback connections, so the
    password is carried, not checked); all dropped after."""
    tag = uuid.uuid4().hex[:12]
    role, secret = f"aegis_role_{tag}", f"s3cret-{tag}"
    names = [f"aegis_test_{tag}", f"aegis_test_{tag}_mlflow"]
    _admin(server, f"CREATE ROLE {role} LOGIN PASSWORD '{secret}'")
    try:
        for name in names:
            _admin(server, f"CREATE DATABASE {name} OWNER {role}")
        yield (*(_with_database(server, name, role, secret) for name in names), secret)
    finally:
        for name in names:
            _admin(server, f"DROP DATABASE IF EXISTS {name} WITH (FORCE)")
        _admin(server, f"DROP ROLE IF EXISTS {role}")


def _form(url: str, scheme: str) -> str:
    return scheme + "://" + url.split("://", 1)[1]


def _stored(url: str, name: str):
    return optuna.load_study(study_name=name, storage=open_storage(url))


# ---- the URL forms ----------------------------------------------------------------------------

@pytest.mark.parametrize("scheme,driver", [("postgresql", "psycopg"), ("postgresql+psycopg", "psycopg"),
                                           ("postgresql+psycopg2", "psycopg2"), ("postgres", "psycopg")])
def test_each_url_form_opens_the_same_study_with_heartbeats(database, scheme, driver):
    url = _form(database, scheme)
    storage = open_storage(url)
    assert storage.engine.dialect.driver == driver  # postgresql:// is psycopg 3 under SQLAlchemy 2.1
    assert storage.heartbeat_interval == 60 and storage.grace_period == 180
    study = optuna.create_study(study_name="forms", storage=storage, direction="maximize")
    trial = study.ask()
    trial.suggest_float("alpha", 0.5, 0.9)
    study.tell(trial, 0.25)
    # The other driver reads what this one wrote: one database, whichever form was typed.
    other = "postgresql+psycopg2" if driver == "psycopg" else "postgresql"
    again = _stored(_form(database, other), "forms")
    assert [(t.state.name, t.value) for t in again.trials] == [("COMPLETE", 0.25)]
    assert 0.5 <= again.trials[0].params["alpha"] <= 0.9


# ---- studies end to end -----------------------------------------------------------------------

def test_two_local_workers_on_postgres_complete_exactly_the_trial_count(
        tmp_path, mlflow_uri, cheetah_dataset, database):
    path = study_file(tmp_path, cheetah_dataset, name="pg2", trials=3)
    result = run_study(load_study(path), StudyOptions(storage=database), live=False)
    assert result.exit_code == 0 and result.done == 3 and not result.worker_errors
    study = _stored(database, "pg2")
    assert by_state(study) == {"COMPLETE": [0, 1, 2]}  # not one more
    assert len({t.user_attrs["aegis_worker"]["pid"] for t in study.trials}) == 3  # a job each
    assert most_at_once(study.trials) == 2
    _, runs, parents = trial_runs("pg2")
    assert sorted(int(r.data.tags["aegis.trial_number"]) for r in runs) == [0, 1, 2]
    assert {r.info.status for r in runs} == {"FINISHED"}
    assert {r.data.tags["aegis.storage"] for r in runs + parents} == {database}


def test_a_worker_killed_mid_trial_on_postgres_fails_that_trial_and_the_count_completes(
        tmp_path, mlflow_uri, cheetah_dataset, database, monkeypatch):
    monkeypatch.setenv("AEGIS_TEST_FAULT", "pgk-trial1-s0:kill")
    path = study_file(tmp_path, cheetah_dataset, name="pgk", trials=3)
    result = run_study(load_study(path), StudyOptions(storage=database), live=False)
    assert result.done == 3 and result.exit_code == 0
    assert len(result.worker_errors) == 1 and "SIGKILL" in result.worker_errors[0]
    study = _stored(database, "pgk")
    assert by_state(study) == {"COMPLETE": [0, 2, 3], "FAIL": [1]}
    assert "ended during the trial" in study.trials[1].user_attrs["aegis_error"]
    _, runs, _ = trial_runs("pgk")
    run = {r.data.tags["aegis.trial_number"]: r for r in runs}["1"]
    assert run.info.status == "FAILED" and run.data.tags["aegis.trial_state"] == "FAIL"


def test_a_trial_whose_heartbeat_stopped_is_failed_by_the_runner_and_retried_with_its_params(
        tmp_path, mlflow_uri, cheetah_dataset, database, capfd):
    """A worker on another node died an hour ago in trial 0: the runner cannot see that
    process, so only the heartbeat says it is gone."""
    from aegis.study.runner import open_optuna_study
    from aegis.tracking.store import ensure_experiment, open_store

    path = study_file(tmp_path, cheetah_dataset, name="hb", trials=2)
    study_def = load_study(path)
    storage = open_storage(database)
    study = open_optuna_study(study_def, storage)
    client = open_store(mlflow_uri)
    experiment_id = ensure_experiment(client, "hb")
    dead_run = client.create_run(experiment_id, tags={"aegis.kind": "trial"}).info.run_id
    trial = study.ask()
    alpha, penalty = trial.suggest_float("alpha", 0.5, 0.95), trial.suggest_int("penalty", 0, 12)
    trial.set_user_attr("aegis_worker", {"host": "node-gone", "pid": 1, "started": ""})
    trial.set_user_attr("mlflow_run_id", dead_run)
    storage.record_heartbeat(trial._trial_id)
    _admin(database, "UPDATE trial_heartbeats SET heartbeat = heartbeat - interval '1 hour'")

    result = run_study(study_def, StudyOptions(storage=database), live=False)
    assert result.done == 2 and result.reaped == []  # the runner left it to the heartbeat
    study = _stored(database, "hb")
    assert by_state(study) == {"FAIL": [0], "COMPLETE": [1, 2]}
    retry = study.trials[1]
    assert retry.system_attrs["failed_trial"] == 0  # Optuna's retry of trial 0, same params
    assert retry.params == {"alpha": pytest.approx(alpha), "penalty": penalty}
    # ... as a fresh attempt: its own worker and MLflow run, not the dead one's
    assert retry.user_attrs["aegis_worker"]["host"] == socket.gethostname()
    assert retry.user_attrs["mlflow_run_id"] != dead_run
    dead = client.get_run(dead_run)
    assert dead.info.status == "FAILED" and "heartbeat stopped" in dead.data.tags["aegis.error"]
    assert "trial 0: FAIL (its worker's heartbeat stopped" in capfd.readouterr().err


def _files_holding(root: Path, needle: bytes) -> list[str]:
    return [str(p) for p in root.rglob("*") if p.is_file() and needle in p.read_bytes()]


def test_the_password_reaches_no_tag_param_log_line_or_job_json(tmp_path, cheetah_dataset,
                                                                secret_databases):
    """Both stores on PostgreSQL as a role with a password (MLFLOW_TRACKING_URI=postgresql://...
    and --storage postgresql://...), through the command line a user types."""
    from mlflow.tracking import MlflowClient

    url, mlflow_url, secret = secret_databases
    redacted, mlflow_redacted = url.replace(secret, "***"), mlflow_url.replace(secret, "***")
    path = study_file(tmp_path, cheetah_dataset, name="pw", trials=2)
    env = {**os.environ, "MLFLOW_TRACKING_URI": mlflow_url}
    runner = subprocess.Popen([sys.executable, "-m", "aegis", "study", str(path), "--storage", url,
                               "--no-progress"], cwd=tmp_path, env=env, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE)
    out, err = runner.communicate(timeout=240)
    assert runner.returncode == 0, err.decode()

    assert secret.encode() not in out + err
    assert f"storage {redacted}".encode() in out
    for number in (0, 1):  # a trial's worker is told its configs, never a store's URL
        spec = (tmp_path / "runs" / "studies" / "pw" / f"trial-{number:04d}" / "job.json").read_text()
        assert "postgresql" not in spec and mlflow_redacted not in spec
    assert _files_holding(tmp_path, secret.encode()) == []  # run dirs, job.json, logs, ./mlruns

    client = MlflowClient(tracking_uri=mlflow_url)
    experiment = client.get_experiment_by_name("pw")
    runs = client.search_runs([experiment.experiment_id])
    kinds = sorted(r.data.tags["aegis.kind"] for r in runs)
    assert kinds == ["study", "trial", "trial"]  # both stores really were PostgreSQL
    for run in runs:
        for key, value in {**run.data.tags, **run.data.params}.items():
            assert secret not in value, key
        assert run.data.tags["aegis.storage"] == redacted
    parent = next(r for r in runs if r.data.tags["aegis.kind"] == "study")
    assert f"--storage {redacted}" in parent.data.tags["aegis.command"]
    assert by_state(_stored(url, "pw")) == {"COMPLETE": [0, 1]}


def test_trials_as_slurm_jobs_on_postgres_complete_exactly_the_trial_count(
        tmp_path, mlflow_uri, cheetah_dataset, database, monkeypatch):
    from aegis.jobs.slurm import SlurmBackend
    from aegis.jobs.slurm import SlurmOptions

    service("slurm")
    monkeypatch.setenv("PYTHONPATH", str(ROOT))  # the job's Python imports this aegis
    path = study_file(tmp_path, cheetah_dataset, name="pgs", trials=3)
    backend = SlurmBackend(tmp_path / "submitit", SlurmOptions(time=5), cluster="slurm")
    result = run_study(load_study(path), StudyOptions(storage=database), backend=backend,
                       live=False)
    assert result.done == 3 and not result.worker_errors
    study = _stored(database, "pgs")
    assert by_state(study) == {"COMPLETE": [0, 1, 2]}
    # Every trial was a Slurm job that ran to the end.
    job_ids = sorted(p.name.split("_")[0] for p in (tmp_path / "submitit").glob("*_result.pkl"))
    assert len(job_ids) == 3
    # Slurm's own record (accounting reaches sacct a few seconds after submitit sees the result)
    states = sorted(f"{name}|{state}" for name, state in sacct_jobs("-j", ",".join(job_ids)))
    assert states == ["pgs-trial0|COMPLETED", "pgs-trial1|COMPLETED", "pgs-trial2|COMPLETED"]
    trials = tmp_path / "runs" / "studies" / "pgs"
    for t in study.trials:  # each trial's value came from its own job's result
        result = json.loads((trials / f"trial-{t.number:04d}" / "result.json").read_text())
        assert result["token"] == t.user_attrs["mlflow_run_id"]
