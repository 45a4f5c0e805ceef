"""One contract for every store aegis writes to, as test_backend_contract is for the backends.

Trackers: the same cases over the MLflow stores a run reports to, a SQLite file (`sqlite`, fresh
per test) and a tracking server with PostgreSQL behind it (`server`, AEGIS_TEST_MLFLOW; each test
its own experiment, since the server outlives the tests).

Optuna storages: the same cases over a journal file, a SQLite URL and a PostgreSQL database
(`postgresql`: a fresh database owned by a fresh role with a password, per test, on
AEGIS_TEST_POSTGRES's server), through aegis's own functions and without training.

A missing server skips its cases with the reason, or fails them under AEGIS_REQUIRE_SERVICES=1.
Where stores legitimately differ (where artifacts live, whether trials have heartbeats, what a
trial with no recorded owner means), the case says what each one does.
"""

from __future__ import annotations

import json
import math
import os
import socket
import subprocess
import sys
import time
import urllib.parse
import urllib.request
import uuid
from pathlib import Path
from typing import Any, NamedTuple

import optuna
import pytest
from optuna.trial import TrialState

from aegis.errors import ConfigError
from aegis.jobs.events import EventTail, EventWriter
from aegis.jobs.liveness import ProcessIdentity, process_start
from aegis.study.objective import RUN_ATTR, RUNNER_ATTR, STATE_TAG, WORKER_ATTR
from aegis.study.runner import (OBJECTIVE_ATTR, OVERRIDES_ATTR, counts, fail_stale_trials,
                                open_optuna_study)
from aegis.study.storage import has_heartbeat, journal_path, open_storage, password, redact
from aegis.study.studyfile import load_study
from aegis.tracking import names as N
from aegis.tracking import runs as R
from aegis.tracking.store import ensure_experiment, find_experiment, open_store
from aegis.tracking.tracker import MlflowTracker
from services import service
from sweep_helpers import _store_template, dead_identity, mlflow_uri, store  # noqa: F401
from test_postgres import _admin, _with_database
from test_study import study_file

ROOT = Path(__file__).resolve().parent.parent
pytestmark = [pytest.mark.timeout(180),
              # the runner beats trials itself, not through study.optimize, as Optuna expects
              pytest.mark.filterwarnings("ignore:Heartbeat of storage:UserWarning")]


def unique(prefix: str) -> str:
    return f"{prefix}-{uuid.uuid4().hex[:8]}"


# ==== trackers ==================================================================================

class Tracking(NamedTuple):
    kind: str
    uri: str
    client: Any
    experiment_id: str


@pytest.fixture(params=["sqlite", "server"])
def tracking(request, tmp_path, monkeypatch) -> Tracking:
    """A store to report to, with an experiment of its own. The working directory is tmp_path:
    SQLite keeps its artifacts there, and the server must leave nothing there."""
    if request.param == "sqlite":
        uri = request.getfixturevalue("mlflow_uri")
        client = open_store(uri)
        return Tracking("sqlite", uri, client, ensure_experiment(client, "exp"))
    uri = service("mlflow").rstrip("/")
    monkeypatch.setenv("MLFLOW_TRACKING_URI", uri)
    monkeypatch.chdir(tmp_path)
    client = open_store(uri)
    return Tracking("server", uri, client, ensure_experiment(client, unique("contract")))


def no_local_store(cwd: Path) -> None:
    """Nothing fell back to a local store or artifact directory."""
    assert not (cwd / "mlflow.db").exists() and not (cwd / "mlruns").exists()
    assert not (cwd / "mlartifacts").exists()


DATASET = {"name": "d", "digest": "0123456789abcdef", "source_type": "local",
           "source": "/data/d.hdf5", "summary": {"stats": {"transitions": 300}, "task": "T"}}


def _report(tracker, artifact: Path) -> None:
    """One job's reporting, as run_job makes it: params (a tuple, a bool and None among them),
    metrics at two steps with a NaN, the dataset, an artifact, and the run it trained on from."""
    tracker.log_params({"alpha": 0.9, "eval_budgets": (1.0, 2.0), "train_actor": True,
                        "cost_limit": None, "task": "T"})
    tracker.log_source("fedcba9876543210", 7500)
    tracker.log_metrics({"loss/q_f": 0.5, "eval/crr/2.0": float("nan")}, 10)
    tracker.log_metrics({"loss/q_f": 0.25}, 20)
    tracker.log_dataset(DATASET)
    tracker.log_artifact(str(artifact))


def _logged(client, run_id: str) -> dict[str, Any]:
    run = client.get_run(run_id)
    history = [(m.step, m.value) for m in client.get_metric_history(run_id, "loss/q_f")]
    (crr,) = client.get_metric_history(run_id, "eval/crr/2.0")
    (d,) = run.inputs.dataset_inputs
    return {"params": run.data.params, "history": history,
            "crr": (crr.step, math.isnan(crr.value), math.isnan(run.data.metrics["eval/crr/2.0"])),
            "dataset": (d.dataset.name, d.dataset.digest, d.dataset.source_type,
                        json.loads(d.dataset.source), json.loads(d.dataset.profile)),
            "context": {t.key: t.value for t in d.tags},
            "source": run.data.tags.get("aegis.continued_from"),
            "artifacts": sorted((a.path, a.file_size) for a in client.list_artifacts(run_id))}


def test_every_tracking_path_lands_the_same_run(tracking, tmp_path):
    """A run reported straight to MLflow (a parent run's summary) and one whose worker writes
    events that the parent's relay replays (every job and trial) leave the same run behind."""
    from aegis.tracking.relay import RunRelay

    client, exp = tracking.client, tracking.experiment_id
    artifact = tmp_path / "metrics.json"
    artifact.write_text('{"x": 1.0}')
    direct = client.create_run(exp).info.run_id
    with MlflowTracker(client, direct) as tracker:
        _report(tracker, artifact)
    relayed = client.create_run(exp).info.run_id
    with EventWriter(tmp_path / "events.jsonl") as writer:
        _report(writer, artifact)
    events = EventTail(tmp_path / "events.jsonl").read()
    relay = RunRelay(MlflowTracker(client, relayed))
    for event in events:
        relay.feed(event)
    relay.close()

    assert _logged(client, direct) == _logged(client, relayed)
    logged = _logged(client, relayed)
    assert logged["params"] == {"alpha": "0.9", "eval_budgets": "[1.0, 2.0]", "train_actor": "True",
                                "cost_limit": "None", "task": "T"}
    assert logged["history"] == [(10, 0.5), (20, 0.25)]
    assert logged["crr"] == (10, True, True)  # NaN kept in the history and as the latest value
    assert [e for e in events if e["kind"] == "dataset"] == [{"kind": "dataset",
                                                              "dataset": DATASET}]
    assert logged["dataset"] == ("d", "0123456789abcdef", "local", {"uri": "/data/d.hdf5"},
                                 {"stats": {"transitions": 300}, "task": "T"})
    assert logged["context"] == {"mlflow.data.context": "training"}
    assert logged["source"] == "fedcba9876543210@7500"
    assert logged["artifacts"] == [("metrics.json", artifact.stat().st_size)]
    got = client.download_artifacts(relayed, "metrics.json", str(tmp_path / "down"))
    assert Path(got).read_bytes() == artifact.read_bytes()
    # a relayed metric keeps the moment the worker measured it, not the moment it was relayed
    times = [e["time"] for e in events if e["kind"] == "metrics"]
    assert [m.timestamp for m in client.get_metric_history(relayed, "loss/q_f")] == times


def test_an_artifact_goes_through_the_store_and_comes_back_byte_for_byte(tracking, tmp_path):
    """The tracker a job uses: params, a metric history with NaN, an artifact in a folder;
    read back by a fresh client. Where the bytes live is each store's own."""
    client, experiment_id = tracking.client, tracking.experiment_id
    run_id = client.create_run(experiment_id, run_name="r").info.run_id
    payload = tmp_path / "blob.bin"
    payload.write_bytes(os.urandom(300_000))
    with MlflowTracker(client, run_id) as tracker:
        tracker.log_params({"alpha": 0.9, "eval_budgets": [1.0, 2.0]})
        tracker.log_metrics({"loss/q_f": 0.5, "eval/crr/2.0": float("nan")}, 10)
        tracker.log_metrics({"loss/q_f": 0.25}, 20)
        tracker.log_artifact(str(payload), "files")
    client.set_terminated(run_id)

    reader = open_store(tracking.uri)
    run = reader.get_run(run_id)
    assert run.data.params == {"alpha": "0.9", "eval_budgets": "[1.0, 2.0]"}
    history = [(m.step, m.value) for m in reader.get_metric_history(run_id, "loss/q_f")]
    assert history == [(10, 0.5), (20, 0.25)]
    assert math.isnan(run.data.metrics["eval/crr/2.0"])
    assert [(a.path, a.file_size) for a in reader.list_artifacts(run_id, "files")] == [
        ("files/blob.bin", 300_000)]
    got = reader.download_artifacts(run_id, "files/blob.bin", str(tmp_path / "down"))
    assert Path(got).read_bytes() == payload.read_bytes()
    if tracking.kind == "server":
        # the server's artifact proxy, never a path of this machine...
        assert run.info.artifact_uri == f"mlflow-artifacts:/{experiment_id}/{run_id}/artifacts"
        # ... and over plain HTTP, as the UI fetches it
        query = urllib.parse.urlencode({"run_uuid": run_id, "path": "files/blob.bin"})
        with urllib.request.urlopen(f"{tracking.uri}/get-artifact?{query}", timeout=30) as response:
            assert response.read() == payload.read_bytes()
        no_local_store(tmp_path)
    else:
        # SQLite: ./mlruns of the directory the experiment was created in
        root = tmp_path.resolve() / "mlruns" / experiment_id / run_id / "artifacts"
        assert run.info.artifact_uri == str(root)
        assert (root / "files" / "blob.bin").read_bytes() == payload.read_bytes()


def test_a_flush_past_mlflows_batch_limits_lands_whole(tracking):
    """Past MLflow's limits per log_batch (100 params, 1000 metrics) the store still gets every
    value of one flush, exactly (a run's history is thousands of steps long)."""
    client, exp = tracking.client, tracking.experiment_id
    run_id = client.create_run(exp).info.run_id
    tracker = MlflowTracker(client, run_id, flush_every=10**6)
    tracker.log_params({f"p{i:03d}": i for i in range(101)})
    for step in range(1001):
        tracker.log_metrics({"m": step / 7}, step)
    tracker.close()
    assert tracker.batches == 2
    run = client.get_run(run_id)
    assert len(run.data.params) == 101 and run.data.params["p100"] == "100"
    history = client.get_metric_history(run_id, "m")
    assert sorted((m.step, m.value) for m in history) == [(s, s / 7) for s in range(1001)]
    assert run.data.metrics["m"] == 1000 / 7  # the latest step's value


# ---- finished jobs and stale runs -------------------------------------------------------------

def _job_run(client, exp, sweep, digest, status, identity=None):
    tags = {R.KIND: "job", R.SWEEP: sweep, R.DIGEST: digest}
    if identity is not None:
        tags |= {R.LAUNCHER_HOST: identity.host, R.LAUNCHER_PID: str(identity.pid),
                 R.LAUNCHER_STARTED: identity.started}
    run_id = client.create_run(exp, tags=tags).info.run_id
    if status != R.RUNNING:
        client.set_terminated(run_id, status)
    return run_id


def test_finished_jobs_maps_digest_to_the_finished_run(tracking):
    """What a rerun skips: FINISHED job runs by config digest, of any sweep of the experiment;
    not a failed, killed, running or deleted run, not a sweep's parent run."""
    client, exp = tracking.client, tracking.experiment_id
    done = _job_run(client, exp, "s", "d1", R.FINISHED)
    failed = _job_run(client, exp, "s", "d2", R.FAILED)
    killed = _job_run(client, exp, "s", "d3", R.KILLED)
    other_sweep = _job_run(client, exp, "other-sweep", "d4", R.FINISHED)
    running = _job_run(client, exp, "s", "d5", R.RUNNING)
    deleted = _job_run(client, exp, "s", "d6", R.FINISHED)
    client.delete_run(deleted)  # deleted by hand to have its job run again
    parent = R.create_sweep_run(client, exp, "s", "s.toml", tags={R.DIGEST: "d7"})
    R.end_run(client, parent, R.FINISHED)
    assert R.finished_jobs(client, exp) == {"d1": done, "d4": other_sweep}
    # what `aegis table` reads: one sweep's job runs of every status, and the sweeps there
    assert {r.info.run_id for r in R.job_runs(client, exp, "s")} == {done, failed, killed, running}
    assert R.sweep_names(client, exp) == ["other-sweep", "s"]


def test_reaping_marks_only_this_sweeps_runs_of_dead_launchers(tracking):
    from aegis.sweep.launcher import reap_stale_runs

    client, exp = tracking.client, tracking.experiment_id
    me = ProcessIdentity.current()
    dead = dead_identity()
    stale = _job_run(client, exp, "s", "d1", R.RUNNING, dead)
    mine = _job_run(client, exp, "s", "d2", R.RUNNING, me)  # an earlier launch in this process
    remote = _job_run(client, exp, "s", "d3", R.RUNNING,
                      ProcessIdentity("some-other-host", 1, "x"))
    other_sweep = _job_run(client, exp, "t", "d4", R.RUNNING, dead)
    untagged = _job_run(client, exp, "s", "d5", R.RUNNING)
    ended = _job_run(client, exp, "s", "d6", R.FINISHED, dead)
    assert sorted(reap_stale_runs(client, exp, "s", me)) == sorted([stale, mine])
    runs = {r: client.get_run(r) for r in (stale, mine, remote, other_sweep, untagged, ended)}
    assert {r: run.info.status for r, run in runs.items()} == {
        stale: R.KILLED, mine: R.KILLED, remote: R.RUNNING, other_sweep: R.RUNNING,
        untagged: R.RUNNING, ended: R.FINISHED}
    assert runs[stale].data.tags[R.ERROR] == (f"launcher pid {dead.pid} on {dead.host} ended "
                                              "without finishing this run")
    assert runs[stale].info.end_time and not runs[remote].info.end_time


def test_a_live_launcher_of_the_same_sweep_is_an_error(tracking):
    from aegis.sweep.launcher import reap_stale_runs

    client, exp = tracking.client, tracking.experiment_id
    proc = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
    try:
        other = ProcessIdentity(socket.gethostname(), proc.pid, process_start(proc.pid))
        run_id = _job_run(client, exp, "s", "d1", R.RUNNING, other)
        with pytest.raises(ConfigError, match=f"being run by launcher pid {proc.pid} on this host"):
            reap_stale_runs(client, exp, "s", ProcessIdentity.current())
        assert client.get_run(run_id).info.status == R.RUNNING
    finally:
        proc.kill()
        proc.wait()


def test_end_run_records_error_and_log_tail(tracking):
    client, exp = tracking.client, tracking.experiment_id
    run_id = client.create_run(exp).info.run_id
    before = int(time.time() * 1000)
    error = "killed by signal SIGSEGV at δ₀ = 2.0"  # not ASCII: the store keeps text, not bytes
    R.end_run(client, run_id, R.FAILED, error=error, note="x" * 9000 + "É END")
    run = client.get_run(run_id)
    assert run.info.status == R.FAILED and before <= run.info.end_time <= time.time() * 1000 + 1
    assert run.data.tags[R.ERROR] == error
    # the tail, at aegis's limit (MLflow 3 allows 8000 characters a tag)
    assert run.data.tags[R.NOTE] == ("x" * 9000 + "É END")[-R.MAX_TAG_CHARS:]
    assert len(run.data.tags[R.NOTE]) == R.MAX_TAG_CHARS


# ---- what else the code asks of a store -------------------------------------------------------

def test_an_experiment_is_created_once_and_a_deleted_one_is_restored(tracking):
    """Every launcher and runner calls ensure_experiment: the same id each time, and a deleted
    experiment comes back (MLflow refuses to create one under a deleted one's name)."""
    client = tracking.client
    name = unique("ensure")
    first = ensure_experiment(client, name)
    assert ensure_experiment(client, name) == first
    client.delete_experiment(first)
    assert find_experiment(client, name) is None  # the readers count it as absent
    assert ensure_experiment(client, name) == first
    assert find_experiment(client, name).experiment_id == first


def test_a_tag_filter_finds_values_with_quotes_or_says_it_cannot(tracking):
    # Found here: MLflow's filter grammar has no escape, so tag_is's old `'it\'s'` matched nothing.
    client, exp = tracking.client, tracking.experiment_id
    values = ["plain", "it's", 'say "hi"', "back\\slash", "a' or '1' = '1"]
    ids = {v: client.create_run(exp, tags={R.SWEEP: v}).info.run_id for v in values}
    for value in values:
        found = R.search(client, exp, N.tag_is(R.SWEEP, value))
        assert [r.info.run_id for r in found] == [ids[value]], value
    with pytest.raises(ValueError, match="both kinds of quote"):
        N.tag_is(R.SWEEP, "it's \"both\"")


def test_a_finished_parent_run_is_resumed_running_and_found_by_its_storage(tracking, tmp_path):
    """A study's second start resumes its parent run (FINISHED back to RUNNING); another
    storage's study of the same name gets its own."""
    from aegis.study.runner import find_parent_runs, parent_run

    client, exp = tracking.client, tracking.experiment_id
    study = _study(tmp_path)
    first = parent_run(client, exp, study, "journal-a")
    R.end_run(client, first, R.FINISHED)
    assert parent_run(client, exp, study, "journal-a") == first
    assert client.get_run(first).info.status == R.RUNNING
    label = "postgresql://u:***@h/db"
    other = parent_run(client, exp, study, label)
    assert other != first
    assert [r.info.run_id for r in find_parent_runs(client, exp, "st", "journal-a")] == [first]
    tags = client.get_run(other).data.tags
    assert (tags[R.KIND], tags[N.STUDY], tags[N.STORAGE]) == ("study", "st", label)


# ==== Optuna storages ===========================================================================

class Storage(NamedTuple):
    kind: str
    url: str

    @property
    def journal(self) -> bool:
        return journal_path(self.url) is not None


@pytest.fixture
def postgres_url():
    """postgresql://ROLE:PASSWORD@HOST:PORT/DB: a fresh database owned by a fresh role with a
    password (the server trusts loopback, so the password is carried, not checked); both
    dropped after."""
    server = service("postgres")
    tag = uuid.uuid4().hex[:12]
    role, secret, name = f"aegis_role_{tag}", f"s3cret-{tag}", f"aegis_test_{tag}"
    _admin(server, f"CREATE ROLE {role} LOGIN PASSWORD '{secret}'")
    try:
        _admin(server, f"CREATE DATABASE {name} OWNER {role}")
        yield _with_database(server, name, role, secret)
    finally:
        _admin(server, f"DROP DATABASE IF EXISTS {name} WITH (FORCE)")
        _admin(server, f"DROP ROLE IF EXISTS {role}")


@pytest.fixture(params=["journal", "sqlite", "postgresql"])
def storage(request, tmp_path) -> Storage:
    if request.param == "journal":
        return Storage("journal", str(tmp_path / "optuna-journal.log"))
    if request.param == "sqlite":
        return Storage("sqlite", f"sqlite:///{tmp_path / 'optuna.db'}")
    return Storage("postgresql", request.getfixturevalue("postgres_url"))


def _study(tmp_path: Path, name: str = "st", kind: str = "constrained", overrides=()):
    """A study definition (the dataset is never read: nothing trains here)."""
    return load_study(study_file(tmp_path, tmp_path / "data.hdf5", name=name, kind=kind), overrides)


def test_a_study_round_trips_through_a_fresh_open_storage(storage, tmp_path):
    """What a resume, the report and the dashboard read back: every state, value, param,
    distribution, intermediate value, constraint and user attribute, exactly; counts() exact."""
    study = _study(tmp_path)
    created = open_optuna_study(study, open_storage(storage.url))
    complete = created.ask()
    alpha = complete.suggest_float("alpha", 0.5, 0.95)
    penalty = complete.suggest_int("penalty", 0, 12)
    worker = {"host": "node-1", "pid": 4242, "started": "boot/123"}
    complete.set_user_attr(WORKER_ATTR, worker)
    complete.set_user_attr("fr_per_seed", [0.75, 1.0])
    complete.set_constraint("fr", 0.5 - 0.875)
    complete.report(0.25, 5)
    created.tell(complete, 0.1 + 0.2)  # 0.30000000000000004: a float kept to the last bit
    pruned = created.ask()
    pruned.suggest_float("alpha", 0.5, 0.95)
    pruned.report(0.0, 5)
    created.tell(pruned, state=TrialState.PRUNED)
    failed = created.ask()
    failed.set_user_attr("aegis_error", "timed out after 60 s")
    created.tell(failed, state=TrialState.FAIL)
    running = created.ask()
    running.set_user_attr(RUNNER_ATTR, ProcessIdentity.current().as_record())
    created.enqueue_trial({"alpha": 0.6, "penalty": 3})  # WAITING: counted nowhere
    assert counts(created) == (2, 1, 1)

    opened = open_storage(storage.url)
    # RDB URLs get heartbeats; a journal file has none (its runners are all on this machine)
    assert has_heartbeat(opened) is (storage.kind != "journal")
    if has_heartbeat(opened):
        assert (opened.heartbeat_interval, opened.grace_period) == (60, 180)
    again = open_optuna_study(study, opened, create=False)
    assert counts(again) == (2, 1, 1)
    assert [(t.number, t.state) for t in again.trials] == [
        (0, TrialState.COMPLETE), (1, TrialState.PRUNED), (2, TrialState.FAIL),
        (3, TrialState.RUNNING), (4, TrialState.WAITING)]
    first = again.trials[0]
    assert first.value == 0.1 + 0.2
    assert first.params == {"alpha": alpha, "penalty": penalty}
    assert first.distributions == {"alpha": optuna.distributions.FloatDistribution(0.5, 0.95),
                                   "penalty": optuna.distributions.IntDistribution(0, 12)}
    assert first.intermediate_values == {5: 0.25} and first.constraints == {"fr": 0.5 - 0.875}
    assert first.user_attrs == {WORKER_ATTR: worker, "fr_per_seed": [0.75, 1.0]}
    # Optuna gives a PRUNED trial its last reported value, on every storage
    assert again.trials[1].intermediate_values == {5: 0.0} and again.trials[1].value == 0.0
    assert again.trials[2].user_attrs == {"aegis_error": "timed out after 60 s"}
    assert again.trials[3].user_attrs == {RUNNER_ATTR: ProcessIdentity.current().as_record()}
    assert again.trials[4].system_attrs["fixed_params"] == {"alpha": 0.6, "penalty": 3}
    assert again.directions == [optuna.study.StudyDirection.MAXIMIZE]
    assert again.metric_names == ["crr"]
    assert again.user_attrs == {
        OBJECTIVE_ATTR: {"kind": "constrained", "fr_threshold": 0.5, "budget": 2.0, "seeds": [0]},
        OVERRIDES_ATTR: []}


def test_a_stored_study_with_other_directions_or_overrides_is_a_config_error_naming_it(
        storage, tmp_path):
    open_optuna_study(_study(tmp_path, "st"), open_storage(storage.url))
    open_optuna_study(_study(tmp_path, "ov", overrides=["steps=6", "log_every=3"]),
                      open_storage(storage.url))
    refusals = [
        (_study(tmp_path, "st", kind="multi"), True,
         "study 'st' in the storage optimizes ['maximize'], the file asks ['maximize', 'maximize'] "
         "(objective.kind changed?); rename the study or use another storage"),
        (_study(tmp_path, "st", overrides=["steps=8"]), True,
         "study 'st' in the storage was started with overrides (none), this start gives steps=8: "
         "its trials would mix configs; give the same overrides, or rename the study"),
        (_study(tmp_path, "ov"), True,
         "study 'ov' in the storage was started with overrides steps=6 log_every=3, this start "
         "gives (none): its trials would mix configs; give the same overrides, or rename the "
         "study"),
        (_study(tmp_path, "gone"), False, "no study 'gone' in the storage"),
    ]
    for study, create, message in refusals:
        with pytest.raises(ConfigError) as err:
            open_optuna_study(study, open_storage(storage.url), create=create)
        assert str(err.value) == message
    # the refused starts changed nothing: the same two studies, as they were made
    summaries = optuna.get_all_study_summaries(open_storage(storage.url), include_best_trial=False)
    assert sorted((s.study_name, len(s.directions)) for s in summaries) == [("ov", 1), ("st", 1)]
    again = open_optuna_study(_study(tmp_path, "ov", overrides=["steps=6", "log_every=3"]),
                              open_storage(storage.url))
    assert again.user_attrs[OVERRIDES_ATTR] == ["steps=6", "log_every=3"]


def test_running_trials_of_dead_runners_are_failed_with_their_reason(storage, tmp_path, store):
    client, exp = store  # a SQLite MLflow store: the trials' runs end here (trackers: above)
    optuna_study = open_optuna_study(_study(tmp_path), open_storage(storage.url))
    me, dead = ProcessIdentity.current(), dead_identity()
    remote = ProcessIdentity("some-other-host", 1, "x").as_record()

    def running(owners: dict) -> tuple[int, str]:
        trial = optuna_study.ask()
        run_id = client.create_run(exp, tags={STATE_TAG: "RUNNING"}).info.run_id
        for key, value in {RUN_ATTR: run_id, **owners}.items():
            trial.set_user_attr(key, value)
        return trial.number, run_id

    trials = {
        "dead runner": running({RUNNER_ATTR: dead.as_record(), WORKER_ATTR: remote}),  # runner wins
        "dead worker": running({WORKER_ATTR: dead.as_record()}),  # an earlier aegis's record
        "this process": running({RUNNER_ATTR: me.as_record()}),  # not running it now
        "other host": running({RUNNER_ATTR: remote}),
        "no owner": running({}),  # its runner died between asking and its first write
    }
    why = {"dead runner": f"runner pid {dead.pid} on {dead.host} ended during the trial",
           "dead worker": f"worker pid {dead.pid} on {dead.host} ended during the trial",
           "this process": f"runner pid {me.pid} on {me.host} ended during the trial"}
    # No owner: only runners of this machine write a journal file, so its runner is gone; an RDB
    # may hold another host's runner that has yet to record itself, and its heartbeat decides.
    if storage.journal:
        why["no owner"] = "the trial's worker ended before it started training"

    failed = fail_stale_trials(optuna_study, client, storage.journal, me)
    assert failed == sorted(trials[what][0] for what in why)
    reopened = optuna.load_study(study_name="st", storage=open_storage(storage.url))
    assert {what: (reopened.trials[n].state, reopened.trials[n].user_attrs.get("aegis_error"))
            for what, (n, _) in trials.items()} == {
        what: (TrialState.FAIL, why[what]) if what in why else (TrialState.RUNNING, None)
        for what in trials}
    assert counts(reopened) == (0, len(trials) - len(why), len(why))
    runs = {what: client.get_run(run_id) for what, (_, run_id) in trials.items()}
    assert {what: (run.info.status, run.data.tags[STATE_TAG], run.data.tags.get(R.ERROR))
            for what, run in runs.items()} == {
        what: (R.FAILED, "FAIL", why[what]) if what in why else (R.RUNNING, "RUNNING", None)
        for what in trials}


def test_a_running_trial_whose_runner_is_alive_on_this_host_is_a_config_error(storage, tmp_path):
    proc = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        optuna_study = open_optuna_study(_study(tmp_path), open_storage(storage.url))
        optuna_study.ask().set_user_attr(RUNNER_ATTR, ProcessIdentity.of_pid(proc.pid).as_record())
        with pytest.raises(ConfigError) as err:
            fail_stale_trials(optuna_study, None, storage.journal)
        assert str(err.value) == (f"study 'st' is being run by pid {proc.pid} on this host "
                                  "(trial 0); wait for it or stop it first")
        (trial,) = optuna.load_study(study_name="st", storage=open_storage(storage.url)).trials
        assert trial.state == TrialState.RUNNING and "aegis_error" not in trial.user_attrs
    finally:
        proc.kill()
        proc.wait()


ASKER = """
import json, sys, time
from pathlib import Path
import optuna
from aegis.jobs.liveness import ProcessIdentity
from aegis.study.storage import open_storage
url, name, ready, go, asks = sys.argv[1], sys.argv[2], *map(Path, sys.argv[3:5]), int(sys.argv[5])
study = optuna.load_study(study_name=name, storage=open_storage(url))
ready.touch()
while not go.exists():
    time.sleep(0.002)
numbers = []
for i in range(asks):
    trial = study.ask()
    trial.set_user_attr("aegis_runner", ProcessIdentity.current().as_record())
    numbers.append(trial.number)
    if i < asks - 1:  # the last stays RUNNING, as a runner's held trial
        study.tell(trial, float(trial.number))
print(json.dumps(numbers))
"""


def test_two_processes_asking_at_once_get_distinct_trial_numbers_all_counted(storage, tmp_path):
    asks = 4
    open_optuna_study(_study(tmp_path), open_storage(storage.url))
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    procs = [subprocess.Popen([sys.executable, "-c", ASKER, storage.url, "st",
                               str(tmp_path / f"ready-{i}"), str(tmp_path / "go"), str(asks)],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
             for i in range(2)]
    deadline = time.monotonic() + 120
    while not all((tmp_path / f"ready-{i}").exists() for i in range(2)):
        assert time.monotonic() < deadline and all(p.poll() is None for p in procs), \
            [p.communicate()[1][-2000:] for p in procs]
        time.sleep(0.05)
    (tmp_path / "go").touch()  # both start asking at this moment
    outs = [p.communicate(timeout=120) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], [err[-2000:] for _, err in outs]
    numbers = [json.loads(out) for out, _ in outs]
    assert sorted(numbers[0] + numbers[1]) == list(range(2 * asks))  # distinct, none lost
    study = optuna.load_study(study_name="st", storage=open_storage(storage.url))
    assert counts(study) == (2 * (asks - 1), 2, 0)
    for proc, mine in zip(procs, numbers):
        for number in mine:  # each tell reached the trial its asker held
            trial = study.trials[number]
            assert trial.user_attrs[RUNNER_ATTR]["pid"] == proc.pid
            assert trial.value == (None if number == mine[-1] else float(number))


def test_a_trial_whose_heartbeat_stopped_is_retried_with_its_params_on_an_rdb_only(
        storage, tmp_path, store, monkeypatch):
    """A worker on another node died in trial 0: the runner's next ask fails it and, on an RDB,
    takes Optuna's retry of it, same params, as a fresh attempt. A journal file has no
    heartbeats: nothing tells, and the trial stays RUNNING."""
    import aegis.study.storage as S
    from aegis.jobs.display import ProgressDisplay
    from aegis.study.trials import HEARTBEAT_STALE, StudyTrials, TrialPlace

    monkeypatch.setattr(S, "HEARTBEAT_SECONDS", 1)  # open_storage's, so the grace passes in a test
    monkeypatch.setattr(S, "GRACE_SECONDS", 1)
    client, exp = store
    study = _study(tmp_path)
    opened = open_storage(storage.url)
    optuna_study = open_optuna_study(study, opened)
    stale = optuna_study.ask()
    alpha, penalty = stale.suggest_float("alpha", 0.5, 0.95), stale.suggest_int("penalty", 0, 12)
    dead_run = client.create_run(exp, tags={STATE_TAG: "RUNNING"}).info.run_id
    stale.set_user_attr(WORKER_ATTR, {"host": "node-gone", "pid": 1, "started": ""})
    stale.set_user_attr(RUN_ATTR, dead_run)
    if has_heartbeat(opened):
        opened.record_heartbeat(stale._trial_id)
        time.sleep(2.5)  # past the grace (the database's clock counts whole seconds)

    place = TrialPlace(tmp_path / "trials", exp, "parent", redact(storage.url), trials=2, workers=1)
    runner = StudyTrials(study, place, optuna_study, opened, client,
                         ProgressDisplay("st", 2, live=False))
    held = runner.next_work()
    trials = optuna.load_study(study_name="st", storage=open_storage(storage.url)).trials
    assert held.number == 1 and held.trial.params == trials[1].params
    assert trials[1].user_attrs == {RUNNER_ATTR: ProcessIdentity.current().as_record()}
    assert trials[0].user_attrs[RUN_ATTR] == dead_run  # the dead attempt keeps its record
    if storage.journal:
        assert [t.state for t in trials] == [TrialState.RUNNING, TrialState.RUNNING]
        assert "failed_trial" not in trials[1].system_attrs  # a fresh trial, newly sampled
        assert client.get_run(dead_run).info.status == R.RUNNING
    else:
        assert [t.state for t in trials] == [TrialState.FAIL, TrialState.RUNNING]
        assert trials[1].system_attrs["failed_trial"] == 0
        assert trials[1].params == {"alpha": alpha, "penalty": penalty}
        assert (held.configs[0].alpha, held.configs[0].penalty) == (alpha, penalty)
        run = client.get_run(dead_run)
        assert (run.info.status, run.data.tags[R.ERROR]) == (R.FAILED, HEARTBEAT_STALE)


def test_a_storage_that_cannot_be_opened_is_one_config_error_without_its_password(
        storage, tmp_path):
    if storage.kind == "journal":
        folder = tmp_path / "a-folder"
        folder.mkdir()
        cases = {str(folder): f"--storage: journal path '{folder.resolve()}' is not a file",
                 # neither an RDB URL nor a path: read as a journal, refused, its password hidden
                 "redis://u:pw-1@h:6379/0": "--storage: unsupported storage URL "
                 "'redis://u:***@h:6379/0'; give an RDB URL (postgresql://..., sqlite:///...) "
                 "or a journal file path"}
    elif storage.kind == "sqlite":
        url = f"sqlite:///{tmp_path}/no-such-folder/optuna.db"
        cases = {url: f"--storage: cannot open {url}: (sqlite3.OperationalError) unable to open "
                      "database file"}
    else:  # the real server, the fixture's role and password, a database that is not there
        url = storage.url.rpartition("/")[0] + "/no_such_database"
        assert password(url)
        cases = {url: f"--storage: cannot open {redact(url)}: "}
    for url, message in cases.items():
        with pytest.raises(ConfigError) as err:
            open_storage(url)
        text = str(err.value)
        assert text.startswith(message) and "\n" not in text
        if password(url):
            assert password(url) not in text and ":***@" in text
        if storage.kind == "postgresql":
            assert 'database "no_such_database" does not exist' in text  # the server's reason
