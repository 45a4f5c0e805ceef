"""Fixtures for the tracking and launcher tests: a fresh MLflow store per test (copied from one
made per session: creating MLflow's schema takes seconds) and a tiny synthetic HalfCheetah dataset."""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

CHEETAH = "OfflineHalfCheetahVelocityGymnasium-v1"


def alive(pid: int) -> bool:
    """Whether `pid` runs; a zombie (ended, not reaped yet) counts as dead."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:
        return Path(f"/proc/{pid}/stat").read_text().split(")")[-1].split()[0] != "Z"
    except OSError:
        return False


def dead_identity():
    """The identity (host, pid, start time) of a process of this host that has ended."""
    from aegis.jobs.liveness import ProcessIdentity, process_start

    proc = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(0.2)"])
    identity = ProcessIdentity(socket.gethostname(), proc.pid, process_start(proc.pid))
    proc.wait()
    return identity


@pytest.fixture(scope="session")
def _store_template(tmp_path_factory) -> Path:
    from aegis.tracking.store import open_store

    path = tmp_path_factory.mktemp("mlflow-template") / "mlflow.db"
    open_store(f"sqlite:///{path}")
    return path


@pytest.fixture
def mlflow_uri(tmp_path, monkeypatch, _store_template) -> str:
    """MLFLOW_TRACKING_URI of a fresh, empty store in tmp_path; the working directory is
    tmp_path too, so MLflow's artifacts land there."""
    db = tmp_path / "mlflow.db"
    shutil.copy(_store_template, db)
    uri = f"sqlite:///{db}"
    monkeypatch.setenv("MLFLOW_TRACKING_URI", uri)
    monkeypatch.chdir(tmp_path)
    return uri


@pytest.fixture
def store(mlflow_uri):
    """(client, experiment id) of experiment 'exp' in a fresh store."""
    from aegis.tracking.store import ensure_experiment, open_store

    client = open_store(mlflow_uri)
    return client, ensure_experiment(client, "exp")


@pytest.fixture(scope="session")
def cheetah_dataset(tmp_path_factory) -> Path:
    """A DSRL HalfCheetah file of 3 random-action episodes of 100 steps."""
    from aegis.data.dataset import OfflineDataset
    from aegis.data.dsrl import write_dsrl
    from aegis.envs.tasks import get_task, make_env

    spec = get_task(CHEETAH)
    env = make_env(spec)
    rng = np.random.default_rng(0)
    rows = {k: [] for k in ("observations", "next_observations", "actions", "rewards", "costs",
                            "terminals", "timeouts")}
    for episode in range(3):
        obs, _ = env.reset(seed=episode)
        for t in range(100):
            action = rng.uniform(-1, 1, env.action_space.shape).astype(np.float32)
            nxt, reward, terminated, _, info = env.step(action)
            for key, value in (("observations", obs), ("next_observations", nxt),
                               ("actions", action), ("rewards", reward), ("costs", info["cost"]),
                               ("terminals", terminated), ("timeouts", t == 99)):
                rows[key].append(value)
            obs = nxt
    env.close()
    arrays = {k: np.asarray(v, dtype=np.float64) for k, v in rows.items()}
    path = tmp_path_factory.mktemp("data") / f"{CHEETAH}.hdf5"
    return write_dsrl(path, OfflineDataset.from_arrays(arrays), card={"task": CHEETAH})


def toy_sweep(tmp_path: Path, name: str = "toy", seeds=(0, 1), steps: int = 30,
              extra: str = "") -> Path:
    """A sweep of tiny toy jobs (critics only, a few seconds each, mostly process start)."""
    path = tmp_path / f"{name}.toml"
    path.write_text(textwrap.dedent(f"""
        name = "{name}"
        [base]
        preset = "toy"
        task = "toy-two-state"
        steps = {steps}
        log_every = 10
        critic_batch_size = 32
        [axes]
        seed = {list(seeds)}
        [run]
        workers = 2
        threads = 1
    """) + textwrap.dedent(extra))
    return path
