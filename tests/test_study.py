"""Optuna studies end to end: the runner asks for each trial and runs it as one job (a real worker
process), each trial an MLflow child run fed from the worker's events; exact trial counts,
resume, pruning as a cancelled job, retries and timeouts, a worker killed mid-trial and a runner
killed with -9, and the report's plots."""

from __future__ import annotations

import math
import os
import signal
import socket
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import optuna
import pytest
from optuna.trial import TrialState

from aegis.study.objective import ReportHook, objective_keys, report
from aegis.study.report import study_report
from aegis.study.runner import StudyOptions, run_study
from aegis.study.storage import default_storage, open_storage
from aegis.study.studyfile import load_study
from sweep_helpers import CHEETAH, _store_template, alive, cheetah_dataset, mlflow_uri  # noqa: F401

ROOT = Path(__file__).resolve().parent.parent
pytestmark = pytest.mark.timeout(300)


def study_file(tmp_path: Path, dataset: Path, name: str = "st", kind: str = "constrained",
               trials: int = 4, extra: str = "", seeds: tuple[int, ...] = (0,)) -> Path:
    """A study of tiny trials: 10 smoke-preset steps, one evaluation episode at the end."""
    objective = ("kind = \"constrained\"\nfr_threshold = 0.5" if kind == "constrained"
                 else "kind = \"multi\"")
    path = tmp_path / f"{name}.toml"
    path.write_text(textwrap.dedent(f"""
        name = "{name}"
        [base]
        preset = "smoke"
        task = "{CHEETAH}"
        dataset = "{dataset}"
        steps = 10
        eval_every = 0
        eval_episodes = 1
        log_every = 5
        [space.alpha]
        type = "float"
        low = 0.5
        high = 0.95
        [space.penalty]
        type = "int"
        low = 0
        high = 12
        [objective]
        {objective}
        seeds = {list(seeds)}
        [sampler]
        seed = 0
        startup_trials = 2
        [run]
        trials = {trials}
        workers = 2
        threads = 1
    """) + textwrap.dedent(extra))
    return path


def stored(uri: str, name: str):
    storage = open_storage(default_storage(uri))
    return optuna.load_study(study_name=name, storage=storage)


def trial_runs(name: str):
    from aegis.tracking.store import open_store

    client = open_store()
    exp = client.get_experiment_by_name(name)
    runs = client.search_runs([exp.experiment_id], "tags.\"aegis.kind\" = 'trial'", max_results=1000)
    parents = client.search_runs([exp.experiment_id], "tags.\"aegis.kind\" = 'study'")
    return client, runs, parents


def most_at_once(trials) -> int:
    """The most trials that ran at one moment (from Optuna's start and end times)."""
    spans = [(t.datetime_start, t.datetime_complete) for t in trials]
    return max(sum(s <= start < e for s, e in spans) for start, _ in spans)


def by_state(study) -> dict[str, list[int]]:
    out: dict[str, list[int]] = {}
    for t in study.get_trials(deepcopy=False):
        out.setdefault(t.state.name, []).append(t.number)
    return out


def test_constrained_study_two_workers_exact_count_runs_report_and_resume(
        tmp_path, mlflow_uri, cheetah_dataset):
    path = study_file(tmp_path, cheetah_dataset, trials=4)
    result = run_study(load_study(path), StudyOptions(), live=False)
    assert result.exit_code == 0 and result.done == 4

    study = stored(mlflow_uri, "st")
    assert by_state(study) == {"COMPLETE": [0, 1, 2, 3]}  # exactly the asked count, not more
    assert len({t.user_attrs["aegis_worker"]["pid"] for t in study.trials}) == 4  # a job each
    assert most_at_once(study.trials) == 2  # two workers: two trials overlap, never three
    for t in study.trials:  # the worker was told configs, never where the stores are
        spec = (tmp_path / "runs" / "studies" / "st" / f"trial-{t.number:04d}" / "job.json").read_text()
        assert mlflow_uri not in spec and "journal" not in spec and "mlflow.db" not in spec

    client, runs, parents = trial_runs("st")
    assert len(parents) == 1 and parents[0].info.status == "FINISHED"
    assert len(runs) == 4
    for run in runs:
        tags = run.data.tags
        number = int(tags["aegis.trial_number"])
        trial = study.trials[number]
        assert run.info.status == "FINISHED"
        assert tags["mlflow.parentRunId"] == parents[0].info.run_id
        assert tags["aegis.study"] == "st" and tags["aegis.trial_state"] == "COMPLETE"
        assert trial.user_attrs["mlflow_run_id"] == run.info.run_id
        assert float(run.data.params["alpha"]) == pytest.approx(trial.params["alpha"])
        assert float(run.data.params["penalty"]) == trial.params["penalty"]
        fr_key, crr_key = objective_keys(2.0)
        assert run.data.metrics["objective/fr"] == pytest.approx(trial.user_attrs["fr"])
        assert run.data.metrics[fr_key] == pytest.approx(trial.user_attrs["fr"])
        assert trial.value == pytest.approx(trial.user_attrs["crr"])
        # the constraint FR >= 0.5 went through trial.set_constraint as 0.5 - FR
        assert trial.constraints == {"fr": pytest.approx(0.5 - trial.user_attrs["fr"])}
        history = client.get_metric_history(run.info.run_id, "loss/q_f")
        assert sorted(m.step for m in history) == [5, 10]

    report = study_report(str(path))
    feasible = [t for t in study.trials if t.user_attrs["fr"] >= 0.5]
    if feasible:
        best = max(feasible, key=lambda t: t.value)
        assert report.best.number == best.number and report.best.user_attrs["fr"] >= 0.5
    else:
        assert report.best is None and "no feasible trial" in report.lines()[1]
    names = sorted(p.name for p in report.plots)
    assert names == ["history.png", "importance.png"]
    for plot in report.plots:
        assert plot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    artifacts = {a.path for a in client.list_artifacts(parents[0].info.run_id, "report")}
    assert artifacts == {"report/history.png", "report/importance.png"}

    # Rerunning resumes: nothing to do at 4, exactly one more trial at --trials 5.
    again = run_study(load_study(path), StudyOptions(), live=False)
    assert again.done == 4 and len(stored(mlflow_uri, "st").trials) == 4
    more = run_study(load_study(path), StudyOptions(trials=5), live=False)
    assert more.done == 5 and by_state(stored(mlflow_uri, "st")) == {"COMPLETE": [0, 1, 2, 3, 4]}
    client, runs, parents = trial_runs("st")
    assert len(runs) == 5 and len(parents) == 1  # the same parent run, resumed


def test_multi_objective_study_reports_a_pareto_front(tmp_path, mlflow_uri, cheetah_dataset):
    path = study_file(tmp_path, cheetah_dataset, name="mo", kind="multi", trials=3, seeds=(0, 1))
    result = run_study(load_study(path), StudyOptions(), live=False)
    assert result.done == 3
    study = stored(mlflow_uri, "mo")
    assert [d.name for d in study.directions] == ["MAXIMIZE", "MAXIMIZE"]
    for t in study.trials:
        assert t.values == [pytest.approx(t.user_attrs["fr"]), pytest.approx(t.user_attrs["crr"])]
        assert not t.constraints
        frs = t.user_attrs["fr_per_seed"]
        assert len(frs) == 2 and t.user_attrs["fr"] == pytest.approx(sum(frs) / 2)
    # Two seeds a trial: each seed's metrics under its prefix, one run per trial.
    client, runs, _ = trial_runs("mo")
    assert len(runs) == 3
    metrics = runs[0].data.metrics
    assert "seed0/eval/fr/2.0" in metrics and "seed1/eval/fr/2.0" in metrics
    assert runs[0].data.params["seed"] == "[0, 1]"
    assert metrics["objective/fr"] == pytest.approx(
        (metrics["seed0/eval/fr/2.0"] + metrics["seed1/eval/fr/2.0"]) / 2)
    report = study_report("mo")
    front = {t.number for t in report.front}
    assert front
    # Nothing on the front is dominated by another trial.
    for t in report.front:
        for u in study.trials:
            assert not (u.values[0] >= t.values[0] and u.values[1] >= t.values[1]
                        and u.values != t.values)
    assert "Pareto front (maximize FR, CRR)" in "\n".join(report.lines())
    assert sorted(p.name for p in report.plots) == ["history.png", "importance.png", "pareto.png"]


def test_overrides_reach_the_workers_trials_and_a_resume_must_repeat_them(
        tmp_path, mlflow_uri, cheetah_dataset):
    from aegis.errors import ConfigError

    path = study_file(tmp_path, cheetah_dataset, name="ov", trials=1)
    overrides = ["steps=6", "log_every=3"]
    opts = StudyOptions(workers=1, command=f"aegis study {path} steps=6 log_every=3")
    result = run_study(load_study(path, overrides), opts, live=False)
    assert result.exit_code == 0 and result.done == 1
    client, runs, parents = trial_runs("ov")
    # The worker process read the file itself: the overrides came with its spec.
    assert [(r.data.params["steps"], r.data.params["log_every"]) for r in runs] == [("6", "3")]
    assert sorted(m.step for m in client.get_metric_history(runs[0].info.run_id, "loss/q_f")) == [3, 6]
    (logged,) = client.get_run(runs[0].info.run_id).inputs.dataset_inputs  # the trial's data
    assert logged.dataset.name == cheetah_dataset.stem and logged.dataset.source_type == "local"
    tags = parents[0].data.tags
    assert tags["aegis.overrides"] == "steps=6 log_every=3" and tags["aegis.command"] == opts.command
    with pytest.raises(ConfigError, match="was started with overrides steps=6 log_every=3, this "
                                          "start gives steps=8"):
        run_study(load_study(path, ["steps=8"]), StudyOptions(workers=1, trials=2), live=False)
    again = run_study(load_study(path, overrides), StudyOptions(workers=1), live=False)
    assert again.done == 1 and len(stored(mlflow_uri, "ov").trials) == 1


def test_a_worker_killed_mid_trial_fails_that_trial_and_the_count_completes(
        tmp_path, mlflow_uri, cheetah_dataset, monkeypatch):
    monkeypatch.setenv("AEGIS_TEST_FAULT", "kt-trial1-s0:kill")
    path = study_file(tmp_path, cheetah_dataset, name="kt", trials=3)
    result = run_study(load_study(path), StudyOptions(), live=False)
    assert result.done == 3 and result.exit_code == 0
    assert len(result.worker_errors) == 1 and "SIGKILL" in result.worker_errors[0]
    study = stored(mlflow_uri, "kt")
    assert by_state(study) == {"COMPLETE": [0, 2, 3], "FAIL": [1]}
    client, runs, _ = trial_runs("kt")
    run = {r.data.tags["aegis.trial_number"]: r for r in runs}["1"]
    assert run.info.status == "FAILED" and run.data.tags["aegis.trial_state"] == "FAIL"
    assert "ended during the trial" in run.data.tags["aegis.error"]
    monkeypatch.delenv("AEGIS_TEST_FAULT")
    again = run_study(load_study(path), StudyOptions(), live=False)
    assert again.done == 3 and len(stored(mlflow_uri, "kt").trials) == 4


def test_kill_9_of_the_runner_mid_trial_then_a_rerun_fails_the_stale_trial_and_completes(
        tmp_path, mlflow_uri, cheetah_dataset):
    path = str(study_file(tmp_path, cheetah_dataset, name="k9", trials=2))
    env = {**os.environ, "AEGIS_TEST_FAULT": "k9-trial0-s0:hang"}
    runner = subprocess.Popen([sys.executable, "-m", "aegis", "study", path, "--workers", "1",
                               "--no-progress"], cwd=tmp_path, env=env,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    journal = Path(default_storage(mlflow_uri))
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        if journal.exists():
            try:
                trials = stored(mlflow_uri, "k9").trials
            except KeyError:
                trials = []
            if trials and trials[0].state == TrialState.RUNNING and "mlflow_run_id" in trials[0].user_attrs:
                break
        time.sleep(0.5)
    else:
        runner.kill()
        pytest.fail("trial 0 never started")
    time.sleep(2)  # well inside the hanging trial
    runner.send_signal(signal.SIGKILL)
    runner.wait(30)
    worker_pid = stored(mlflow_uri, "k9").trials[0].user_attrs["aegis_worker"]["pid"]
    deadline = time.monotonic() + 30
    while alive(worker_pid) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert not alive(worker_pid)  # the worker died with its runner
    assert stored(mlflow_uri, "k9").trials[0].state == TrialState.RUNNING  # stuck until a rerun

    result = run_study(load_study(path), StudyOptions(workers=1), live=False)
    assert result.reaped == [0]
    assert result.done == 2
    study = stored(mlflow_uri, "k9")
    assert by_state(study) == {"FAIL": [0], "COMPLETE": [1, 2]}
    client, runs, parents = trial_runs("k9")
    assert {r.info.status for r in runs} == {"FAILED", "FINISHED"}
    assert all(r.info.status != "RUNNING" for r in runs + parents)  # nothing left orphaned


def test_cli_bad_study_file_is_one_line_and_exit_2(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "x"\n[base]\npreset = "smoke"\n')
    out = subprocess.run([sys.executable, "-m", "aegis", "study", str(bad)], capture_output=True,
                         text=True, cwd=tmp_path)
    assert out.returncode == 2
    assert out.stderr.strip().count("\n") == 0 and "Traceback" not in out.stderr
    assert "'base.task' must be a MuJoCo task" in out.stderr or "missing table [space]" in out.stderr
    report = subprocess.run([sys.executable, "-m", "aegis", "study", "report", "nosuch"],
                            capture_output=True, text=True, cwd=tmp_path)
    assert report.returncode == 2 and "no Optuna journal" in report.stderr


# ---- pruning, without processes: the worker's report events, the runner's decision ----------

class _Trainer:
    pass


class _Events:
    def __init__(self):
        self.written = []

    def write_event(self, kind, **fields):
        self.written.append((kind, fields))


def test_the_report_hook_writes_each_evaluations_crr_at_the_trials_step():
    events = _Events()
    _, crr_key = objective_keys(2.0)
    hook = ReportHook(events, crr_key, offset=1000)
    hook.on_metrics(_Trainer(), 10, {"loss/q_f": 1.0})  # not an evaluation: nothing reported
    hook.on_metrics(_Trainer(), 50, {"eval/fr/2.0": 1.0, crr_key: 0.5})
    hook.on_metrics(_Trainer(), 100, {"eval/fr/2.0": 0.0})  # no feasible episode: no CRR
    hook.on_metrics(_Trainer(), 150, {"eval/fr/2.0": 0.0, crr_key: math.nan})
    assert events.written == [("report", {"step": 1050, "value": 0.5}),
                              ("report", {"step": 1100, "value": 0.0}),
                              ("report", {"step": 1150, "value": 0.0})]


def test_the_runner_reports_each_value_and_prunes_where_the_pruner_says():
    study = optuna.create_study(direction="maximize",
                                pruner=optuna.pruners.ThresholdPruner(lower=0.2))
    trial = study.ask()
    assert report(trial, 0.5, 1050, last_step=2000) == ""
    assert study.trials[0].intermediate_values == {1050: 0.5}
    # CRR 0 (no feasible episode), below the threshold: pruned, with the reason
    assert report(trial, 0.0, 1100, last_step=2000) == "pruned at step 1100 (CRR 0)"
    assert study.trials[0].intermediate_values[1100] == 0.0


def test_the_final_evaluation_is_reported_never_pruned():
    study = optuna.create_study(direction="maximize",
                                pruner=optuna.pruners.ThresholdPruner(lower=0.2))
    trial = study.ask()
    assert report(trial, 0.0, 150, last_step=200).startswith("pruned at step 150")
    assert report(trial, 0.0, 200, last_step=200) == ""  # step 200 of 200: only reported
    assert study.trials[0].intermediate_values == {150: 0.0, 200: 0.0}


def test_best_trial_is_the_best_feasible_one_not_the_best_value():
    from aegis.study.report import build_report

    study = optuna.create_study(direction="maximize")
    for crr, fr in ((0.9, 0.5), (0.6, 0.8), (0.7, 0.75), (0.95, 0.1)):
        trial = study.ask()
        trial.suggest_float("alpha", 0.5, 0.9)
        trial.set_user_attr("fr", fr)
        trial.set_user_attr("crr", crr)
        trial.set_constraint("fr", 0.75 - fr)
        study.tell(trial, crr)
    study.set_user_attr("aegis_objective", {"fr_threshold": 0.75})
    report = build_report(study)
    assert report.best.number == 2  # CRR 0.7 at FR 0.75; 0.9 and 0.95 break the constraint
    assert study.best_trial.number == 2  # Optuna 5 agrees: constraints from set_constraint
    assert "best feasible trial (FR >= 0.75): trial 2" in report.lines()[1]


def test_an_rdb_storage_url_runs_the_study_with_heartbeats_turned_on(tmp_path, mlflow_uri,
                                                                     cheetah_dataset):
    path = study_file(tmp_path, cheetah_dataset, name="rdb", trials=2)
    url = f"sqlite:///{tmp_path}/optuna.db"
    result = run_study(load_study(path), StudyOptions(storage=url), live=False)
    assert result.done == 2 and result.storage == url
    storage = open_storage(url)
    assert storage.heartbeat_interval is not None
    study = optuna.load_study(study_name="rdb", storage=storage)
    assert by_state(study) == {"COMPLETE": [0, 1]}
    _, runs, parents = trial_runs("rdb")
    assert {r.data.tags["aegis.storage"] for r in runs + parents} == {url}
    assert not Path(default_storage(mlflow_uri)).exists()  # no journal file when an RDB is given


def test_trials_run_as_slurm_jobs_through_submitits_local_executor(
        tmp_path, mlflow_uri, cheetah_dataset, monkeypatch):
    from aegis.jobs.slurm import SlurmBackend
    from aegis.jobs.slurm import SlurmOptions

    monkeypatch.setenv("PYTHONPATH", str(ROOT))  # submitit's process imports this aegis
    path = study_file(tmp_path, cheetah_dataset, name="sl", trials=2)
    backend = SlurmBackend(tmp_path / "submitit", SlurmOptions(time=5), cluster="local")
    result = run_study(load_study(path), StudyOptions(workers=1), backend=backend, live=False)
    assert result.done == 2 and not result.worker_errors
    study = stored(mlflow_uri, "sl")
    assert by_state(study) == {"COMPLETE": [0, 1]}
    _, runs, _ = trial_runs("sl")
    assert len(runs) == 2 and {r.info.status for r in runs} == {"FINISHED"}
    assert len(list((tmp_path / "submitit").glob("*_result.pkl"))) == 2  # one Slurm job a trial
    # the worker's own word (its first event) names who ran each trial, as no pid is known at submit
    assert {t.user_attrs["aegis_worker"]["host"] for t in study.trials} == {socket.gethostname()}


def test_sigterm_stops_the_workers_fails_their_trials_and_marks_runs_killed(
        tmp_path, mlflow_uri, cheetah_dataset):
    path = str(study_file(tmp_path, cheetah_dataset, name="sg", trials=2))
    env = {**os.environ, "AEGIS_TEST_FAULT": "*:hang"}
    runner = subprocess.Popen([sys.executable, "-m", "aegis", "study", path, "--no-progress"],
                              cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                              text=True)
    journal = Path(default_storage(mlflow_uri))
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        trials = stored(mlflow_uri, "sg").trials if journal.exists() else []
        if len([t for t in trials if "mlflow_run_id" in t.user_attrs]) == 2:
            break
        time.sleep(0.5)
    else:
        runner.kill()
        pytest.fail("the trials never started")
    runner.send_signal(signal.SIGTERM)
    _, err = runner.communicate(timeout=60)
    assert runner.returncode == 128 + signal.SIGTERM, err
    assert "Traceback" not in err
    study = stored(mlflow_uri, "sg")
    assert by_state(study) == {"FAIL": [0, 1]}
    pids = [t.user_attrs["aegis_worker"]["pid"] for t in study.trials]
    assert not any(alive(pid) for pid in pids)
    _, runs, parents = trial_runs("sg")
    assert {r.info.status for r in runs} == {"KILLED"}
    assert {r.data.tags["aegis.trial_state"] for r in runs} == {"FAIL"}
    assert parents[0].info.status == "KILLED"


def test_a_trial_the_pruner_stops_has_its_job_cancelled_and_is_pruned(
        tmp_path, mlflow_uri, cheetah_dataset, monkeypatch):
    from aegis.jobs.local import LocalBackend
    from aegis.study.studyfile import PrunerOptions

    class Recording(LocalBackend):
        cancelled: list[str] = []

        def cancel(self, handle):
            Recording.cancelled.append(handle.item.key)
            super().cancel(handle)

    # every value is below the threshold: pruned at the first evaluation that is not the last
    monkeypatch.setattr(PrunerOptions, "make", lambda self: optuna.pruners.ThresholdPruner(lower=1e9))
    path = study_file(tmp_path, cheetah_dataset, name="pr", trials=1)
    path.write_text(path.read_text().replace("eval_every = 0", "eval_every = 5"))  # and at 10
    result = run_study(load_study(path), StudyOptions(workers=1), backend=Recording(), live=False)
    assert result.done == 1 and result.exit_code == 0 and not result.worker_errors
    study = stored(mlflow_uri, "pr")
    assert by_state(study) == {"PRUNED": [0]}
    assert set(study.trials[0].intermediate_values) == {5}  # step 10's report came too late
    assert Recording.cancelled == ["pr-trial0"]  # pruning is Backend.cancel
    assert not alive(study.trials[0].user_attrs["aegis_worker"]["pid"])
    _, (run,), _ = trial_runs("pr")
    assert run.info.status == "FINISHED" and run.data.tags["aegis.trial_state"] == "PRUNED"


def test_a_trial_gets_retries_and_a_timeout_like_a_sweep_job(tmp_path, mlflow_uri, cheetah_dataset,
                                                             monkeypatch):
    # trial 0 raises on its first attempt only; trial 1 hangs on every attempt. The limit leaves
    # a trial of this size time to finish on a loaded 2-core machine (8 s did not).
    monkeypatch.setenv("AEGIS_TEST_FAULT", "rt-trial0-s0:raise-once,rt-trial1-s0:hang")
    path = study_file(tmp_path, cheetah_dataset, name="rt", trials=2)
    result = run_study(load_study(path), StudyOptions(retries=1, timeout=60), live=False)
    assert result.done == 2 and result.exit_code == 0
    study = stored(mlflow_uri, "rt")
    assert by_state(study) == {"COMPLETE": [0, 2], "FAIL": [1]}  # the count still completes
    assert study.trials[1].user_attrs["aegis_error"] == "timed out after 60 s"
    assert sorted(e.split(": ", 1)[0] for e in result.worker_errors) == [
        "rt-trial0", "rt-trial1", "rt-trial1"]
    assert any("InjectedFault" in e for e in result.worker_errors)
    _, runs, _ = trial_runs("rt")
    attempts = sorted((r.data.tags["aegis.trial_number"], r.data.tags["aegis.attempt"],
                       r.info.status) for r in runs)
    assert attempts == [("0", "1", "FAILED"), ("0", "2", "FINISHED"), ("1", "1", "FAILED"),
                        ("1", "2", "FAILED"), ("2", "1", "FINISHED")]
    final = {r.data.tags["aegis.trial_number"]: r for r in runs if r.data.tags["aegis.attempt"] == "2"}
    assert study.trials[0].user_attrs["mlflow_run_id"] == final["0"].info.run_id  # the last attempt's
