"""aegis against a real MLflow tracking server (infra/ci/mlflow.sh: PostgreSQL behind it, artifacts
proxied): a sweep logs to it over HTTP, `aegis table`, `aegis curves`, `aegis report` and `aegis study report`
read it back, artifacts go up and come back down through the server, and `aegis ui` only prints
links to it. Each test has its own experiment, named uniquely: the server outlives the tests.
What the server keeps of a run, as the SQLite store does (a tracker's params, metrics, artifacts,
finished and stale runs): test_store_contract.

Skipped without a server (AEGIS_TEST_MLFLOW), failed under AEGIS_REQUIRE_SERVICES=1."""

from __future__ import annotations

import csv
import io
import json
import math
import os
import re
import statistics
import subprocess
import sys
import urllib.request
import uuid
from pathlib import Path

import pytest

from sweep_helpers import CHEETAH, cheetah_dataset  # noqa: F401
from test_report import md_rows
from tests.services import service

ROOT = Path(__file__).resolve().parent.parent
pytestmark = pytest.mark.timeout(420)


@pytest.fixture
def server(tmp_path, monkeypatch) -> str:
    """The server's URL, as MLFLOW_TRACKING_URI; the working directory is tmp_path, so anything
    written locally by mistake (an mlflow.db, an mlruns/) would show up there."""
    url = service("mlflow").rstrip("/")
    monkeypatch.setenv("MLFLOW_TRACKING_URI", url)
    monkeypatch.chdir(tmp_path)
    return url


def unique(prefix: str) -> str:
    return f"{prefix}-{uuid.uuid4().hex[:8]}"


def aegis(*args: str, cwd: Path, env_extra: dict[str, str] | None = None,
          timeout: float = 300) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(ROOT), **(env_extra or {})}
    return subprocess.run([sys.executable, "-m", "aegis", *args], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=timeout)


def client_of(url: str):
    from mlflow.tracking import MlflowClient

    return MlflowClient(tracking_uri=url)


def md_cells(text: str) -> dict[str, dict[str, str]]:
    """{task: {column: cell}} of `aegis table`'s markdown table."""
    rows = [[c.strip() for c in line.strip().strip("|").split("|")]
            for line in text.splitlines() if line.startswith("|") and not line.startswith("|-")]
    return {r[0]: dict(zip(rows[0][1:], r[1:])) for r in rows[1:]}


def no_local_store(cwd: Path) -> None:
    """Nothing fell back to a local store or artifact directory."""
    assert not (cwd / "mlflow.db").exists() and not (cwd / "mlruns").exists()
    assert not (cwd / "mlartifacts").exists()


# ---- a sweep on the server, read back --------------------------------------------------------

@pytest.mark.slow
def test_smoke_sweep_logs_to_the_server_and_table_curves_and_report_read_it_back(server, tmp_path,
                                                                          cheetah_dataset):
    experiment = unique("smoke-server")
    env = {"AEGIS_DATA_DIR": str(cheetah_dataset.parent)}
    out = aegis("sweep", str(ROOT / "sweeps" / "smoke.toml"), "--experiment", experiment,
                "--out", str(tmp_path / "runs"), "--no-progress", cwd=tmp_path, env_extra=env)
    assert out.returncode == 0, out.stdout[-2000:] + out.stderr[-2000:]
    # aegis's own summary, without MLflow's "View run ... at" line for every run it ended
    assert "sweep smoke: 4 finished, 0 skipped" in out.stdout and "View run" not in out.stdout

    client = client_of(server)
    exp = client.get_experiment_by_name(experiment)
    assert exp.artifact_location.startswith("mlflow-artifacts:")  # the server's proxy, not a path
    runs = client.search_runs([exp.experiment_id], "tags.\"aegis.kind\" = 'job'")
    (parent,) = client.search_runs([exp.experiment_id], "tags.\"aegis.kind\" = 'sweep'")
    assert parent.info.status == "FINISHED" and parent.data.tags["aegis.sweep"] == "smoke"
    assert sorted(r.info.run_name for r in runs) == [
        f"HalfCheetahVel-a{a}-n8-s{s}" for a in ("0.5", "0.9") for s in (0, 1)]

    # The truth is on disk, written by the workers without MLflow: each job's result.json.
    results = {}
    for path in (tmp_path / "runs").glob("*/*/result.json"):
        results[path.parent.parent.name] = json.loads(path.read_text())
    assert len(results) == 4
    for run in runs:
        assert run.info.status == "FINISHED"
        assert run.data.tags["mlflow.parentRunId"] == parent.info.run_id
        assert run.info.artifact_uri.startswith("mlflow-artifacts:")
        result = results[run.info.run_name]
        assert result["token"] == run.info.run_id  # the attempt the launcher made for it
        for key, value in result["metrics"].items():
            logged = run.data.metrics[key]
            both_nan = math.isnan(logged) and math.isnan(value)
            assert both_nan or logged == pytest.approx(value, rel=1e-6), key
        steps = [m.step for m in client.get_metric_history(run.info.run_id, "loss/q_f")]
        assert steps == [20, 40, 60, 80, 100]  # every batch the launcher relayed arrived
        artifacts = {a.path for a in client.list_artifacts(run.info.run_id)}
        assert artifacts >= {"config.json", "job.log", "checkpoint.pt", "eval.csv", "metrics.json"}

    # A rerun finds the FINISHED runs on the server and skips every job.
    again = aegis("sweep", str(ROOT / "sweeps" / "smoke.toml"), "--experiment", experiment,
                  "--out", str(tmp_path / "runs"), "--no-progress", cwd=tmp_path, env_extra=env)
    assert again.returncode == 0, again.stdout[-2000:] + again.stderr[-2000:]
    assert "0 finished, 4 skipped (already FINISHED)" in again.stdout
    assert len(client.search_runs([exp.experiment_id], "tags.\"aegis.kind\" = 'job'")) == 4

    # Artifacts come back down through the server, byte for byte.
    run = runs[0]
    job_dir = next((tmp_path / "runs" / run.info.run_name).iterdir())
    for name in ("eval.csv", "metrics.json", "checkpoint.pt"):
        got = Path(client.download_artifacts(run.info.run_id, name, str(tmp_path / "down")))
        assert got.read_bytes() == (job_dir / name).read_bytes(), name

    # aegis table: FR and CRR at delta0 = 2 as mean ± std over the two seeds, from the server.
    table = aegis("table", "--experiment", experiment, "--by", "alpha", "--format", "csv",
                  cwd=tmp_path)
    assert table.returncode == 0, table.stderr
    rows = {(r["task"], r["alpha"], r["metric"]): r
            for r in csv.DictReader(io.StringIO(table.stdout))}
    for alpha in ("0.5", "0.9"):
        mine = [results[f"HalfCheetahVel-a{alpha}-n8-s{s}"]["metrics"] for s in (0, 1)]
        fr = [m["eval/fr/2.0"] for m in mine]
        row = rows[("HalfCheetahVel", alpha, "FR")]
        assert row["n"] == "2" and row["gap"] == ""
        assert float(row["mean"]) == pytest.approx(statistics.mean(fr))
        assert float(row["std"]) == pytest.approx(statistics.stdev(fr))
        crr = [m["eval/crr/2.0"] for m in mine if not math.isnan(m["eval/crr/2.0"])]
        row = rows[("HalfCheetahVel", alpha, "CRR")]
        assert row["n"] == str(len(crr))
        if crr:  # CRR is over the feasible episodes; a seed with none is left out
            assert float(row["mean"]) == pytest.approx(statistics.mean(crr))
        else:
            assert row["gap"] == "n/f"
    md = aegis("table", "--experiment", experiment, "--by", "alpha", cwd=tmp_path)
    assert md.returncode == 0, md.stderr
    assert md.stdout.startswith(f"Experiment {experiment}, by alpha")
    cells = md_cells(md.stdout)["HalfCheetahVel"]
    assert set(cells) == {"α=0.5 FR", "α=0.5 CRR", "α=0.9 FR", "α=0.9 CRR"}
    for alpha in ("0.5", "0.9"):
        mean = float(rows[("HalfCheetahVel", alpha, "FR")]["mean"])
        assert cells[f"α={alpha} FR"].startswith(f"{mean:.2f} ± ")

    # aegis curves: the per-config curves, logged on the parent run through the server's proxy.
    curves = aegis("curves", "--experiment", experiment, "--metric", "eval/fr", "--out",
                   str(tmp_path / "curves"), cwd=tmp_path)
    assert curves.returncode == 0, curves.stderr
    assert f"logged both on the sweep's parent run {parent.info.run_id}" in curves.stdout
    local = (tmp_path / "curves" / "curves.csv").read_text()
    last = {}
    for r in csv.DictReader(io.StringIO(local)):
        last[r["group"]] = r  # rows are in step order: the last one is the final evaluation
    for alpha in ("0.5", "0.9"):
        fr = [results[f"HalfCheetahVel-a{alpha}-n8-s{s}"]["metrics"]["eval/fr/2.0"] for s in (0, 1)]
        assert float(last[f"HalfCheetahVel a={alpha}"]["mean"]) == pytest.approx(
            statistics.mean(fr))
    down = client.download_artifacts(parent.info.run_id, "curves/curves.csv", str(tmp_path / "c"))
    assert Path(down).read_text() == local

    # aegis report: Table 4's HalfCheetahVel cells from the server, its files logged back on the
    # sweep's parent run through the proxy.
    report = aegis("report", "--experiment", experiment, "--out", str(tmp_path / "rep" / "repro.md"),
                   "--resamples", "500", cwd=tmp_path)
    assert report.returncode == 0, report.stderr
    t4 = md_rows((tmp_path / "rep" / "repro.md").read_text(), "Table 4")
    for alpha in ("0.5", "0.9"):
        fr = statistics.mean(results[f"HalfCheetahVel-a{alpha}-n8-s{s}"]["metrics"]["eval/fr/2.0"]
                             for s in (0, 1))
        cell, paper = t4[("HalfCheetahVel", alpha)][:2]
        assert cell.startswith(f"{fr:.2f} ± ") and " (2; " in cell and paper == "1.00"
    logged = {a.path for a in client.list_artifacts(parent.info.run_id, "report")}
    assert "report/repro.md" in logged
    table4 = client.download_artifacts(parent.info.run_id, "report/repro/table4.csv", str(tmp_path / "r"))
    assert Path(table4).read_text() == (tmp_path / "rep" / "repro" / "table4.csv").read_text()
    no_local_store(tmp_path)


# ---- aegis ui --------------------------------------------------------------------------------

def test_ui_prints_links_to_the_server_and_starts_nothing(server, tmp_path, monkeypatch, capsys):
    from aegis.cli import main
    from aegis.cli import ui

    name, sweep = unique("ui-server"), unique("sw")
    client = client_of(server)
    eid = client.create_experiment(name)
    parent = client.create_run(eid, run_name=sweep,
                               tags={"aegis.kind": "sweep", "aegis.sweep": sweep})
    client.create_run(eid, run_name=f"{CHEETAH}-s0", tags={
        "mlflow.parentRunId": parent.info.run_id, "aegis.kind": "job", "aegis.sweep": sweep})

    def refuse(*args, **kwargs):
        raise AssertionError(f"aegis ui started a process against a server: {args}")

    monkeypatch.setattr(ui.subprocess, "Popen", refuse)
    assert main(["ui", "--no-browser"]) == 0
    out = capsys.readouterr().out
    assert f"MLflow UI: {server}\n" in out
    links = dict(re.findall(r"^  (.+?): (http\S+)$", out, re.M))
    assert links[f"experiment {name}: jobs"] == ui.runs_url(server, eid, ui.kind_filter("job"))
    assert links[f"  sweep {sweep}"] == ui.runs_url(server, eid, ui.kind_filter("job", sweep))
    assert links[f"  sweep {sweep}"].startswith(f"{server}/#/experiments/{eid}/runs?searchFilter=")
    # The link's page is the server's UI itself.
    with urllib.request.urlopen(links[f"  sweep {sweep}"].split("#")[0], timeout=30) as response:
        assert response.status == 200 and b"<html" in response.read(2000).lower()
    no_local_store(tmp_path)


# ---- a study on the server, and its report ---------------------------------------------------

@pytest.mark.slow
def test_study_trials_log_to_the_server_and_the_report_uploads_its_plots(server, tmp_path,
                                                                         cheetah_dataset, capsys):
    import optuna

    from aegis.cli import main
    from aegis.study.runner import StudyOptions, run_study
    from aegis.study.storage import open_storage
    from aegis.study.studyfile import load_study
    from test_study import study_file

    name = unique("study-server")
    path = study_file(tmp_path, cheetah_dataset, name=name, trials=2)
    result = run_study(load_study(path), StudyOptions(), live=False)
    assert result.exit_code == 0 and result.done == 2
    journal = tmp_path / "optuna-journal.log"  # a server URI: the journal in the working directory
    study = optuna.load_study(study_name=name, storage=open_storage(str(journal)))

    client = client_of(server)
    exp = client.get_experiment_by_name(name)
    trials = client.search_runs([exp.experiment_id], "tags.\"aegis.kind\" = 'trial'")
    (parent,) = client.search_runs([exp.experiment_id], "tags.\"aegis.kind\" = 'study'")
    assert sorted(r.data.tags["aegis.trial_number"] for r in trials) == ["0", "1"]
    for run in trials:
        trial = study.trials[int(run.data.tags["aegis.trial_number"])]
        assert run.info.status == "FINISHED"
        assert trial.user_attrs["mlflow_run_id"] == run.info.run_id
        assert run.data.tags["mlflow.parentRunId"] == parent.info.run_id
        assert float(run.data.params["alpha"]) == pytest.approx(trial.params["alpha"])
        assert run.data.metrics["objective/fr"] == pytest.approx(trial.user_attrs["fr"])

    capsys.readouterr()
    assert main(["study", "report", str(path)]) == 0
    out = capsys.readouterr().out
    assert out.startswith(f"study {name} (constrained): 2 complete, 0 pruned, 0 failed\n")
    assert f"(artifact of run {parent.info.run_id})" in out
    logged = {a.path for a in client.list_artifacts(parent.info.run_id, "report")}
    assert logged == {"report/history.png", "report/importance.png"}
    local = tmp_path / "runs" / "studies" / name / "report"
    for plot in ("history.png", "importance.png"):
        got = client.download_artifacts(parent.info.run_id, f"report/{plot}", str(tmp_path / "d"))
        assert Path(got).read_bytes() == (local / plot).read_bytes()
    no_local_store(tmp_path)
