"""`aegis train` end to end on a MuJoCo task at the smoke preset, then `aegis eval` on its
checkpoint. The data is a small built-in-style dataset rolled out from the shipped behavior
policies (a full build is `aegis data make`, tested in test_behavior.py)."""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys

import pytest

from aegis.behavior.build import Recipe, build_dataset
from aegis.behavior.schedules import Constant, Switch
from aegis.data.dsrl import write_dsrl

TASK = "OfflineHalfCheetahVelocityGymnasium-v1"
SMALL = Recipe(schedules=(Constant(1.0), Switch(1.0, 5.0, 100)), noise_levels=(0.0, 0.3),
               repeats=1, max_steps=200, batch=6)


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("datasets")
    dataset, card = build_dataset(TASK, seed=0, progress=False, recipe=SMALL)
    write_dsrl(root / f"{TASK}.hdf5", dataset, card)
    return root


def _aegis(*args, env):
    return subprocess.run([sys.executable, "-m", "aegis", *args], capture_output=True, text=True,
                          env=env, timeout=600)


def _eval(checkpoint, *args, env):
    # One thread, as the train calls: beside a sweep (load 5-6 on 2 cores) the default two
    # threads took this test past its 600 s limit.
    return _aegis("eval", str(checkpoint), "--threads", "1", *args, env=env)


def test_smoke_train_then_eval(tmp_path, data_dir):
    env = {**os.environ, "AEGIS_DATA_DIR": str(data_dir), "DSRL_DATASET_DIR": str(tmp_path / "none")}
    env.pop("COLUMNS", None)
    out = tmp_path / "job"
    res = _aegis("train", "--task", TASK, "--preset", "smoke", "--alpha", "0.7", "--seed", "3",
                 "--threads", "1", "--out", str(out), env=env)
    assert res.returncode == 0, res.stderr
    assert "evaluation on HalfCheetahVel" in res.stdout
    assert "Q_r - G_r (own)" in res.stdout and "…" not in res.stdout  # piped: every column whole
    config = json.loads((out / "config.json").read_text())
    assert (config["alpha"], config["seed"], config["steps"]) == (0.7, 3, 100)
    metrics = json.loads((out / "metrics.json").read_text())
    assert 0.0 <= metrics["eval/fr/2.0"] <= 1.0
    assert metrics["eval/cost_return_undiscounted/2.0"] >= 0.0
    assert 0.0 <= metrics["eval/fallback_rate/2.0"] <= 1.0 and "eval/v_f_initial/2.0" in metrics
    assert metrics["calib/transitions"] == 0.0  # 200-step episodes: no 300 steps left, no figures
    rows = list(csv.DictReader(open(out / "eval.csv")))
    assert len(rows) == 2 and {r["budget"] for r in rows} == {"2.0"}
    assert (out / "budgets.png").read_bytes()[:4] == b"\x89PNG"
    assert (out / "checkpoint.pt").stat().st_size > 0

    # Same config and directory: the finished run is picked up, not retrained.
    again = _aegis("train", "--task", TASK, "--preset", "smoke", "--alpha", "0.7", "--seed", "3",
                   "--threads", "1", "--out", str(out), env=env)
    assert again.returncode == 0, again.stderr
    other = _aegis("train", "--task", TASK, "--preset", "smoke", "--alpha", "0.9",
                   "--threads", "1", "--out", str(out), env=env)
    assert other.returncode == 2 and "holds a run of another config" in other.stderr
    assert len(other.stderr.strip().splitlines()) == 1

    evald = tmp_path / "eval"
    res = _eval(out / "checkpoint.pt", "--budgets", "1", "4", "--episodes", "1", "--steps",
                "--out", str(evald), env=env)
    assert res.returncode == 0, res.stderr
    rows = list(csv.DictReader(open(evald / "eval.csv")))
    assert sorted(r["budget"] for r in rows) == ["1.0", "4.0"]
    assert (evald / "budgets.png").read_bytes()[:4] == b"\x89PNG"
    # --steps: a row per step of each episode, starting from its delta_0
    steps = list(csv.DictReader(open(evald / "steps.csv")))
    assert len(steps) == sum(int(r["length"]) for r in rows)
    assert {(r["budget"], float(r["delta"])) for r in steps if r["t"] == "0"} == {("1.0", 1.0), ("4.0", 4.0)}
    assert "steps.csv" in res.stdout

    # One candidate: the policy's own sample, which Q_r can never overrule.
    res = _eval(out / "checkpoint.pt", "--episodes", "1", "--candidates", "1",
                "--out", str(evald), env=env)
    assert res.returncode == 0, res.stderr
    mean_rows = list(csv.DictReader(open(evald / "eval.csv")))
    assert {r["disagree_decisions"] for r in mean_rows} == {"0"}
    # The most pessimistic Q_f member can only fail the filter more often; with one candidate
    # the action, and so the episode, is the same.
    res = _eval(out / "checkpoint.pt", "--episodes", "1", "--candidates", "1",
                "--q-f-select", "max", "--out", str(evald), env=env)
    assert res.returncode == 0, res.stderr
    max_rows = list(csv.DictReader(open(evald / "eval.csv")))
    for lo, hi in zip(mean_rows, max_rows):
        assert hi["reward_return"] == lo["reward_return"]
        assert int(hi["fallback_decisions"]) >= int(lo["fallback_decisions"])
    # --actor-from its own checkpoint changes nothing: the same episodes to the last digit
    res = _eval(out / "checkpoint.pt", "--episodes", "1", "--candidates", "1", "--q-f-select", "max",
                "--actor-from", str(out / "checkpoint.pt"), "--out", str(evald), env=env)
    assert res.returncode == 0, res.stderr
    assert list(csv.DictReader(open(evald / "eval.csv"))) == max_rows
    res = _eval(out / "checkpoint.pt", "--actor-from", str(tmp_path / "early.pt"), env=env)
    assert res.returncode == 2 and len(res.stderr.strip().splitlines()) == 1 and "early.pt" in res.stderr
    res = _eval(out / "checkpoint.pt", "--candidates", "0", env=env)
    assert res.returncode == 2 and res.stderr.strip() == "aegis eval: error: --candidates must be >= 1, got 0"


def test_missing_dataset_and_bad_checkpoint_are_one_line_errors(tmp_path):
    env = {**os.environ, "AEGIS_DATA_DIR": str(tmp_path)}
    res = _aegis("train", "--task", TASK, "--preset", "smoke", "--dataset", str(tmp_path / "nope.hdf5"), env=env)
    assert res.returncode == 2 and len(res.stderr.strip().splitlines()) == 1
    assert "nope.hdf5" in res.stderr
    junk = tmp_path / "junk.pt"
    junk.write_text("not a checkpoint")
    res = _aegis("eval", str(junk), env=env)
    assert res.returncode == 2 and "is not an aegis checkpoint" in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1
    for command in (("eval", str(junk)), ("train", "--task", TASK, "--preset", "smoke")):
        res = _aegis(*command, "--threads", "-1", env=env)
        assert res.returncode == 2
        assert res.stderr.strip() == f"aegis {command[0]}: error: --threads must be >= 0, got -1"


def test_a_piped_console_is_wide_enough_for_the_evaluation_table(monkeypatch, capsys):
    from aegis.cli.show import PIPED_WIDTH, console

    monkeypatch.delenv("COLUMNS", raising=False)
    assert console().width == PIPED_WIDTH  # capsys: stdout is no terminal
    monkeypatch.setenv("COLUMNS", "100")
    assert console().width == 100  # the user's own width wins


class _Logged:
    def __init__(self):
        self.rows = []

    def log_params(self, params):
        pass

    def log_metrics(self, metrics, step):
        self.rows.append((step, dict(metrics)))

    def log_artifact(self, path, artifact_path=None):
        pass


def test_evaluations_during_the_critic_warmup_report_the_critics_alone(tmp_path, data_dir, monkeypatch):
    from aegis.config import make_config
    from aegis.run import run_job

    monkeypatch.setenv("AEGIS_DATA_DIR", str(data_dir))
    monkeypatch.setenv("DSRL_DATASET_DIR", str(tmp_path / "none"))
    cfg = make_config("smoke", task=TASK, steps=90, eval_every=30, critic_warmup=45, eval_episodes=1)
    tracker = _Logged()
    run_job(cfg, tmp_path / "job", tracker, device="cpu")
    evaluated = {step: m for step, m in tracker.rows if any(k.startswith(("eval/", "calib/")) for k in m)}
    assert sorted(evaluated) == [30, 60, 90]
    assert "calib/transitions" in evaluated[30] and not any(k.startswith("eval/") for k in evaluated[30])
    assert "eval/fr/2.0" in evaluated[60] and "calib/transitions" in evaluated[60]
    assert "eval/fr/2.0" in evaluated[90]


def test_how_often_a_job_evaluates_does_not_change_what_it_learns(tmp_path, data_dir, monkeypatch):
    # Evaluations draw from the agent's own generators, never the training RNG: so a sweep may
    # evaluate a config more densely (issue8-critics-long-cpu: every 1,250 against the preset's
    # 2,500) and still train the very same weights.
    import torch

    from aegis.config import make_config
    from aegis.learner.checkpoint import load_checkpoint
    from aegis.run import run_job

    monkeypatch.setenv("AEGIS_DATA_DIR", str(data_dir))
    monkeypatch.setenv("DSRL_DATASET_DIR", str(tmp_path / "none"))
    weights = {}
    for every in (15, 90):
        cfg = make_config("smoke", task=TASK, steps=90, eval_every=every, critic_warmup=45,
                          eval_episodes=1)
        job = run_job(cfg, tmp_path / f"every-{every}", _Logged(), device="cpu")
        weights[every] = load_checkpoint(job.checkpoint)["agent"]
    dense, sparse = (_tensors(weights[k]) for k in (15, 90))
    assert dense.keys() == sparse.keys() and len(dense) > 10
    # only the evaluations' own generator has moved on (four evaluations against one)
    assert [k for k in dense if not torch.equal(dense[k], sparse[k])] == [".sample_generator"]


def _tensors(state, prefix=""):
    """Every tensor of a nested state dict, by its dotted path."""
    if hasattr(state, "dtype"):
        return {prefix: state}
    items = state.items() if isinstance(state, dict) else enumerate(state) \
        if isinstance(state, (list, tuple)) else ()
    return {k: v for key, value in items for k, v in _tensors(value, f"{prefix}.{key}").items()}
