"""The sweep launcher end to end: real worker processes, a fresh SQLite store per test, and
injected faults (aegis.jobs.faults): crashes, segfaults, hangs, kill -9 and signals."""

from __future__ import annotations

import hashlib
import json
import math
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from aegis.config import make_config
from aegis.errors import ConfigError
from aegis.jobs.backend import JobState, WorkItem
from aegis.sweep.launcher import LaunchOptions, Outcome, run_sweep
from aegis.jobs.local import LocalBackend
from aegis.jobs.slurm import SlurmOptions
from aegis.sweep.sweepfile import load_sweep
from aegis.tracking import runs as R
from sweep_helpers import (CHEETAH, _store_template, alive, cheetah_dataset,  # noqa: F401
                           mlflow_uri, toy_sweep)

ROOT = Path(__file__).resolve().parent.parent
pytestmark = pytest.mark.timeout(240)


def client_of(uri):
    from aegis.tracking.store import open_store

    return open_store(uri)


def job_runs(uri, experiment):
    client = client_of(uri)
    exp = client.get_experiment_by_name(experiment)
    if exp is None:
        return client, []
    runs = client.search_runs([exp.experiment_id], "tags.\"aegis.kind\" = 'job'", max_results=1000)
    return client, runs


def by_key(runs):
    out = {}
    for run in runs:
        out.setdefault(run.data.tags[R.JOB_KEY], []).append(run)
    return out


def worker_pids(out: Path) -> list[int]:
    pids = []
    for log in out.glob("*/*/job.log"):
        pids += [int(p) for p in re.findall(r"aegis worker pid (\d+):", log.read_text())]
    return pids


def wait_for(predicate, timeout: float, what: str, interval: float = 0.2):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        value = predicate()
        if value:
            return value
        time.sleep(interval)
    raise AssertionError(f"timed out waiting for {what}")


def launch_cli(sweep: Path, out: Path, env_extra: dict[str, str]) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": str(ROOT), **env_extra}
    return subprocess.Popen([sys.executable, "-m", "aegis", "sweep", str(sweep), "--out", str(out),
                             "--no-progress"], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)


def equal_or_both_nan(a: float, b: float) -> bool:
    return a == pytest.approx(b, rel=1e-6) or (math.isnan(a) and math.isnan(b))


# ---- the smoke sweep --------------------------------------------------------------------------

@pytest.mark.slow
def test_smoke_sweep_two_workers_then_a_rerun_skips_everything(mlflow_uri, cheetah_dataset,
                                                               tmp_path, monkeypatch):
    monkeypatch.setenv("AEGIS_DATA_DIR", str(cheetah_dataset.parent))
    sweep = load_sweep(ROOT / "sweeps" / "smoke.toml")
    opts = LaunchOptions.from_sweep(sweep, out=tmp_path / "runs")
    report = run_sweep(sweep, opts, live=False)
    assert [o.outcome for o in report.outcomes] == [Outcome.FINISHED] * 4
    assert report.exit_code == 0

    client, runs = job_runs(mlflow_uri, "smoke")
    assert len(runs) == 4
    digest = hashlib.sha256(cheetah_dataset.read_bytes()).hexdigest()[:16]
    parent = client.get_run(report.parent_run_id)
    assert parent.info.status == R.FINISHED and parent.data.tags[R.KIND] == "sweep"
    assert parent.data.tags[R.SWEEP] == "smoke" and parent.info.run_name == "smoke"
    outcomes = {o.job.key: o for o in report.outcomes}
    for run in runs:
        tags, key = run.data.tags, run.info.run_name
        job = outcomes[key].job
        assert run.info.status == R.FINISHED
        assert tags[R.PARENT] == report.parent_run_id and tags[R.JOB_KEY] == key
        assert tags[R.DIGEST] == job.config.digest() and tags[R.TASK] == "HalfCheetahVel"
        assert tags[R.METHOD] == "aegis" and tags[R.SWEEP] == "smoke" and tags[R.KIND] == "job"
        assert re.fullmatch(r"[0-9a-f]{40}|unknown", tags[R.GIT_COMMIT]) and tags[R.HOST]
        assert run.data.params == {k: str(v) for k, v in job.config.to_dict().items()}
        # The metrics that came back as a value (result.json) are the run's latest values.
        result = outcomes[key].metrics
        assert outcomes[key].result["torch_threads"] == 1
        assert any(k.startswith("eval/fr/") for k in result) and "loss/q_f" in result
        assert set(result) <= set(run.data.metrics)
        assert all(equal_or_both_nan(run.data.metrics[k], v) for k, v in result.items())
        steps = [m.step for m in client.get_metric_history(run.info.run_id, "loss/q_f")]
        assert steps == [20, 40, 60, 80, 100]  # log_every = 20 in the smoke preset
        artifacts = {a.path for a in client.list_artifacts(run.info.run_id)}
        assert artifacts >= {"config.json", "job.log", "checkpoint.pt", "eval.csv",
                             "budgets.png", "metrics.json"}
        # The data it learned from, relayed from the worker's events as a dataset input.
        (logged,) = run.inputs.dataset_inputs
        assert (logged.dataset.name, logged.dataset.digest) == (cheetah_dataset.stem, digest)
        assert json.loads(logged.dataset.source) == {"uri": str(cheetah_dataset.resolve())}
        assert json.loads(logged.dataset.profile)["stats"]["transitions"] == 300
        assert {t.key: t.value for t in logged.tags} == {"mlflow.data.context": "training"}
        # each worker compiles into its own cache: a shared one races (worker.isolate_compile_cache)
        log = outcomes[key].log_path
        assert f"compile cache {log.parent.resolve() / '.inductor'}\n" in log.read_text()
    # Two workers: two jobs overlap in time, never three.
    spans = [(r.info.start_time, r.info.end_time) for r in runs]
    overlap = max(sum(s <= t < e for s, e in spans) for t, _ in spans)
    assert overlap == 2

    again = run_sweep(sweep, opts, live=False)
    assert [o.outcome for o in again.outcomes] == [Outcome.SKIPPED] * 4
    assert again.parent_run_id == "" and again.exit_code == 0
    assert {o.run_id for o in again.outcomes} == {r.info.run_id for r in runs}
    assert len(job_runs(mlflow_uri, "smoke")[1]) == 4


# ---- faults -------------------------------------------------------------------------------

def test_crashes_fail_their_jobs_the_others_finish_and_retries_make_new_runs(
        mlflow_uri, tmp_path, monkeypatch):
    monkeypatch.setenv("AEGIS_TEST_FAULT", "-s1:raise,-s2:segfault,-s3:raise-once")
    sweep = load_sweep(toy_sweep(tmp_path, "faults", seeds=(0, 1, 2, 3)))
    report = run_sweep(sweep, LaunchOptions.from_sweep(sweep, retries=1, out=tmp_path / "runs"),
                       live=False)
    got = {o.job.config.seed: o for o in report.outcomes}
    assert {s: (o.outcome, o.attempts) for s, o in got.items()} == {
        0: (Outcome.FINISHED, 1), 1: (Outcome.FAILED, 2), 2: (Outcome.FAILED, 2),
        3: (Outcome.FINISHED, 2)}
    assert "InjectedFault: injected fault" in got[1].error
    assert got[2].error.startswith("killed by signal SIGSEGV")
    assert got[1].log_path == tmp_path / "runs" / got[1].job.key / got[1].job.digest / "job.log"
    assert report.exit_code == 1

    client, runs = job_runs(mlflow_uri, "faults")
    runs = by_key(runs)
    statuses = {key: sorted(r.info.status for r in rs) for key, rs in runs.items()}
    assert statuses == {got[0].job.key: [R.FINISHED], got[1].job.key: [R.FAILED, R.FAILED],
                        got[2].job.key: [R.FAILED, R.FAILED], got[3].job.key: [R.FAILED, R.FINISHED]}
    failed = runs[got[2].job.key][0]
    assert failed.data.tags[R.ERROR].startswith("killed by signal SIGSEGV")
    assert "Segmentation fault" in failed.data.tags[R.NOTE]  # faulthandler's trace, in the log tail
    assert "job.log" in {a.path for a in client.list_artifacts(failed.info.run_id)}
    attempts = sorted((int(r.data.tags[R.ATTEMPT]), r.info.status) for r in runs[got[3].job.key])
    assert attempts == [(1, R.FAILED), (2, R.FINISHED)]
    assert client.get_run(report.parent_run_id).info.status == R.FAILED


def test_timeout_fails_a_hanging_job_and_ends_its_process(mlflow_uri, tmp_path, monkeypatch,
                                                          capsys):
    from aegis.cli import main

    monkeypatch.setenv("AEGIS_TEST_FAULT", "*:hang")
    sweep_file = toy_sweep(tmp_path, "hang", seeds=(0,))
    out = tmp_path / "runs"
    start = time.monotonic()
    code = main(["sweep", str(sweep_file), "--timeout", "8", "--out", str(out), "--no-progress"])
    assert time.monotonic() - start < 60
    assert code == 1
    (job,) = load_sweep(sweep_file).jobs
    log = out / job.key / job.digest / "job.log"
    captured = capsys.readouterr()
    assert "1 failed" in captured.out
    assert f"FAILED {job.key}: timed out after 8 s  log: {log}" in captured.err
    (run,) = job_runs(mlflow_uri, "hang")[1]
    assert run.info.status == R.FAILED and "timed out after 8 s" in run.data.tags[R.NOTE]
    assert not any(alive(p) for p in worker_pids(out))


def test_kill_9_of_the_launcher_then_a_rerun_finishes_the_rest(mlflow_uri, tmp_path):
    sweep_file = toy_sweep(tmp_path, "k9", seeds=(0, 1, 2))
    out = tmp_path / "runs"
    # Job s0 takes a minute; s1 finishes, then the launcher is killed with s0 (and s2) running.
    launcher = launch_cli(sweep_file, out, {"AEGIS_TEST_FAULT": "-s0:sleep=60"})
    try:
        def s1_finished():
            _, runs = job_runs(mlflow_uri, "k9")
            return any(r.info.run_name.endswith("-s1") and r.info.status == R.FINISHED for r in runs)

        wait_for(s1_finished, 90, "job s1 to finish")
        launcher.kill()
        launcher.wait()
    finally:
        if launcher.poll() is None:
            launcher.kill()
    pids = worker_pids(out)
    wait_for(lambda: not any(alive(p) for p in pids), 10, "the workers to die with the launcher")

    sweep = load_sweep(sweep_file)
    report = run_sweep(sweep, LaunchOptions.from_sweep(sweep, out=out), live=False)
    outcomes = {o.job.config.seed: o.outcome for o in report.outcomes}
    assert outcomes[0] == Outcome.FINISHED and outcomes[1] == Outcome.SKIPPED
    assert report.reaped and report.exit_code == 0
    _, runs = job_runs(mlflow_uri, "k9")
    finished = {key: [r for r in rs if r.info.status == R.FINISHED] for key, rs in by_key(runs).items()}
    assert {key: len(rs) for key, rs in finished.items()} == {j.key: 1 for j in sweep.jobs}
    assert all(r.info.status in (R.FINISHED, R.KILLED) for r in runs)
    s0 = [r for r in runs if r.info.run_name.endswith("-s0")]
    assert sorted(r.info.status for r in s0) == [R.FINISHED, R.KILLED]


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_a_signal_stops_the_workers_and_marks_runs_killed(mlflow_uri, tmp_path, sig):
    sweep_file = toy_sweep(tmp_path, "sig", seeds=(0, 1, 2))
    out = tmp_path / "runs"
    launcher = launch_cli(sweep_file, out, {"AEGIS_TEST_FAULT": "*:hang"})
    try:
        wait_for(lambda: len(worker_pids(out)) == 2, 60, "two workers to start")
        pids = worker_pids(out)
        launcher.send_signal(sig)
        output, _ = launcher.communicate(timeout=60)
    finally:
        if launcher.poll() is None:
            launcher.kill()
    assert launcher.returncode == 128 + sig
    assert "KILLED" in output
    assert not any(alive(p) for p in pids)
    client, runs = job_runs(mlflow_uri, "sig")
    assert len(runs) == 2 and {r.info.status for r in runs} == {R.KILLED}
    parent = client.get_run(runs[0].data.tags[R.PARENT])
    assert parent.info.status == R.KILLED


@pytest.mark.slow
def test_three_launchers_of_different_sweeps_started_together_on_a_fresh_store(tmp_path,
                                                                               monkeypatch):
    # Unguarded, two of three died here: "sqlite3.OperationalError: duplicate column name: step".
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)  # ./mlflow.db of their directory
    names = ("first", "second", "third")
    files = [toy_sweep(tmp_path, name, seeds=(0,), steps=10) for name in names]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    env.pop("MLFLOW_TRACKING_URI", None)
    launchers = [subprocess.Popen([sys.executable, "-m", "aegis", "sweep", str(f), "--no-progress"],
                                  cwd=tmp_path, env=env, stdout=subprocess.PIPE,
                                  stderr=subprocess.STDOUT, text=True) for f in files]
    try:
        outputs = [p.communicate(timeout=200)[0] for p in launchers]
    finally:
        for p in launchers:
            if p.poll() is None:
                p.kill()
    assert [p.returncode for p in launchers] == [0, 0, 0], [o[-800:] for o in outputs]
    assert not any("Traceback" in o for o in outputs)
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    client = client_of(uri)
    assert sorted(e.name for e in client.search_experiments()) == ["Default", *sorted(names)]
    for name in names:
        _, runs = job_runs(uri, name)
        assert [(r.info.run_name, r.info.status) for r in runs] == [
            ("toy-two-state-a0.9-n8-s0", R.FINISHED)]
    assert (tmp_path / "mlflow.db.lock").exists()


def test_eta_is_the_mean_job_time_of_the_work_left_shared_by_the_workers():
    from aegis.jobs.display import eta_seconds, format_duration

    assert eta_seconds([], [5.0], 3, 2) is None
    # mean 10 s; running jobs have 10 - 4 = 6 and 0 s left; 3 pending = 30 s; 2 workers.
    assert eta_seconds([8.0, 12.0], [4.0, 15.0], 3, 2) == pytest.approx((6 + 0 + 30) / 2)
    assert eta_seconds([10.0], [], 1, 4) == pytest.approx(10.0)  # one job cannot use 4 workers
    assert eta_seconds([10.0], [], 0, 2) == 0.0
    assert [format_duration(x) for x in (None, 59.6, 61, 3725)] == ["?", "1:00", "1:01", "1:02:05"]


# ---- the CLI, the lock, the backends ------------------------------------------------------------

def test_dry_run_lists_jobs_and_which_are_finished(mlflow_uri, tmp_path, capsys):
    from aegis.cli import main
    from aegis.tracking.store import ensure_experiment

    sweep_file = toy_sweep(tmp_path, "dry", seeds=(0, 1))
    sweep = load_sweep(sweep_file)
    client = client_of(mlflow_uri)
    exp = ensure_experiment(client, "dry")
    done = client.create_run(exp, tags={R.KIND: "job", R.DIGEST: sweep.jobs[1].digest}).info.run_id
    client.set_terminated(done, R.FINISHED)
    assert main(["sweep", str(sweep_file), "--dry-run"]) == 0
    out = capsys.readouterr().out
    assert f"skip (FINISHED run {done})" in out and "1 to run, 1 skipped as FINISHED" in out
    assert main(["sweep", str(sweep_file), "--dry-run", "--only", "seed=0"]) == 0
    assert "1 to run, 0 skipped" in capsys.readouterr().out
    assert main(["sweep", str(sweep_file), "--dry-run", "--experiment", "elsewhere"]) == 0
    assert "2 to run, 0 skipped" in capsys.readouterr().out
    assert len(client.search_runs([exp])) == 1  # a dry run records nothing
    assert client.get_experiment_by_name("elsewhere") is None


def test_a_finished_run_on_other_data_is_skipped_and_said_to_be(mlflow_uri, cheetah_dataset,
                                                                 tmp_path, monkeypatch, capsys):
    from aegis.cli import main
    from aegis.tracking.store import ensure_experiment
    from aegis.tracking.tracker import dataset_entity

    monkeypatch.setenv("AEGIS_DATA_DIR", str(cheetah_dataset.parent))
    sweep_file = tmp_path / "data.toml"
    sweep_file.write_text(f'name = "data"\n[base]\npreset = "smoke"\ntask = "{CHEETAH}"\n'
                          f'[axes]\nseed = [0, 1]\n')
    sweep = load_sweep(sweep_file)
    today = hashlib.sha256(cheetah_dataset.read_bytes()).hexdigest()[:16]
    client = client_of(mlflow_uri)
    exp = ensure_experiment(client, "data")
    runs = {}
    for job, digest in zip(sweep.jobs, (today, "0123456789abcdef")):
        runs[job.key] = client.create_run(exp, tags={R.KIND: "job", R.DIGEST: job.digest}).info.run_id
        client.log_inputs(runs[job.key], datasets=[dataset_entity(
            {"name": cheetah_dataset.stem, "digest": digest, "source": str(cheetah_dataset)})])
        client.set_terminated(runs[job.key], R.FINISHED)
    same, other = (j.key for j in sweep.jobs)

    assert main(["sweep", str(sweep_file), "--dry-run"]) == 0
    out = capsys.readouterr().out
    note = (f"on other data: its FINISHED run {runs[other]} learned from data with digest "
            f"0123456789abcdef; {cheetah_dataset} now has digest {today} (rebuilt or replaced)")
    assert out.count("on other data:") == 1 and note in out
    assert "0 to run, 2 skipped as FINISHED (1 of them on other data than today's" in out

    report = run_sweep(sweep, LaunchOptions.from_sweep(sweep, out=tmp_path / "runs"), live=False)
    assert [o.outcome for o in report.outcomes] == [Outcome.SKIPPED] * 2  # kept, not rerun
    assert list(report.data_changed) == [other] and same not in report.data_changed
    assert len(job_runs(mlflow_uri, "data")[1]) == 2


def test_dry_run_says_where_each_job_would_start(mlflow_uri, tmp_path, capsys):
    import torch

    from aegis.cli import main

    sweep_file = toy_sweep(tmp_path, "start", seeds=(0,), steps=30)
    report = run_sweep(load_sweep(sweep_file), LaunchOptions(out=tmp_path / "runs"), live=False)
    assert [o.outcome for o in report.outcomes] == [Outcome.FINISHED]
    short = report.outcomes[0].job
    short_dir = tmp_path / "runs" / short.key / short.digest
    longer = load_sweep(sweep_file, ["steps=60"]).jobs[0]
    long_dir = tmp_path / "runs" / longer.key / longer.digest

    def plan_line() -> str:
        assert main(["sweep", str(sweep_file), "steps=60", "--dry-run", "--out", str(tmp_path / "runs")]) == 0
        return next(line for line in capsys.readouterr().out.splitlines() if longer.digest in line)

    assert plan_line().endswith(f"run (trains on from step 30 of {short_dir})")
    # A shorter run that has not finished yet (running, or stopped) is named as such: training
    # on from it now would repeat the steps it is still to take.
    config = json.loads((short_dir / "config.json").read_text())
    (short_dir / "config.json").write_text(json.dumps({**config, "steps": 45}))
    assert plan_line().endswith(f"run (trains on from step 30 of {short_dir}, which has not "
                                "finished its 45 steps)")
    (short_dir / "config.json").write_text(json.dumps(config))
    # Its own checkpoint, once it has one, comes first.
    state = torch.load(short_dir / "checkpoint.pt", weights_only=True)
    long_dir.mkdir(parents=True)
    torch.save(state, long_dir / "checkpoint.pt")
    # A checkpoint of the 30-step config there is not this job's: the worker would refuse it.
    line = plan_line()
    assert "run (and fail: " in line and "holds a run of another config" in line
    state["config"]["steps"] = 60
    torch.save(state, long_dir / "checkpoint.pt")
    assert plan_line().endswith("run (resumes at step 30)")


def test_dry_run_on_a_fresh_directory_creates_no_store(tmp_path, monkeypatch, capsys):
    from aegis.cli import main

    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    monkeypatch.chdir(tmp_path)
    assert main(["sweep", str(toy_sweep(tmp_path, "fresh")), "--dry-run"]) == 0
    assert "2 to run" in capsys.readouterr().out
    assert not (tmp_path / "mlflow.db").exists() and not (tmp_path / "runs").exists()


def test_one_launcher_per_output_directory(mlflow_uri, tmp_path):
    import fcntl

    sweep = load_sweep(toy_sweep(tmp_path, "locked"))
    out = tmp_path / "runs"
    out.mkdir()
    with open(out / ".launcher.lock", "a") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        with pytest.raises(ConfigError, match=f"another launcher is running a sweep into '{out}'"):
            run_sweep(sweep, LaunchOptions.from_sweep(sweep, out=out), live=False)


def test_bad_options_are_errors(tmp_path):
    sweep = load_sweep(toy_sweep(tmp_path, "opts"))
    with pytest.raises(ConfigError, match="--workers must be >= 1, got 0"):
        LaunchOptions.from_sweep(sweep, workers=0)
    with pytest.raises(ConfigError, match="--timeout must be >= 0, got -1"):
        LaunchOptions.from_sweep(sweep, timeout=-1)
    assert LaunchOptions.from_sweep(sweep, workers=None).workers == 2  # the file's


def test_missing_dataset_is_one_error_before_any_job_starts(mlflow_uri, tmp_path):
    path = tmp_path / "nodata.toml"
    path.write_text(f'name = "nodata"\n[base]\npreset = "smoke"\ntask = "{CHEETAH}"\n'
                    f'dataset = "{tmp_path / "missing.hdf5"}"\n')
    sweep = load_sweep(path)
    from aegis.errors import DataError

    with pytest.raises(DataError, match="missing.hdf5' does not exist"):
        run_sweep(sweep, LaunchOptions.from_sweep(sweep, out=tmp_path / "runs"), live=False)
    assert not (tmp_path / "runs" / sweep.jobs[0].key).exists()


def test_editing_the_base_config_gives_the_job_a_new_directory(tmp_path):
    from aegis.sweep.launcher import job_dir_of

    first = load_sweep(toy_sweep(tmp_path, "edit", steps=30)).jobs[0]
    second = load_sweep(toy_sweep(tmp_path, "edit", steps=40)).jobs[0]
    assert first.key == second.key
    assert job_dir_of(tmp_path, first) == tmp_path / first.key / first.digest
    assert job_dir_of(tmp_path, first) != job_dir_of(tmp_path, second)


def test_overrides_run_their_jobs_and_a_rerun_with_the_same_overrides_skips_them(mlflow_uri,
                                                                                 tmp_path):
    path = toy_sweep(tmp_path, "ovr", seeds=(0,), steps=30)
    overrides = ["steps=20", "seed=0,1"]
    sweep = load_sweep(path, overrides)
    command = f"aegis sweep {path} steps=20 seed=0,1"
    opts = LaunchOptions.from_sweep(sweep, out=tmp_path / "runs", command=command)
    report = run_sweep(sweep, opts, live=False)
    assert [o.outcome for o in report.outcomes] == [Outcome.FINISHED] * 2
    client, runs = job_runs(mlflow_uri, "ovr")
    assert sorted((r.data.params["seed"], r.data.params["steps"]) for r in runs) == [
        ("0", "20"), ("1", "20")]
    assert {r.data.tags[R.DIGEST] for r in runs} == {j.digest for j in sweep.jobs}
    parent = client.get_run(report.parent_run_id).data.tags
    assert parent[R.OVERRIDES] == "steps=20 seed=0,1" and parent[R.COMMAND] == command
    assert R.OVERRIDES not in runs[0].data.tags  # the job runs carry their config, not the CLI

    again = run_sweep(load_sweep(path, overrides), opts, live=False)
    assert [o.outcome for o in again.outcomes] == [Outcome.SKIPPED] * 2
    assert again.parent_run_id == ""
    # Without the overrides the file's own job (30 steps) is another config: it runs.
    plain = run_sweep(load_sweep(path), LaunchOptions.from_sweep(load_sweep(path),
                                                                 out=tmp_path / "runs"), live=False)
    assert [o.outcome for o in plain.outcomes] == [Outcome.FINISHED]
    assert len(job_runs(mlflow_uri, "ovr")[1]) == 3


def fake_worker(tmp_path: Path, body: str) -> str:
    """A stand-in for `python` that runs a shell body instead of the worker."""
    path = tmp_path / "fake-python"
    path.write_text("#!/bin/sh\n" + body + "\n")
    path.chmod(0o755)
    return str(path)


def run_items(backend, items):
    handles = [backend.submit(item) for item in items]
    return [wait_for(lambda h=h: (s := backend.poll(h)).state.done and s, 30, "the job") for h in handles]


def test_local_backend_shares_gpus_round_robin_and_limits_threads(tmp_path):
    python = fake_worker(tmp_path, 'echo "gpu=[$CUDA_VISIBLE_DEVICES] omp=$OMP_NUM_THREADS"; sleep 0.5')
    backend = LocalBackend(gpus=(0, 1), python=python)
    items = [WorkItem(f"j{i}", tmp_path / f"j{i}", f"t{i}", threads=3) for i in range(3)]
    statuses = run_items(backend, items)
    assert [s.detail["gpu"] for s in statuses] == [0, 1, 0]
    logs = [item.log_path.read_text() for item in items]
    assert ["gpu=[0] omp=3" in logs[0], "gpu=[1] omp=3" in logs[1], "gpu=[0] omp=3" in logs[2]] == [True] * 3
    # No GPUs: the job sees none; threads 0: no limit is set.
    cpu = LocalBackend(python=python)
    (status,) = run_items(cpu, [WorkItem("c", tmp_path / "c", "t", threads=0)])
    assert "gpu=[] omp=\n" in (tmp_path / "c" / "job.log").read_text() and "gpu" not in status.detail


@pytest.mark.skipif(not Path("/proc/self/autogroup").exists(), reason="no autogroup scheduler here")
@pytest.mark.parametrize("nice,expected", [(7, "nice 7"), (0, "nice 0")])
def test_local_backend_gives_each_workers_session_the_launchers_niceness(tmp_path, nice, expected):
    # A worker runs in its own session: under autogroup its nice value alone would not rank it
    # against other sessions. The wait covers the moment between the worker's exec and the write.
    python = fake_worker(tmp_path, f'for i in $(seq 50); do grep -q "{expected}$" /proc/self/autogroup '
                                   '&& break; sleep 0.1; done; cat /proc/self/autogroup')
    item = WorkItem("j", tmp_path / "j", "t")
    run_items(LocalBackend(python=python, nice=nice), [item])
    line = item.log_path.read_text().strip().splitlines()[-1]
    assert line.endswith(expected) and line != Path("/proc/self/autogroup").read_text().strip()


def test_the_launchers_niceness_is_the_backends_default():
    assert LocalBackend().nice == os.getpriority(os.PRIO_PROCESS, 0)


@pytest.mark.parametrize("body,error,code", [
    ("exit 0", "exited without writing its result", 0),
    ("echo 'ValueError: bad thing' >&2; exit 1", "exited with code 1: ValueError: bad thing", 1),
    ("kill -9 $$", "killed by signal SIGKILL", -9),
])
def test_local_backend_failures_are_values(tmp_path, body, error, code):
    backend = LocalBackend(python=fake_worker(tmp_path, body))
    item = WorkItem("j", tmp_path / "j", "t")
    (status,) = run_items(backend, [item])
    assert status.state is JobState.FAILED
    assert status.failure.error == error and status.failure.exit_code == code
    assert status.failure.log_path == item.log_path


def test_local_backend_result_must_be_this_attempts(tmp_path):
    backend = LocalBackend(python=fake_worker(
        tmp_path, 'echo \'{"token": "old", "metrics": {}}\' > "$(dirname "$3")/result.json"'))
    (status,) = run_items(backend, [WorkItem("j", tmp_path / "j", "new")])
    assert status.state is JobState.FAILED  # a stale result.json of an earlier attempt
    backend = LocalBackend(python=fake_worker(
        tmp_path, 'echo \'{"token": "new", "metrics": {"x": 1}}\' > "$(dirname "$3")/result.json"'))
    (status,) = run_items(backend, [WorkItem("j", tmp_path / "j", "new")])
    assert status.state is JobState.SUCCEEDED and status.result["metrics"] == {"x": 1}


def test_cancel_stops_the_job_and_what_it_started(tmp_path):
    backend = LocalBackend(python=fake_worker(tmp_path, "sleep 300 & echo child=$!; sleep 300"),
                           grace_seconds=1)
    item = WorkItem("j", tmp_path / "j", "t")
    handle = backend.submit(item)
    child = int(wait_for(lambda: re.search(r"child=(\d+)", item.log_path.read_text()), 10,
                         "the child").group(1))
    backend.cancel(handle)
    assert backend.poll(handle).state is JobState.CANCELLED
    wait_for(lambda: not alive(child), 5, "the job's own child to stop")


# ---- Slurm through submitit -------------------------------------------------------------------

def test_slurm_parameters_map_from_the_sweep_file():
    from aegis.jobs.slurm import slurm_parameters

    assert slurm_parameters(SlurmOptions(partition="gpu", time=30, gpus=1, cpus=4), threads=2) == {
        "slurm_partition": "gpu", "timeout_min": 30, "gpus_per_node": 1, "cpus_per_task": 4,
        "nodes": 1, "tasks_per_node": 1}
    assert slurm_parameters(SlurmOptions(cpus=1), threads=2)["cpus_per_task"] == 2
    assert "slurm_partition" not in slurm_parameters(SlurmOptions())


def test_slurm_backend_submits_an_sbatch_script_with_those_parameters(tmp_path, monkeypatch):
    from aegis.jobs.slurm import SlurmBackend

    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    (bin_dir / "srun").write_text("#!/bin/sh\nexit 0\n")
    (bin_dir / "sbatch").write_text(f'#!/bin/sh\ncat "$@" > {tmp_path}/sbatch.txt\n'
                                    'echo "Submitted batch job 4242"\n')
    for f in bin_dir.iterdir():
        f.chmod(0o755)
    monkeypatch.setenv("PATH", f"{bin_dir}{os.pathsep}{os.environ['PATH']}")
    backend = SlurmBackend(tmp_path / "submitit", SlurmOptions(partition="gpu", time=30, gpus=1,
                                                               cpus=4), cluster="slurm")
    handle = backend.submit(WorkItem("HalfCheetahVel-a0.9-n8-s0", tmp_path / "job", "t"))
    script = (tmp_path / "sbatch.txt").read_text()
    for line in ("#SBATCH --partition=gpu", "#SBATCH --time=30", "#SBATCH --gpus-per-node=1",
                 "#SBATCH --cpus-per-task=4", "#SBATCH --job-name=HalfCheetahVel-a0.9-n8-s0"):
        assert line in script
    assert handle.job.job_id == "4242"


def test_slurm_backend_runs_a_sweep_through_submitits_local_executor(mlflow_uri, tmp_path,
                                                                    monkeypatch):
    from aegis.jobs.slurm import SlurmBackend

    monkeypatch.setenv("PYTHONPATH", str(ROOT))  # submitit's process imports this aegis

    sweep = load_sweep(toy_sweep(tmp_path, "slurm-local", seeds=(0,)))
    opts = LaunchOptions.from_sweep(sweep, out=tmp_path / "runs")
    backend = SlurmBackend(tmp_path / "submitit", SlurmOptions(time=5), cluster="local")
    report = run_sweep(sweep, opts, backend=backend, live=False)
    (outcome,) = report.outcomes
    assert outcome.outcome == Outcome.FINISHED, outcome.error
    assert "loss/q_f" in outcome.metrics and outcome.result["torch_threads"] == 1
    (run,) = job_runs(mlflow_uri, "slurm-local")[1]
    assert run.info.status == R.FINISHED and "loss/q_f" in run.data.metrics
    log = outcome.log_path.read_text()
    assert "aegis worker pid" in log and "(submitit)" in log  # the job's output, in job.log
    assert f"compile cache {outcome.log_path.parent.resolve() / '.inductor'}\n" in log


def test_slurm_failures_come_back_as_values(tmp_path, monkeypatch):
    from aegis.jobs.slurm import SlurmBackend
    from aegis.sweep.worker import JobSpec

    job_dir = tmp_path / "job"
    job_dir.mkdir()
    cfg = make_config("toy", task="toy-two-state", steps=5)
    JobSpec("j-s0", cfg.to_dict(), "t", threads=1).write(job_dir / "job.json")
    monkeypatch.setenv("AEGIS_TEST_FAULT", "*:raise")
    monkeypatch.setenv("PYTHONPATH", str(ROOT))
    backend = SlurmBackend(tmp_path / "submitit", SlurmOptions(time=5), cluster="local")
    handle = backend.submit(WorkItem("j-s0", job_dir, "t"))
    status = wait_for(lambda: (s := backend.poll(handle)).state.done and s, 120, "the job")
    assert status.state is JobState.FAILED
    assert "InjectedFault: injected fault" in status.failure.error
    assert "InjectedFault" in (job_dir / "job.log").read_text()
    shutil.rmtree(tmp_path / "submitit", ignore_errors=True)


def test_a_second_worker_in_the_same_job_directory_fails_at_once(tmp_path):
    import fcntl

    from aegis.sweep.worker import JobSpec, run_spec

    job_dir = tmp_path / "job"
    job_dir.mkdir()
    JobSpec("j", make_config("toy", task="toy-two-state", steps=5).to_dict(), "t").write(
        job_dir / "job.json")
    with open(job_dir / ".worker.lock", "a+") as held:
        fcntl.flock(held, fcntl.LOCK_EX)
        held.write("12345\n")
        held.flush()
        with pytest.raises(RuntimeError, match=f"{job_dir} is in use by another worker \\(pid 12345\\)"):
            run_spec(job_dir / "job.json")
    assert not (job_dir / "checkpoint.pt").exists()


def test_a_launcher_error_still_stops_the_workers_and_records_them_killed(mlflow_uri, tmp_path):
    class Breaks(LocalBackend):
        polls = 0

        def poll(self, handle):
            Breaks.polls += 1
            if Breaks.polls == 3:
                raise RuntimeError("lost the cluster")
            return super().poll(handle)

    backend = Breaks(python=fake_worker(tmp_path, 'echo "aegis worker pid $$:"; exec sleep 300'),
                     grace_seconds=1)
    sweep = load_sweep(toy_sweep(tmp_path, "breaks", seeds=(0,)))
    opts = LaunchOptions.from_sweep(sweep, out=tmp_path / "runs", threads=3)
    with pytest.raises(RuntimeError, match="lost the cluster"):
        run_sweep(sweep, opts, backend=backend, live=False)
    (pid,) = worker_pids(tmp_path / "runs")
    assert not alive(pid)
    client, (run,) = job_runs(mlflow_uri, "breaks")
    assert run.info.status == R.KILLED and run.data.tags[R.ERROR] == "the launcher failed"
    assert client.get_run(run.data.tags[R.PARENT]).info.status == R.KILLED
    assert run.data.tags[R.THREADS] == "3"  # what aegis report's CPU-hours count


def test_a_finished_run_at_another_precision_than_auto_takes_here_is_named(mlflow_uri, tmp_path, capsys):
    # precision = "auto" is one digest everywhere: an fp32 run from an AVX2 machine is skipped on
    # one where auto takes bf16, and the dry run says so; an fp32 job asked for by name is not named.
    from aegis.cli import main
    from aegis.sweep.datacheck import precision_changes
    from aegis.tracking.store import ensure_experiment

    sweep_file = tmp_path / "prec.toml"
    sweep_file.write_text('name = "prec"\n[base]\npreset = "smoke"\ntask = "toy-random-mdp"\n'
                          'precision = "auto"\n[axes]\nseed = [0, 1]\n')
    sweep = load_sweep(sweep_file)
    client = client_of(mlflow_uri)
    exp = ensure_experiment(client, "prec")
    ids = []
    for job, bf16 in zip(sweep.jobs, (0.0, 1.0)):
        rid = client.create_run(exp, tags={R.KIND: "job", R.DIGEST: job.digest}).info.run_id
        client.log_metric(rid, "train/bf16", bf16)
        client.set_terminated(rid, R.FINISHED)
        ids.append(rid)
    done = R.finished_job_runs(client, exp)
    fp32_job, bf16_job = (j.key for j in sweep.jobs)
    here = precision_changes(sweep.jobs, done, "cpu", frozenset({"avx2"}))
    assert list(here) == [bf16_job]
    assert here[bf16_job].startswith(f"its FINISHED run {ids[1]} trained in bf16; here precision = 'auto': fp32")
    there = precision_changes(sweep.jobs, done, "cpu", frozenset({"avx512_bf16"}))
    assert list(there) == [fp32_job] and there[fp32_job].startswith(f"its FINISHED run {ids[0]} trained in fp32; here precision = 'auto': bf16")
    fixed = load_sweep(sweep_file, overrides=["precision=fp32"])
    assert precision_changes(fixed.jobs, R.finished_job_runs(client, exp), "cpu", frozenset({"avx2"})) == {}
    assert main(["sweep", str(sweep_file), "--dry-run"]) == 0
    assert capsys.readouterr().out.count("at another precision: its FINISHED run") == 1
