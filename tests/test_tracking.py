"""MLflow tracking: the URI rules, batching, params as strings, the events file, a launcher's
identity, and the workers that never import mlflow. What every store must keep (the relayed run,
finished jobs, reaping, a failed run's error): test_store_contract."""

from __future__ import annotations

import json
import math
import os
import socket
import subprocess
import sys
import time

import pytest

from aegis.config import make_config
from aegis.jobs.events import EventTail, EventWriter
from aegis.jobs.liveness import ProcessIdentity
from aegis.tracking import runs as R
from aegis.tracking.store import tracking_uri
from aegis.tracking.tracker import MlflowTracker
from sweep_helpers import (CHEETAH, _store_template, cheetah_dataset, dead_identity,  # noqa: F401
                           mlflow_uri, store)


def test_tracking_uri_follows_mlflow_rules(tmp_path, monkeypatch):
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    assert tracking_uri(tmp_path) == f"sqlite:///{tmp_path.resolve() / 'mlflow.db'}"
    monkeypatch.chdir(tmp_path)
    assert tracking_uri() == f"sqlite:///{tmp_path.resolve() / 'mlflow.db'}"
    monkeypatch.setenv("MLFLOW_TRACKING_URI", "sqlite:///sub/x.db")
    assert tracking_uri() == f"sqlite:///{tmp_path.resolve() / 'sub' / 'x.db'}"
    monkeypatch.setenv("MLFLOW_TRACKING_URI", "sqlite:////abs/x.db")
    assert tracking_uri() == "sqlite:////abs/x.db"
    monkeypatch.setenv("MLFLOW_TRACKING_URI", "http://mlflow:5000")
    assert tracking_uri() == "http://mlflow:5000"
    monkeypatch.setenv("MLFLOW_TRACKING_URI", "postgresql://u@h/db")
    assert tracking_uri() == "postgresql://u@h/db"
    monkeypatch.setenv("MLFLOW_TRACKING_URI", "mlruns")
    assert tracking_uri() == str(tmp_path.resolve() / "mlruns")


class FakeClient:
    def __init__(self):
        self.batches = []

    def log_batch(self, run_id, metrics=(), params=(), tags=()):
        self.batches.append((list(metrics), list(params), list(tags)))


def test_metrics_are_batched_by_calls_and_by_time():
    client, now = FakeClient(), [0.0]
    t = MlflowTracker(client, "r", flush_every=3, flush_seconds=10.0, clock=lambda: now[0])
    for step in range(1, 8):
        t.log_metrics({"a": step, "b": -step}, step)
    assert len(client.batches) == 2  # after calls 3 and 6
    assert [(m.key, m.value, m.step) for m in client.batches[0][0]] == [
        ("a", 1.0, 1), ("b", -1.0, 1), ("a", 2.0, 2), ("b", -2.0, 2), ("a", 3.0, 3), ("b", -3.0, 3)]
    now[0] = 10.5  # the 8th call comes after flush_seconds
    t.log_metrics({"a": 8}, 8)
    assert len(client.batches) == 3 and [m.step for m in client.batches[2][0]] == [7, 7, 8]
    t.log_metrics({"a": 9}, 9)
    t.flush_if_due()
    assert len(client.batches) == 3  # 1 call and 0 s since the last flush: not yet
    now[0] = 21.0
    t.flush_if_due()  # a quiet caller's buffered values go out once flush_seconds pass
    assert len(client.batches) == 4 and client.batches[3][0][0].value == 9.0
    t.log_metrics({"a": 10}, 10)
    t.close()
    assert len(client.batches) == 5 and client.batches[4][0][0].value == 10.0
    t.close()
    assert len(client.batches) == 5  # nothing left to send


def test_a_large_flush_is_split_at_mlflows_limit():
    client = FakeClient()
    t = MlflowTracker(client, "r", flush_every=1000)
    t.log_metrics({f"m{i}": i for i in range(2500)}, 1)
    t.flush()
    assert [len(b[0]) for b in client.batches] == [1000, 1000, 500]


def test_params_are_strings_and_sent_once():
    client = FakeClient()
    t = MlflowTracker(client, "r")
    cfg = make_config("smoke", eval_budgets=[1.0, 2.0])
    t.log_params(cfg.to_dict())
    params = {p.key: p.value for p in client.batches[0][1]}
    assert params["eval_budgets"] == "[1.0, 2.0]" and params["alpha"] == "0.9"
    assert params["train_actor"] == "True" and len(params) == len(cfg.to_dict())
    t.log_params(cfg.to_dict())
    assert len(client.batches) == 1  # same values: not sent again


def test_run_job_through_the_mlflow_tracker(store, tmp_path):
    """The Tracker run_job gets: every param, the metric history, NaN kept, artifacts logged."""
    from aegis.run import run_job

    client, exp = store
    run_id = client.create_run(exp).info.run_id
    cfg = make_config("toy", task="toy-two-state", steps=40, log_every=10, critic_batch_size=32)
    with MlflowTracker(client, run_id, flush_every=2) as tracker:
        result = run_job(cfg, tmp_path / "job", tracker=tracker)
        tracker.log_metrics({"eval/crr/2.0": float("nan")}, 40)
    run = client.get_run(run_id)
    assert run.data.params == {k: str(v) for k, v in cfg.to_dict().items()}
    for key, value in result.metrics.items():
        assert run.data.metrics[key] == pytest.approx(value, rel=1e-6)
    assert math.isnan(run.data.metrics["eval/crr/2.0"])
    history = client.get_metric_history(run_id, "loss/q_f")
    assert [m.step for m in history] == [10, 20, 30, 40]
    assert {a.path for a in client.list_artifacts(run_id)} >= {"config.json", "metrics.json",
                                                               "checkpoint.pt"}
    (logged,) = run.inputs.dataset_inputs  # the toy task's sampled data, as a dataset input
    assert logged.dataset.name == "toy-two-state-sampled" and logged.dataset.source_type == "code"
    assert {t.key: t.value for t in logged.tags} == {"mlflow.data.context": "training"}


def test_dataset_input_names_the_file_its_bytes_and_its_card(cheetah_dataset):
    import hashlib

    from aegis.run import dataset_input, load_task_data

    cfg = make_config("smoke", task=CHEETAH, dataset=str(cheetah_dataset))
    record = dataset_input(cfg, load_task_data(cfg))
    assert record["name"] == cheetah_dataset.stem and record["source_type"] == "local"
    assert record["source"] == str(cheetah_dataset.resolve())
    assert record["digest"] == hashlib.sha256(cheetah_dataset.read_bytes()).hexdigest()[:16]
    assert record["summary"]["task"] == CHEETAH  # the card's provenance
    assert record["summary"]["stats"]["transitions"] == 300 and record["summary"]["stats"]["episodes"] == 3
    toy = make_config("toy", task="toy-two-state")
    seeds = {dataset_input(c, load_task_data(c))["digest"] for c in (toy, toy.replace(seed=1))}
    assert len(seeds) == 2  # another seed samples other data


def test_events_round_trip_keeps_nan_and_waits_for_whole_lines(tmp_path):
    path = tmp_path / "events.jsonl"
    tail = EventTail(path)
    assert tail.read() == []  # no file yet
    with EventWriter(path) as w:
        w.log_params({"eval_budgets": (1.0, 2.0), "alpha": 0.9})
        w.log_metrics({"eval/crr/2.0": float("nan"), "x": 1}, 7)
        w.log_artifact(str(tmp_path / "a.csv"))
    events = tail.read()
    assert [e["kind"] for e in events] == ["params", "metrics", "artifact"]
    assert events[0]["params"] == {"eval_budgets": [1.0, 2.0], "alpha": 0.9}
    assert math.isnan(events[1]["metrics"]["eval/crr/2.0"]) and events[1]["step"] == 7
    assert events[2]["path"] == str((tmp_path / "a.csv").resolve())
    with open(path, "a") as f:
        f.write('{"kind": "metrics", "step": 8, "met')  # a writer caught mid-line
    assert tail.read() == []
    with open(path, "a") as f:
        f.write('rics": {"y": 2.0}}\n')
    assert tail.read() == [{"kind": "metrics", "step": 8, "metrics": {"y": 2.0}}]


def test_process_identity_tells_a_recycled_pid_from_the_launcher():
    me = ProcessIdentity.current()
    assert me.is_alive() is True
    assert ProcessIdentity(me.host, me.pid, me.started + "0").is_alive() is False
    assert dead_identity().is_alive() is False
    assert ProcessIdentity("some-other-host", me.pid, me.started).is_alive() is None


def test_the_trainer_and_the_sweep_worker_never_import_mlflow():
    code = ("import sys, aegis.run, aegis.learner.trainer, aegis.sweep.worker, aegis.jobs.events; "
            "print('mlflow' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         env={**os.environ, "PYTHONPATH": os.getcwd()})
    assert out.stdout.strip() == "False"


def test_a_sweep_worker_runs_a_whole_job_with_mlflow_unimportable(tmp_path):
    """Not only at import: a worker process trains, evaluates and reports a job (metrics, its
    dataset, artifacts, result.json) while any import of mlflow would fail."""
    from aegis.sweep.worker import JobSpec

    blocked = tmp_path / "blocked" / "mlflow"
    blocked.mkdir(parents=True)
    (blocked / "__init__.py").write_text("raise ImportError('mlflow is blocked in this worker')\n")
    job_dir = tmp_path / "job"
    job_dir.mkdir()
    cfg = make_config("toy", task="toy-two-state", steps=20, log_every=10, critic_batch_size=32)
    JobSpec("toy-job", cfg.to_dict(), "token-1").write(job_dir / "job.json")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(tmp_path / "blocked"), os.getcwd()])}
    out = subprocess.run([sys.executable, "-m", "aegis.sweep.worker", str(job_dir / "job.json")],
                         capture_output=True, text=True, env=env, timeout=120)
    assert out.returncode == 0, out.stdout + out.stderr
    result = json.loads((job_dir / "result.json").read_text())
    assert result["token"] == "token-1" and "loss/q_f" in result["metrics"]
    kinds = [event["kind"] for event in EventTail(job_dir / "events.jsonl").read()]
    assert {"params", "dataset", "metrics", "artifact"} <= set(kinds)
    blocked_check = subprocess.run([sys.executable, "-c", "import mlflow"], env=env,
                                   capture_output=True, text=True)
    assert "mlflow is blocked" in blocked_check.stderr  # the block was real


def test_a_sweep_job_and_a_trial_run_with_mlflow_unimportable_in_their_workers(
        tmp_path, mlflow_uri, cheetah_dataset, monkeypatch):
    """Through the launcher and the study runner, as users run them: the parent (this process)
    holds mlflow, every worker process gets a PYTHONPATH whose `mlflow` raises on import. The job
    and the trial finish, and their metrics reach MLflow through the parent."""
    from aegis.sweep.launcher import LaunchOptions, Outcome, run_sweep
    from aegis.sweep.sweepfile import load_sweep
    from aegis.study.runner import StudyOptions, run_study
    from aegis.study.studyfile import load_study
    from sweep_helpers import toy_sweep
    from test_study import study_file

    blocked = tmp_path / "blocked" / "mlflow"
    blocked.mkdir(parents=True)
    (blocked / "__init__.py").write_text("raise ImportError('mlflow is blocked in this worker')\n")
    monkeypatch.setenv("PYTHONPATH", str(blocked.parent))  # the workers inherit it
    sweep = load_sweep(toy_sweep(tmp_path, "blocked", seeds=(0,)))
    report = run_sweep(sweep, LaunchOptions.from_sweep(sweep, out=tmp_path / "runs"), live=False)
    assert [o.outcome for o in report.outcomes] == [Outcome.FINISHED], report.outcomes[0].error
    study = run_study(load_study(study_file(tmp_path, cheetah_dataset, name="bl", trials=1)),
                      StudyOptions(workers=1), live=False)
    assert study.done == 1 and not study.worker_errors
    from aegis.tracking.store import open_store

    store = open_store(mlflow_uri)
    runs = {r.data.tags[R.KIND]: r for e in store.search_experiments()
            for r in store.search_runs([e.experiment_id])}
    assert "loss/q_f" in runs["job"].data.metrics and "objective/fr" in runs["trial"].data.metrics
    logs = [p.read_text() for p in (tmp_path / "runs").rglob("job.log")]
    assert len(logs) == 2 and not any("mlflow is blocked" in log for log in logs)
    env = {**os.environ, "PYTHONPATH": str(blocked.parent)}
    check = subprocess.run([sys.executable, "-c", "import mlflow"], env=env, capture_output=True,
                           text=True)
    assert "mlflow is blocked" in check.stderr  # the block was real


def test_three_processes_opening_a_fresh_sqlite_store_at_once_all_succeed(tmp_path):
    # Unguarded, MLflow's schema migration raced itself here: "duplicate column name: step".
    db = tmp_path / "fresh" / "mlflow.db"
    start = time.time() + 3  # each process waits for the same moment before opening the store
    code = ("import sys, time; from aegis.tracking.store import open_store; "
            f"time.sleep(max(0.0, {start} - time.time())); "
            f"c = open_store('sqlite:///{db}'); print(len(c.search_experiments()))")
    procs = [subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for _ in range(3)]
    outs = [p.communicate(timeout=300) for p in procs]
    assert [p.returncode for p in procs] == [0, 0, 0], [err[-500:] for _, err in outs]
    assert [out.strip() for out, _ in outs] == ["1", "1", "1"]  # the Default experiment
    assert (tmp_path / "fresh" / "mlflow.db.lock").exists()


def test_a_tracking_server_that_does_not_answer_is_one_error_at_once(tmp_path, monkeypatch, capsys):
    # MLflow's client retries a refused connection with backoff: `aegis sweep --dry-run` sat
    # silent for over two minutes before the writers checked the server as the readers do.
    from aegis.cli import main
    from aegis.errors import DataError
    from aegis.tracking.store import open_store

    with socket.socket() as s:  # a port nothing listens on
        s.bind(("127.0.0.1", 0))
        url = f"http://127.0.0.1:{s.getsockname()[1]}"
    start = time.monotonic()
    with pytest.raises(DataError, match=f"cannot reach the MLflow server {url}: .*refused"):
        open_store(url)
    monkeypatch.setenv("MLFLOW_TRACKING_URI", url)
    monkeypatch.chdir(tmp_path)
    sweep = tmp_path / "s.toml"
    sweep.write_text('name = "s"\n[base]\npreset = "toy"\ntask = "toy-two-state"\n')
    assert main(["sweep", str(sweep), "--dry-run"]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"aegis sweep: error: cannot reach the MLflow server {url}: ")
    assert time.monotonic() - start < 30
