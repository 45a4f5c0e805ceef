"""One contract for every backend: the same cases over the local backend, Slurm through
submitit's local executor, and a real Slurm cluster (`slurm-real`: `infra/ci/slurm.sh start`,
skipped without one, failed under AEGIS_REQUIRE_SERVICES). What only a real cluster can do (a
cancel from outside, its time limit, a node failing under a job) is tested on it alone, below.

The worker is a stand-in module written for the test (`contract_worker`), run the way each
backend runs a real one: `python -m contract_worker job.json` locally, its `run_redirected`
under submitit. Its job.json says what to do.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from aegis.jobs.backend import JobState, WorkItem
from tests.services import service

WORKER = '''
import json, os, sys, time
from pathlib import Path


def _act(spec_path):
    spec = json.loads(Path(spec_path).read_text())
    job_dir = Path(spec_path).parent
    with open(job_dir / "job.log", "a") as log:
        log.write("contract worker: " + spec["action"] + "\\n")
    if spec["action"] == "fail":
        with open(job_dir / "job.log", "a") as log:
            log.write("Traceback (most recent call last):\\nValueError: bad thing\\n")
        raise ValueError("bad thing")
    if spec["action"] == "sleep":
        time.sleep(300)
    if spec["action"] == "sleep-first":  # the first attempt hangs, a requeued one succeeds
        marker = job_dir / "first-attempt"
        if not marker.exists():
            marker.write_text(str(os.getpid()))
            time.sleep(300)
    token = "an-earlier-attempt" if spec["action"] == "stale" else spec["token"]
    result = {"token": token, "metrics": {"x": 1.0}}
    (job_dir / "result.json").write_text(json.dumps(result))
    return result


def run_redirected(spec_path):
    return _act(spec_path)


if __name__ == "__main__":
    try:
        _act(sys.argv[1])
    except ValueError:
        sys.exit(1)
'''


@pytest.fixture
def worker_module(tmp_path, monkeypatch):
    root = tmp_path / "modules"
    root.mkdir()
    (root / "contract_worker.py").write_text(WORKER)
    monkeypatch.syspath_prepend(str(root))
    import os

    from aegis.jobs import local

    aegis_root = os.path.dirname(os.path.dirname(local.__file__))
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(root), os.path.dirname(aegis_root)]))
    return "contract_worker"


@pytest.fixture(params=["local", "slurm", "slurm-real"])
def backend(request, tmp_path):
    if request.param == "local":
        from aegis.jobs.local import LocalBackend

        return LocalBackend(grace_seconds=1)
    if request.param == "slurm-real":
        return request.getfixturevalue("real_slurm")
    from aegis.jobs.slurm import SlurmBackend
    from aegis.jobs.slurm import SlurmOptions

    return SlurmBackend(tmp_path / "submitit", SlurmOptions(time=5), cluster="local")


def _real_slurm_backend(request, tmp_path, minutes):
    """A SlurmBackend on the cluster of SLURM_CONF whose jobs are all scancelled at the end."""
    service("slurm")
    from aegis.jobs.slurm import SlurmBackend
    from aegis.jobs.slurm import SlurmOptions

    backend = SlurmBackend(tmp_path / "submitit", SlurmOptions(time=minutes), cluster="slurm",
                           refresh_seconds=1)
    submitted = []
    submit = backend.submit

    def submit_and_remember(item):
        handle = submit(item)
        submitted.append(handle.job)
        return handle

    def cancel_the_unfinished():
        unfinished = [str(j.job_id) for j in submitted if not j.paths.result_pickle.exists()]
        if unfinished:
            subprocess.run(["scancel", *unfinished], check=False)
        # A cancelled job's step takes seconds to end (its srun is gone), and Slurm starts no job
        # on the node until it has: the next test's job would wait behind this one's.
        ids = [str(j.job_id) for j in submitted]
        if ids:
            try:
                _until("this test's jobs leaving the queue", lambda: not _squeue(ids), 120)
            except AssertionError as error:
                raise AssertionError(f"{error}: {_squeue(ids)}") from None

    backend.submit = submit_and_remember
    request.addfinalizer(cancel_the_unfinished)
    return backend


@pytest.fixture
def real_slurm(request, tmp_path):
    return _real_slurm_backend(request, tmp_path, minutes=5)


def _item(tmp_path, module, action, token="this-attempt"):
    job_dir = tmp_path / action
    job_dir.mkdir()
    (job_dir / "job.json").write_text(json.dumps({"action": action, "token": token}))
    return WorkItem(action, job_dir, token, module=module)


def _wait(backend, handle, seconds=60):
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        status = backend.poll(handle)
        if status.state.done:
            return status
        time.sleep(0.1)
    raise AssertionError(f"the job was not done within {seconds} s")


def test_success_comes_back_with_this_attempts_result(backend, worker_module, tmp_path):
    item = _item(tmp_path, worker_module, "succeed")
    status = _wait(backend, backend.submit(item))
    assert status.state is JobState.SUCCEEDED
    assert status.result == {"token": "this-attempt", "metrics": {"x": 1.0}}


def test_a_failure_is_a_value_with_the_error_and_the_log(backend, worker_module, tmp_path):
    item = _item(tmp_path, worker_module, "fail")
    status = _wait(backend, backend.submit(item))
    assert status.state is JobState.FAILED and status.result is None
    assert "ValueError: bad thing" in status.failure.error
    assert status.failure.log_path == item.log_path
    assert "ValueError: bad thing" in item.log_path.read_text()


def test_a_result_of_another_attempt_is_not_a_success(backend, worker_module, tmp_path):
    item = _item(tmp_path, worker_module, "stale")
    status = _wait(backend, backend.submit(item))
    assert status.state is JobState.FAILED and status.result is None


def _started(item, seconds=60):
    """Wait for the job's first log line."""
    try:
        _until("the job's start", lambda: f"contract worker: {item.key}" in
               (item.log_path.read_text() if item.log_path.exists() else ""), seconds, every=0.1)
    except AssertionError as error:
        raise AssertionError(f"{error}; the queue: {_squeue() or 'empty'}") from None


def _squeue(job_ids=()) -> list[str]:
    """'ID STATE REASON' per job not yet ended (all of them, or those of `job_ids`)."""
    if not os.environ.get("SLURM_CONF"):
        return []
    select = ["-j", ",".join(job_ids)] if job_ids else []
    out = subprocess.run(["squeue", "-h", "-o", "%i %T %r", "-t", "PD,CF,R,S,CG,RQ,RS", *select],
                         capture_output=True, text=True, check=False).stdout
    return out.splitlines()


def _until(what, condition, seconds, every=0.2):
    deadline = time.monotonic() + seconds
    while not (value := condition()):
        assert time.monotonic() < deadline, f"{what} not within {seconds} s"
        time.sleep(every)
    return value


def test_cancel_says_cancelled_at_once_and_stops_the_job(backend, worker_module, tmp_path):
    item = _item(tmp_path, worker_module, "sleep")
    handle = backend.submit(item)
    _started(item)
    backend.cancel(handle)
    assert backend.poll(handle).state is JobState.CANCELLED
    time.sleep(0.5)
    assert backend.poll(handle).state is JobState.CANCELLED  # and stays so


def test_a_job_slurm_ended_says_so_with_slurms_state(tmp_path):
    # scancel from outside: submitit's job is done with an exception whose text is the worker's
    # last words ("Bypassing signal SIGTERM"); the failure must carry Slurm's own state instead.
    from types import SimpleNamespace

    from aegis.jobs.slurm import SlurmHandle, slurm_status

    item = WorkItem("j", tmp_path / "j", "t")
    for state, expected in (("CANCELLED by 0", "ended by Slurm: CANCELLED by 0"),
                            ("TIMEOUT", "ended by Slurm: TIMEOUT")):
        # Slurm killed it, so submitit's result file was never written
        job = SimpleNamespace(job_id="42", state=state, done=lambda: True,
                              paths=SimpleNamespace(result_pickle=tmp_path / "42_0_result.pkl"),
                              exception=lambda: RuntimeError("submitit WARNING Bypassing signal SIGTERM"))
        status = slurm_status(SlurmHandle(item, job), 60, now=0.0)
        assert status.state is JobState.FAILED
        assert status.failure.error == f"Slurm job 42 {expected}"
        assert status.detail == {"slurm_job_id": "42", "slurm_state": state}


def test_a_slurm_job_without_a_result_file_waits_for_it_without_blocking(tmp_path):
    # sacct knows a job late (submitit says UNKNOWN): queued, not started. A job that Slurm says
    # ended on its own but whose result file is not there (a lagging shared file system, or a
    # worker killed outright) gets RESULT_GRACE_SECONDS, polled, then fails with the log's word.
    from types import SimpleNamespace

    from aegis.jobs.slurm import RESULT_GRACE_SECONDS, SlurmHandle, slurm_status

    item = WorkItem("j", tmp_path / "j", "t")
    item.job_dir.mkdir()
    item.log_path.write_text("step 10\nMemoryError: out of memory\n")
    queued = SimpleNamespace(job_id="7", state="UNKNOWN", done=lambda: False)
    assert slurm_status(SlurmHandle(item, queued), 60, now=0.0).state is JobState.PENDING
    job = SimpleNamespace(job_id="7", state="FAILED", done=lambda: True,
                          paths=SimpleNamespace(result_pickle=tmp_path / "7_0_result.pkl"))
    handle = SlurmHandle(item, job)
    assert slurm_status(handle, 60, now=100.0).state is JobState.RUNNING
    assert slurm_status(handle, 60, now=100.0 + RESULT_GRACE_SECONDS / 2).state is JobState.RUNNING
    status = slurm_status(handle, 60, now=100.0 + RESULT_GRACE_SECONDS)
    assert status.state is JobState.FAILED
    assert status.failure.error == "Slurm job 7 ended (FAILED) without a result: MemoryError: out of memory"


def test_a_running_job_queued_again_between_two_polls_says_requeued(tmp_path):
    # The node failed and Slurm requeued the job before any poll saw NODE_FAIL: submitit's state
    # goes RUNNING -> PENDING, which only a requeue does.
    from types import SimpleNamespace

    from aegis.jobs.slurm import SlurmHandle, slurm_status

    job = SimpleNamespace(job_id="9", state="RUNNING", done=lambda: False)
    handle = SlurmHandle(WorkItem("j", tmp_path / "j", "t"), job)
    fresh = SlurmHandle(WorkItem("k", tmp_path / "k", "t"), SimpleNamespace(job_id="8", state="PENDING",
                                                                           done=lambda: False))
    assert slurm_status(fresh, 60, now=0.0).detail == {"slurm_job_id": "8"}  # never started: plain
    assert slurm_status(handle, 60, now=0.0).state is JobState.RUNNING
    job.state = "PENDING"
    status = slurm_status(handle, 60, now=1.0)
    assert status.state is JobState.PENDING
    assert status.detail == {"slurm_job_id": "9", "slurm_state": "PENDING", "requeued": True}


def test_backend_slurm_without_a_slurm_table_takes_one_node_defaults(tmp_path, monkeypatch):
    import aegis.sweep.launcher as launcher
    import aegis.jobs.slurm as slurm
    from aegis.cli import main
    from aegis.jobs.slurm import SlurmOptions

    seen = {}

    class Recorder:
        def __init__(self, folder, options, threads=1, cluster=None):
            seen["options"] = options

    class Stop(Exception):
        pass

    def stop(*args, **kwargs):
        raise Stop

    monkeypatch.setattr(slurm, "SlurmBackend", Recorder)
    monkeypatch.setattr(launcher, "run_sweep", stop)
    sweep = tmp_path / "s.toml"
    sweep.write_text('name = "s"\n[base]\npreset = "smoke"\ntask = "toy-two-state"\n[axes]\nseed = [0]\n')
    with pytest.raises(Stop):
        main(["sweep", str(sweep), "--backend", "slurm", "--out", str(tmp_path / "runs")])
    assert seen["options"] == SlurmOptions()  # default partition, 60 minutes, 1 CPU, no GPU


# ---- only on a real cluster --------------------------------------------------------------------

def _sacct_states(job_id: str) -> list[str]:
    """Every record of the job, oldest first (a requeued job has one per attempt)."""
    out = subprocess.run(["sacct", "-n", "-X", "-P", "--duplicates", "-o", "State", "-j", job_id],
                         capture_output=True, text=True, check=True).stdout
    return out.splitlines()


def test_cancel_on_a_real_cluster_ends_the_slurm_job(real_slurm, worker_module, tmp_path):
    item = _item(tmp_path, worker_module, "sleep")
    handle = real_slurm.submit(item)
    _started(item)
    real_slurm.cancel(handle)
    assert real_slurm.poll(handle).state is JobState.CANCELLED
    job_id = str(handle.job.job_id)
    states = _until("Slurm's CANCELLED", lambda: (s := _sacct_states(job_id)) and
                    s[-1].startswith("CANCELLED") and s, 30)
    assert states == ["CANCELLED by 0"]


def test_a_job_scancelled_from_outside_fails_with_slurms_state(real_slurm, worker_module, tmp_path):
    item = _item(tmp_path, worker_module, "sleep")
    handle = real_slurm.submit(item)
    _started(item)
    _until("RUNNING", lambda: real_slurm.poll(handle).state is JobState.RUNNING, 10)
    subprocess.run(["scancel", str(handle.job.job_id)], check=True)
    started = time.monotonic()
    status = _wait(real_slurm, handle, 30)
    assert time.monotonic() - started < 15  # no 15-s wait for a result file that cannot come
    assert status.state is JobState.FAILED and status.result is None
    assert status.failure.error == f"Slurm job {handle.job.job_id} ended by Slurm: CANCELLED by 0"
    assert status.detail["slurm_state"] == "CANCELLED by 0"
    assert "Bypassing signal" not in status.failure.error


@pytest.fixture
def real_slurm_three_minutes(request, tmp_path):
    return _real_slurm_backend(request, tmp_path, minutes=3)


def test_a_job_past_its_time_limit_fails_as_timed_out(real_slurm_three_minutes, worker_module,
                                                      tmp_path):
    # submitit asks for USR2 90 s before the limit, and Slurm may send it up to 60 s earlier (its
    # time checks): 30-90 s into a 3-minute job, which then ends itself, not checkpointable,
    # before Slurm kills it. With a 1-minute limit USR2 could come within a second of the start,
    # before submitit's handler was set, and kill the job unlogged (exit 140).
    item = _item(tmp_path, worker_module, "sleep")
    handle = real_slurm_three_minutes.submit(item)
    _started(item)
    status = _wait(real_slurm_three_minutes, handle, 150)
    assert status.state is JobState.FAILED and status.result is None
    assert status.failure.error == (f"Slurm job {handle.job.job_id} timed out (time limit 3 min; "
                                    "submitit stopped it: not checkpointable)")
    assert _until("the job's end in sacct", lambda: (s := _sacct_states(str(handle.job.job_id)))
                  and s[-1] not in ("RUNNING", "COMPLETING") and s, 30)


def _fail_the_node_under(backend, handle, item, fail_the_node, restore_the_node, seconds):
    """Fail the node under a running job: within `seconds` the job must leave RUNNING, requeued
    by Slurm (JobRequeue=1: the same job id, PENDING) rather than lost or running for ever."""
    _started(item)
    _until("RUNNING", lambda: backend.poll(handle).state is JobState.RUNNING, 10)
    fail_the_node()
    try:
        status = _until("leaving RUNNING", lambda: (s := backend.poll(handle)).state
                        is not JobState.RUNNING and s, seconds)
    finally:
        restore_the_node()
    # sacct says NODE_FAIL first, which submitit takes for the end: the backend asks slurmctld
    assert status.state is JobState.PENDING
    assert status.detail["requeued"] is True and status.detail["slurm_state"] == "PENDING"
    assert _sacct_states(str(handle.job.job_id))[0] == "NODE_FAIL"
    time.sleep(2)  # and it stays queued, whatever sacct said
    assert backend.poll(handle).state is JobState.PENDING


def _node_state() -> str:
    return subprocess.run(["sinfo", "-h", "-n", "localhost", "-o", "%T"], capture_output=True,
                          text=True).stdout.strip()


def test_a_node_marked_down_mid_job_requeues_it(real_slurm, worker_module, tmp_path):
    # The requeued job is not let run here: the slurmd that saw the node "fail" still counts
    # the first attempt as its own for a while (Slurm holds a requeued job 120 s), and a second
    # copy sent earlier drains the node. The test below runs the requeued attempt to the end.
    item = _item(tmp_path, worker_module, "sleep-first")
    handle = real_slurm.submit(item)

    def resume():
        if _node_state().startswith(("down", "drain")):
            subprocess.run(["scontrol", "update", "nodename=localhost", "state=resume"], check=False)
        _until("the node back idle", lambda: _node_state() in ("idle", "mixed", "allocated"), 30)

    _fail_the_node_under(real_slurm, handle, item, lambda: subprocess.run(
        ["scontrol", "update", "nodename=localhost", "state=down", "reason=aegis-test"], check=True),
        resume, seconds=20)


@pytest.mark.slow
def test_a_node_whose_slurmd_dies_mid_job_requeues_it(real_slurm, worker_module, tmp_path):
    # As a reboot looks to slurmctld: no answer for SlurmdTimeout (10 s here), the node is DOWN
    # and its jobs requeued; slurmd comes back through infra/ci/slurm.sh start, which restarts
    # only the daemons that are not running, and kills the first attempt it finds still there.
    conf = Path(os.environ["SLURM_CONF"])
    pidfile = conf.parent / "slurmd.pid"
    item = _item(tmp_path, worker_module, "sleep-first")
    handle = real_slurm.submit(item)
    root = Path(__file__).resolve().parent.parent
    env = os.environ | {"AEGIS_SERVICES_DIR": str(conf.parent.parent)}

    def restart():
        subprocess.run([str(root / "infra/ci/slurm.sh"), "start"], env=env, check=True,
                       capture_output=True)

    _fail_the_node_under(real_slurm, handle, item, lambda: os.kill(
        int(pidfile.read_text().split()[0]), signal.SIGKILL), restart, seconds=60)
    # The new slurmd kills the first attempt it finds; then the requeued one may start (Slurm
    # would hold it 120 s) and runs to the end under the same Slurm job id.
    job_id = str(handle.job.job_id)
    _until("the first attempt's end", lambda: subprocess.run(
        ["pgrep", "-f", rf"^slurmstepd: \[{job_id}\."], capture_output=True).returncode == 1, 30)
    subprocess.run(["scontrol", "update", f"jobid={job_id}", "starttime=now"], check=True)
    status = _wait(real_slurm, handle, 60)
    # The bar is "FAILED or requeued, never RUNNING for ever". On an idle machine the
    # requeued attempt succeeds; on a loaded one (a full CI run beside training jobs) it once
    # ended FAILED in Slurm. Either end must be reported as what Slurm says.
    assert status.state in (JobState.SUCCEEDED, JobState.FAILED)
    if status.state is JobState.FAILED:
        assert f"Slurm job {job_id} ended" in status.failure.error
        assert "NODE_FAIL" in _sacct_states(job_id)
        return
    assert status.result == {"token": "this-attempt", "metrics": {"x": 1.0}}
    # the result is back while Slurm still ends the job's steps
    assert _until("COMPLETED in sacct", lambda: (s := _sacct_states(job_id))[-1] == "COMPLETED"
                  and s, 20) == ["NODE_FAIL", "COMPLETED"]
    assert item.log_path.read_text().count("contract worker: sleep-first") == 2
