"""Sweeps on a real Slurm cluster (`infra/ci/slurm.sh start`; skipped without one, failed under
AEGIS_REQUIRE_SERVICES): `aegis sweep --backend slurm` of the smoke sweep, and the launcher itself
as a batch job through `infra/slurm/launch-sweep.sbatch`. Each in its own MLflow store.
The backend's own cases (cancel, time limit, node failure) are in test_backend_contract.py."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from aegis.tracking import runs as R
from sweep_helpers import cheetah_dataset  # noqa: F401
from tests.services import sacct_jobs, service

ROOT = Path(__file__).resolve().parent.parent
SMOKE_KEYS = {f"HalfCheetahVel-a{a}-n8-s{s}" for a in (0.5, 0.9) for s in (0, 1)}


@pytest.fixture
def cluster_env(request, tmp_path):
    """The environment of a user on the cluster: SLURM_CONF, the data, a fresh store in tmp_path."""
    service("slurm")  # before the data is made: a skip costs nothing
    data = request.getfixturevalue("cheetah_dataset")
    return {**os.environ, "AEGIS_DATA_DIR": str(data.parent),
            "MLFLOW_TRACKING_URI": f"sqlite:///{tmp_path / 'mlflow.db'}", "PYTHONUNBUFFERED": "1"}


def _job_runs(uri: str, experiment: str):
    from aegis.tracking.store import open_store

    client = open_store(uri)
    exp = client.get_experiment_by_name(experiment)
    assert exp is not None, f"no experiment {experiment!r} in {uri}"
    runs = client.search_runs([exp.experiment_id], "tags.\"aegis.kind\" = 'job'", max_results=100)
    return client, runs


def _slurm_jobs(runs: Path, *job_ids: str) -> dict[str, list[str]]:
    """Job name -> the states of `job_ids` and of the Slurm jobs submitit submitted from under
    `runs` (its .submitit/ files are named by job id), once ended. Selected by id, not by start
    time: a previous test's jobs of the same names can end in the second this one starts."""
    ids = [p.name.split("_")[0] for p in runs.rglob(".submitit/*_submission.sh")] + list(job_ids)
    jobs: dict[str, list[str]] = {}
    for name, state in sacct_jobs("-j", ",".join(ids)):
        jobs.setdefault(name, []).append(state)
    return jobs


@pytest.mark.slow  # 4 smoke jobs, 2 at a time on the node's 2 CPUs: ~40-100 s
def test_smoke_sweep_runs_every_job_as_a_slurm_job(cluster_env, tmp_path):
    res = subprocess.run([sys.executable, "-m", "aegis", "sweep", str(ROOT / "sweeps/smoke.toml"),
                          "--backend", "slurm", "--no-progress", "--out", str(tmp_path / "runs")],
                         cwd=tmp_path, env=cluster_env, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stdout + res.stderr
    assert "sweep smoke: 4 finished, 0 skipped (already FINISHED), 0 failed, 0 killed" in res.stdout

    client, runs = _job_runs(cluster_env["MLFLOW_TRACKING_URI"], "smoke")
    assert {r.info.run_name for r in runs} == SMOKE_KEYS
    assert {r.info.status for r in runs} == {R.FINISHED}
    parent = client.get_run(runs[0].data.tags[R.PARENT])
    assert parent.info.status == R.FINISHED
    for run in runs:
        assert "eval/fr/2.0" in run.data.metrics  # the job's result came back through Slurm
        (log,) = (tmp_path / "runs" / run.info.run_name).glob("*/job.log")
        assert "(submitit)" in log.read_text()  # run by submitit on the node
    # one Slurm job per sweep job, each COMPLETED in Slurm's accounting
    slurm = _slurm_jobs(tmp_path / "runs")
    assert {k: slurm.get(k) for k in SMOKE_KEYS} == {k: ["COMPLETED"] for k in SMOKE_KEYS}
    assert len(list((tmp_path / "runs/.submitit").glob("*_submission.sh"))) == 4


@pytest.mark.slow  # the launcher holds a CPU: 2 smoke jobs one after the other, ~60-140 s
def test_launch_sweep_sbatch_runs_the_launcher_as_a_batch_job(cluster_env, tmp_path):
    # The launcher takes one of the node's CPUs, so one job runs at a time: two jobs (seed=0).
    env = cluster_env | {"AEGIS_VENV": str(Path(sys.executable).parent.parent)}
    del env["MLFLOW_TRACKING_URI"]  # the sbatch file's default: mlflow.db in the submit directory
    res = subprocess.run(["sbatch", "--parsable", "--wait", str(ROOT / "infra/slurm/launch-sweep.sbatch"),
                          str(ROOT / "sweeps/smoke.toml"), "seed=0"],
                         cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
    job_id = res.stdout.strip().split(";")[0]
    log = tmp_path / f"aegis-sweep-{job_id}.log"
    output = log.read_text() if log.exists() else "(no log)"
    assert res.returncode == 0, res.stderr + output
    assert "sweep smoke: 2 finished, 0 skipped (already FINISHED), 0 failed, 0 killed" in output

    client, runs = _job_runs(cluster_env["MLFLOW_TRACKING_URI"], "smoke")
    keys = {k for k in SMOKE_KEYS if k.endswith("-s0")}
    assert {r.info.run_name for r in runs} == keys and {r.info.status for r in runs} == {R.FINISHED}
    assert (tmp_path / "runs/smoke").is_dir()  # job directories under the submit directory
    slurm = _slurm_jobs(tmp_path / "runs", job_id)
    assert slurm["aegis-sweep"] == ["COMPLETED"]
    assert {k: slurm.get(k) for k in keys} == {k: ["COMPLETED"] for k in keys}


@pytest.mark.slow  # until a job runs, then seconds
def test_scancel_of_the_launcher_job_cancels_its_jobs_and_kills_their_runs(cluster_env, tmp_path):
    env = cluster_env | {"AEGIS_VENV": str(Path(sys.executable).parent.parent)}
    launcher = subprocess.run(["sbatch", "--parsable", str(ROOT / "infra/slurm/launch-sweep.sbatch"),
                               str(ROOT / "sweeps/smoke.toml"), "seed=0"], cwd=tmp_path, env=env,
                              capture_output=True, text=True, check=True).stdout.strip().split(";")[0]
    keys = {k for k in SMOKE_KEYS if k.endswith("-s0")}

    def queue() -> dict[str, str]:
        out = subprocess.run(["squeue", "-h", "-o", "%i|%j|%T"], capture_output=True, text=True).stdout
        return {i: (name, state) for i, name, state in (line.split("|") for line in out.splitlines())}

    deadline = time.monotonic() + 120
    while not any(n in keys and s == "RUNNING" for n, s in queue().values()):
        assert time.monotonic() < deadline, f"no sweep job ran within 120 s: {queue()}"
        assert launcher in queue(), (tmp_path / f"aegis-sweep-{launcher}.log").read_text()
        time.sleep(0.5)
    submitted = {i for i, (n, _) in queue().items() if n in keys}
    subprocess.run(["scancel", launcher], check=True)  # SIGTERM to the launcher, as Ctrl-C would
    deadline = time.monotonic() + 60
    while set(queue()) & (submitted | {launcher}):
        assert time.monotonic() < deadline, f"still queued: {queue()}"
        time.sleep(0.5)

    log = (tmp_path / f"aegis-sweep-{launcher}.log").read_text()
    assert "0 finished, 0 skipped (already FINISHED), 0 failed, 2 killed" in log
    slurm = _slurm_jobs(tmp_path / "runs", launcher)
    assert slurm["aegis-sweep"] == ["CANCELLED by 0"]
    assert all(slurm[k] == ["CANCELLED by 0"] for k in keys if k in slurm), slurm
    client, runs = _job_runs(cluster_env["MLFLOW_TRACKING_URI"], "smoke")
    assert {r.info.status for r in runs} == {R.KILLED} and {r.info.run_name for r in runs} <= keys
    assert {r.data.tags[R.ERROR] for r in runs} == {"interrupted by signal SIGTERM"}
    assert client.get_run(runs[0].data.tags[R.PARENT]).info.status == R.KILLED
