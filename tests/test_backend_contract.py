"""One contract for every backend: the same cases over the local backend and Slurm (through
submitit's local executor here; a real Slurm joins the same suite where one runs).

The worker is a stand-in module written for the test (`contract_worker`), run the way each
backend runs a real one: `python -m contract_worker job.json` locally, its `run_redirected`
under submitit. Its job.json says what to do.
"""

from __future__ import annotations

import json
import sys
import time

import pytest

from aegis.launch.backend import JobState, WorkItem

WORKER = '''
import json, sys, time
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

    from aegis.launch import local

    aegis_root = os.path.dirname(os.path.dirname(local.__file__))
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(root), os.path.dirname(aegis_root)]))
    return "contract_worker"


@pytest.fixture(params=["local", "slurm"])
def backend(request, tmp_path):
    if request.param == "local":
        from aegis.launch.local import LocalBackend

        return LocalBackend(grace_seconds=1)
    from aegis.launch.slurm import SlurmBackend
    from aegis.launch.sweepfile import SlurmOptions

    return SlurmBackend(tmp_path / "submitit", SlurmOptions(time=5), cluster="local")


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


def test_cancel_says_cancelled_at_once_and_stops_the_job(backend, worker_module, tmp_path):
    item = _item(tmp_path, worker_module, "sleep")
    handle = backend.submit(item)
    deadline = time.monotonic() + 60  # started: its first log line is there
    while "contract worker: sleep" not in (item.log_path.read_text() if item.log_path.exists() else ""):
        assert time.monotonic() < deadline, "the job never started"
        time.sleep(0.1)
    backend.cancel(handle)
    assert backend.poll(handle).state is JobState.CANCELLED
    time.sleep(0.5)
    assert backend.poll(handle).state is JobState.CANCELLED  # and stays so


def test_a_job_slurm_ended_says_so_with_slurms_state(tmp_path):
    # scancel from outside: submitit's job is done with an exception whose text is the worker's
    # last words ("Bypassing signal SIGTERM"); the failure must carry Slurm's own state instead.
    from types import SimpleNamespace

    from aegis.launch.slurm import SlurmBackend, SlurmHandle

    item = WorkItem("j", tmp_path / "j", "t")
    for state, expected in (("CANCELLED by 0", "ended by Slurm: CANCELLED by 0"),
                            ("TIMEOUT", "ended by Slurm: TIMEOUT")):
        job = SimpleNamespace(job_id="42", state=state, done=lambda: True,
                              exception=lambda: RuntimeError("submitit WARNING Bypassing signal SIGTERM"))
        status = SlurmBackend.poll(None, SlurmHandle(item, job))
        assert status.state is JobState.FAILED
        assert status.failure.error == f"Slurm job 42 {expected}"
        assert status.detail == {"slurm_job_id": "42", "slurm_state": state}


def test_backend_slurm_without_a_slurm_table_takes_one_node_defaults(tmp_path, monkeypatch):
    import aegis.launch.launcher as launcher
    import aegis.launch.slurm as slurm
    from aegis.cli import main
    from aegis.launch.sweepfile import SlurmOptions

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
