"""`aegis table`: cells from fabricated runs (values worked out by hand), gaps, renderings that parse
back, the paper's numbers, and a round trip through a real MLflow store."""

from __future__ import annotations

import csv
import io
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from aegis.cli import main
from aegis.errors import ConfigError, DataError
from aegis.reference import read_csv
from aegis.tables import (JobRun, build_table, cell_texts, average_texts, render_csv,
                          render_latex, render_md, select_runs)
from aegis.tables.build import varying_params

ROOT = Path(__file__).resolve().parents[1]
HC, SW = "HalfCheetahVel", "SwimmerVel"


def job(task, alpha, seed, fr=None, crr=None, status="FINISHED", penalty=8.0, method="aegis",
        start=0, digest=None, budget="2.0"):
    """A job run as the launcher tags it; fr None means no eval metrics were logged."""
    metrics = {} if fr is None else {f"eval/fr/{budget}": fr, f"eval/crr/{budget}": crr}
    name = f"{task}-a{alpha:g}-n{penalty:g}-s{seed}" + ("" if method == "aegis" else f"-{method}")
    return JobRun(
        run_id=f"{name}-{status}-{start}", name=name, status=status, start_time=start,
        params={"alpha": str(alpha), "penalty": str(penalty), "seed": str(seed), "method": method},
        tags={"aegis.kind": "job", "aegis.task": task, "aegis.method": method,
              "aegis.config_digest": digest or f"{task}/{alpha}/{penalty}/{seed}/{method}"},
        metrics=metrics)


def alpha_runs():
    """HalfCheetahVel at alpha 0.9: FR 1.0, 0.9, 0.95 -> mean 0.95, sample std 0.05;
    CRR 0.8, 0.6, NaN -> 0.70 ± 0.14 (2), seed 2 n/f. At alpha 0.5: seed 0 FR 0.5 CRR 0.3,
    seed 1 FAILED, seed 2 never ran. SwimmerVel at 0.9: FR 0.2, 0.4, 0.3 (std 0.1), CRR all NaN;
    at 0.5: every seed FINISHED, FR 0.6, 0.7, 0.8, CRR 0.1, 0.2, 0.3."""
    nan = math.nan
    return [
        job(HC, 0.9, 0, 1.0, 0.8), job(HC, 0.9, 1, 0.9, 0.6), job(HC, 0.9, 2, 0.95, nan),
        job(HC, 0.5, 0, 0.5, 0.3), job(HC, 0.5, 1, status="FAILED"),
        job(SW, 0.9, 0, 0.2, nan), job(SW, 0.9, 1, 0.4, nan), job(SW, 0.9, 2, 0.3, nan),
        job(SW, 0.5, 0, 0.6, 0.1), job(SW, 0.5, 1, 0.7, 0.2), job(SW, 0.5, 2, 0.8, 0.3),
    ]


def test_cells_are_mean_sample_std_and_seed_count():
    table = build_table(alpha_runs(), "alpha")
    assert table.tasks == (HC, SW)
    assert table.levels == ("0.5", "0.9")
    assert cell_texts(table, HC, "0.9") == ("0.95 ± 0.05 (3)", "0.70 ± 0.14 (2)")
    assert cell_texts(table, SW, "0.9") == ("0.30 ± 0.10 (3)", "n/f")
    assert cell_texts(table, SW, "0.5") == ("0.70 ± 0.10 (3)", "0.20 ± 0.10 (3)")
    # A single seed has no std.
    assert cell_texts(table, HC, "0.5") == ("0.50 (1)", "0.30 (1)")


def test_average_row_is_the_mean_of_per_task_means_and_names_its_tasks():
    table = build_table(alpha_runs(), "alpha")
    # FR at 0.9: (0.95 + 0.30) / 2 = 0.625; CRR at 0.9: only HalfCheetahVel has one (0.70).
    avg = table.average["0.9"]
    assert avg.fr == pytest.approx(0.625) and avg.fr_tasks == (HC, SW)
    assert avg.crr == pytest.approx(0.70) and avg.crr_tasks == (HC,)
    # At 0.5: FR (0.5 + 0.7) / 2 = 0.6, CRR (0.3 + 0.2) / 2 = 0.25.
    assert average_texts(table, "0.5") == ("0.60 (2 tasks)", "0.25 (2 tasks)")
    text = render_md(table)
    assert ("Average: mean over tasks of the per-task means, over HalfCheetahVel, SwimmerVel "
            "(except α=0.9 CRR: HalfCheetahVel only).") in text


def test_gaps_are_named_never_zero():
    runs = alpha_runs() + [job(SW, 0.7, 0, status="KILLED"), job(SW, 0.7, 1, status="RUNNING")]
    table = build_table(runs, "alpha")
    # No FINISHED run at all: a dash, not 0.00.
    assert cell_texts(table, SW, "0.7") == ("—", "—")
    assert table.average["0.7"].fr_tasks == ()  # HalfCheetahVel 0.7 never ran either
    assert average_texts(table, "0.7") == ("—", "—")
    notes = table.notes
    assert ("HalfCheetahVel α=0.5: seed 1 FAILED (run HalfCheetahVel-a0.5-n8-s1); "
            "seed 2 missing (no run)") in notes
    assert "HalfCheetahVel α=0.9: CRR n/f (no feasible episode) for seed 2" in notes
    assert "SwimmerVel α=0.9: CRR n/f (no feasible episode) for seed 0, 1, 2" in notes
    assert ("SwimmerVel α=0.7: seed 0 KILLED (run SwimmerVel-a0.7-n8-s0); seed 1 RUNNING "
            "(run SwimmerVel-a0.7-n8-s1); seed 2 missing (no run)") in notes
    assert "HalfCheetahVel α=0.7: seed 0 missing (no run); seed 1 missing (no run); " \
           "seed 2 missing (no run)" in notes
    md = render_md(table)
    assert "0.00" not in md
    assert "\nGaps (the jobs expected are every task x level x seed seen in the runs):\n" in md
    assert "\n- SwimmerVel α=0.7: seed 0 KILLED" in md


def test_a_retried_job_counts_its_finished_run_and_a_duplicate_counts_once():
    runs = [job(HC, 0.9, 0, status="FAILED", start=1), job(HC, 0.9, 0, 0.5, 0.5, start=2),
            job(HC, 0.9, 1, 0.2, 0.2, start=1), job(HC, 0.9, 1, 0.4, 0.4, start=5)]
    table = build_table(runs, "alpha")
    # seed 0: the retry's 0.5; seed 1: two FINISHED runs of one digest -> only the latest (0.4).
    assert cell_texts(table, HC, "0.9")[0] == "0.45 ± 0.07 (2)"
    assert table.notes == ()
    [warning] = table.warnings
    assert warning.startswith("HalfCheetahVel α=0.9 seed 1: 2 FINISHED runs of one job")
    assert "counted once (latest, HalfCheetahVel-a0.9-n8-s1-FINISHED-5)" in warning


def test_cells_pooling_different_configs_warn_and_where_narrows():
    runs = [job(HC, 0.9, 0, 1.0, 0.5, penalty=8.0), job(HC, 0.9, 0, 0.0, 0.1, penalty=4.0)]
    table = build_table(runs, "alpha")
    assert any("pools runs whose params differ: penalty (4, 8)" in w for w in table.warnings)
    narrowed = build_table(select_runs(runs, ["penalty=8"]), "alpha")  # '8' matches '8.0'
    assert cell_texts(narrowed, HC, "0.9") == ("1.00 (1)", "0.50 (1)")
    assert narrowed.warnings == ()
    with pytest.raises(ConfigError, match="--where: no job run has param 'tau'"):
        select_runs(runs, ["tau=0.9"])
    with pytest.raises(ConfigError, match="--where must be KEY=VALUE, got 'penalty'"):
        select_runs(runs, ["penalty"])


def test_a_run_recorded_before_a_field_existed_reads_as_its_value_then():
    old, new = job(HC, 0.9, 0, 1.0, 0.5), job(HC, 0.9, 1, 1.0, 0.7)
    new = JobRun(**{**new.__dict__, "params": {**new.params, "candidate_pick": "q_r"}})
    other = JobRun(**{**job(HC, 0.9, 2, 0.0, 0.1).__dict__,
                      "params": {**new.params, "seed": "2", "candidate_pick": "first_feasible"}})
    # the run without the param ran with its default, q_r: no pooling warning, --where keeps it
    assert build_table([old, new], "alpha").warnings == ()
    assert [r.seed for r in select_runs([old, new, other], ["candidate_pick=q_r"])] == ["0", "1"]
    assert "candidate_pick (first_feasible, q_r)" in varying_params([old, new, other], ("seed",))
    # how a run stores is not what it computes; a param a run lacks reads 'unset', not blank
    kept = JobRun(**{**new.__dict__, "params": {**new.params, "keep_checkpoints": "True", "tau_x": "1"}})
    assert varying_params([old, kept], ("seed",)) == "tau_x (1, unset)"


def test_levels_are_canonical_numbers():
    runs = [job(HC, 0.9, 0, 1.0, 0.5), job(HC, 0.90, 1, 1.0, 0.7)]
    runs[1] = JobRun(**{**runs[1].__dict__, "params": {**runs[1].params, "alpha": "0.90"}})
    table = build_table(runs, "penalty")
    assert table.levels == ("8",)
    assert "n=8 FR" in render_md(table)
    assert build_table(runs, "alpha").levels == ("0.9",)


def test_budget_picks_the_metric_and_an_absent_budget_names_the_logged_ones():
    runs = [job(HC, 0.9, 0, 0.3, 0.2, budget="4.0")]
    assert cell_texts(build_table(runs, "alpha", budget=4), HC, "0.9") == ("0.30 (1)", "0.20 (1)")
    with pytest.raises(DataError, match=r"no FINISHED job run logged eval/fr/2.0; budgets logged: 4.0"):
        build_table(runs, "alpha")


def test_paper_numbers_sit_beside_the_right_cells():
    paper = read_csv("paper_tables.csv")
    table = build_table(alpha_runs() + [job("HopperVel", 0.9, 0, 1.0, 0.5)], "alpha", paper_rows=paper)
    assert cell_texts(table, HC, "0.9") == ("0.95 ± 0.05 (3) [1.00]", "0.70 ± 0.14 (2) [0.84]")
    assert cell_texts(table, SW, "0.5") == ("0.70 ± 0.10 (3) [0.43]", "0.20 ± 0.10 (3) [0.20]")
    # A task the paper does not report.
    assert cell_texts(table, "HopperVel", "0.9") == ("1.00 (1) [—]", "0.50 (1) [—]")
    # The paper's average over the same tasks as ours: FR at 0.5 over HC, SW = (1.00 + 0.43) / 2.
    assert table.average["0.5"].paper_fr == pytest.approx(0.715)
    # ...and none where one of our tasks is not in the paper.
    assert table.average["0.9"].paper_fr is None

    penalty = build_table([job(HC, 0.9, 0, 1.0, 0.8, penalty=12.0)], "penalty", paper_rows=paper)
    assert cell_texts(penalty, HC, "12") == ("1.00 (1) [1.00]", "0.80 (1) [0.82]")
    method = build_table([job(SW, 0.9, 0, 0.9, 0.1), job(SW, 0.9, 0, 0.9, 0.1, method="idql-saute")],
                         "method", paper_rows=paper)
    assert method.levels == ("idql-saute", "aegis")  # the paper's column order
    assert cell_texts(method, SW, "idql-saute") == ("0.90 (1) [0.95]", "0.10 (1) [0.05]")
    assert cell_texts(method, SW, "aegis") == ("0.90 (1) [0.91]", "0.10 (1) [0.20]")
    # An empty CRR in the paper is its n/f.
    rows = [{"table": "table4", "task": HC, "setting": "alpha", "value": "0.9", "fr": "0.00", "crr": ""}]
    assert cell_texts(build_table([job(HC, 0.9, 0, 1.0, 0.8)], "alpha", paper_rows=rows),
                      HC, "0.9") == ("1.00 (1) [0.00]", "0.80 (1) [n/f]")


def _md_cells(text: str) -> dict[str, list[str]]:
    lines = [ln for ln in text.splitlines() if ln.startswith("|") and not ln.startswith("|-")]
    rows = [[c.strip() for c in ln.strip("|").split("|")] for ln in lines]
    header = rows[0]
    return {r[0]: dict(zip(header, r)) for r in rows[1:]} | {"_header": header}


def test_markdown_parses_back():
    cells = _md_cells(render_md(build_table(alpha_runs(), "alpha")))
    assert cells["_header"] == ["Task", "α=0.5 FR", "α=0.5 CRR", "α=0.9 FR", "α=0.9 CRR"]
    assert cells[HC]["α=0.9 FR"] == "0.95 ± 0.05 (3)"
    assert cells[SW]["α=0.9 CRR"] == "n/f"
    assert cells["Average"]["α=0.9 FR"] == "0.62 (2 tasks)"  # 0.625 rounds half to even


def test_csv_reads_back_to_the_numbers():
    text = render_csv(build_table(alpha_runs(), "alpha", paper_rows=read_csv("paper_tables.csv")))
    rows = list(csv.DictReader(io.StringIO(text)))
    by_key = {(r["task"], r["alpha"], r["metric"]): r for r in rows}
    assert len(rows) == 2 * 2 * 2 + 2 * 2  # tasks x levels x metrics, plus the average rows
    fr = by_key[(HC, "0.9", "FR")]
    assert float(fr["mean"]) == pytest.approx(0.95) and float(fr["std"]) == pytest.approx(0.05)
    assert fr["n"] == "3" and fr["gap"] == "" and float(fr["paper"]) == 1.0
    crr = by_key[(SW, "0.9", "CRR")]
    assert (crr["mean"], crr["n"], crr["gap"], float(crr["paper"])) == ("", "0", "n/f", 0.20)
    avg = by_key[("Average", "0.9", "FR")]
    assert float(avg["mean"]) == pytest.approx(0.625) and avg["n"] == "2"


def test_latex_rows_parse_back():
    text = render_latex(build_table(alpha_runs(), "alpha"))
    assert text.startswith(r"\begin{tabular}{l cc cc}")
    rows = [ln.removesuffix(r" \\").split(" & ") for ln in text.splitlines()
            if ln.endswith(r" \\") and not ln.startswith(("Task", " &"))]
    table = {r[0]: r[1:] for r in rows}
    assert table[HC] == ["0.50 (1)", "0.30 (1)", r"0.95 $\pm$ 0.05 (3)", r"0.70 $\pm$ 0.14 (2)"]
    assert table[SW][3] == "n/f"
    assert r"\multicolumn{2}{c}{$\alpha$=0.9}" in text
    assert "% HalfCheetahVel α=0.5: seed 1 FAILED" in text


# ---- intervals ----------------------------------------------------------------------------------

def with_episodes(run, feasible, reward, budget=2.0):
    """`run` with an eval.csv's episodes at `budget` (normalized reward returns `reward`)."""
    from aegis.episodes import Episodes

    n = len(feasible)
    episodes = Episodes(np.full(n, budget), np.array(feasible, dtype=bool), np.zeros(n),
                        np.array(reward, dtype=float), np.zeros(n))
    return JobRun(**{**run.__dict__, "episodes": episodes})


def test_intervals_resample_episodes_where_every_run_has_them():
    from aegis.intervals import Bootstrap

    # One seed, episodes feasible (1, 0): FR's replicates are 0, 1/2, 1 -> 95% interval [0, 1].
    # CRR is defined when episode 0 is drawn, and is then always its 0.6.
    one = [with_episodes(job(HC, 0.9, 0, 0.5, 0.6), [1, 0], [0.6, 0.9])]
    table = build_table(one, "alpha", bootstrap=Bootstrap())
    assert cell_texts(table, HC, "0.9") == ("0.50 (1; 0.00–1.00)", "0.60 (1; 0.60–0.60)")
    assert table.cells[(HC, "0.9")].interval_over == "seeds and episodes"
    text = render_md(table)
    assert "lo–hi after the seed count: a percentile-bootstrap interval of the mean, resampling " \
           "seeds and episodes (aegis.intervals)." in text
    rows = {(r["task"], r["metric"]): r for r in csv.DictReader(io.StringIO(render_csv(table)))}
    assert (rows[(HC, "FR")]["low"], rows[(HC, "FR")]["high"], rows[(HC, "FR")]["interval"]) == (
        "0.0", "1.0", "seeds and episodes")
    assert rows[("Average", "FR")]["low"] == ""  # the average row has no interval
    assert r"0.50 (1; 0.00--1.00)" in render_latex(table)
    # Without bootstrap settings the cells are as before.
    assert cell_texts(build_table(one, "alpha"), HC, "0.9") == ("0.50 (1)", "0.60 (1)")


def test_a_run_without_episodes_or_disagreeing_ones_falls_back_to_the_seeds():
    from aegis.intervals import Bootstrap

    runs = [with_episodes(job(HC, 0.9, 0, 1.0, 0.8), [1, 1], [0.8, 0.8]), job(HC, 0.9, 1, 0.6, 0.4),
            # eval.csv says FR 0.5, the logged metric 1.0: trust neither for the episodes.
            with_episodes(job(SW, 0.9, 0, 1.0, 0.2), [1, 0], [0.2, 0.3]),
            with_episodes(job(SW, 0.9, 1, 0.5, 0.1), [1, 0], [0.1, 0.3])]
    table = build_table(runs, "alpha", bootstrap=Bootstrap())
    # Seeds only, two values: the interval is their min and max (test_intervals).
    assert cell_texts(table, HC, "0.9") == ("0.80 ± 0.28 (2; 0.60–1.00)", "0.60 ± 0.28 (2; 0.40–0.80)")
    assert table.cells[(HC, "0.9")].interval_over == "seeds"
    assert table.cells[(SW, "0.9")].interval_over == "seeds"
    assert table.warnings == (f"{SW} α=0.9: eval.csv disagrees with the logged eval/fr/2.0 or "
                              f"eval/crr/2.0 of {SW}-a0.9-n8-s0; intervals over the seeds' values only",)
    assert "resampling seeds (aegis.intervals)" in render_md(table)
    mixed = build_table(runs[:2] + [with_episodes(job(SW, 0.9, 0, 0.5, 0.2), [1, 0], [0.2, 0.3])],
                        "alpha", bootstrap=Bootstrap())
    assert (f"resampling seeds and episodes, except {HC} α=0.9 (seeds only: a run there lacks "
            "its eval.csv or disagrees with it)") in render_md(mixed)


def test_table_intervals_from_mlflow_read_each_runs_eval_csv(tmp_path, monkeypatch, capsys):
    from mlflow.tracking import MlflowClient

    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    client = MlflowClient(tracking_uri=uri)
    eid = client.create_experiment("ep", artifact_location=(tmp_path / "art").as_uri())
    for seed, feasible in ((0, [1, 0]), (1, [1, 1])):
        run = client.create_run(eid, run_name=f"{HC}-a0.9-n8-s{seed}", tags={
            "aegis.kind": "job", "aegis.task": HC, "aegis.method": "aegis",
            "aegis.config_digest": f"d{seed}"})
        rid = run.info.run_id
        for key, value in {"alpha": 0.9, "penalty": 8.0, "seed": seed, "method": "aegis"}.items():
            client.log_param(rid, key, value)
        client.log_metric(rid, "eval/fr/2.0", sum(feasible) / 2)
        client.log_metric(rid, "eval/crr/2.0", 0.5)
        path = tmp_path / f"s{seed}" / "eval.csv"
        path.parent.mkdir()
        path.write_text("budget,feasible,reward_return,reward_return_normalized,cost_return\n"
                        + "".join(f"2.0,{bool(f)},1.0,0.5,0.0\n" for f in feasible))
        client.log_artifact(rid, str(path))
        client.set_terminated(rid)
    monkeypatch.setenv("MLFLOW_TRACKING_URI", uri)
    capsys.readouterr()
    assert main(["table", "--experiment", "ep", "--by", "alpha", "--format", "csv"]) == 0
    out, err = capsys.readouterr()
    row = next(r for r in csv.DictReader(io.StringIO(out)) if r["task"] == HC and r["metric"] == "FR")
    # Seeds' episodes (1, 0) and (1, 1); the mean is the logged 0.75. A slot gives FR 1 with
    # chance 1/2 + 1/2 * 1/4 = 5/8, so a replicate is 1 with chance 25/64, far above 2.5%: the
    # upper end is exactly 1. Seeds alone (0.5, 1.0) would put the lower end at 0.5.
    assert row["interval"] == "seeds and episodes" and float(row["mean"]) == 0.75
    assert 0.0 <= float(row["low"]) < 0.5 and float(row["high"]) == 1.0
    assert "Downloading artifacts" not in err
    assert main(["table", "--experiment", "ep", "--by", "alpha", "--resamples", "0"]) == 0
    cells = _md_cells(capsys.readouterr().out)[HC]
    assert (cells["α=0.9 FR"], cells["α=0.9 CRR"]) == ("0.75 ± 0.35 (2)", "0.50 ± 0.00 (2)")
    assert main(["table", "--experiment", "ep", "--by", "alpha", "--confidence", "1.5"]) == 2
    assert capsys.readouterr().err == ("aegis table: error: --confidence must lie strictly between "
                                       "0 and 1, got 1.5\n")


# ---- through MLflow -----------------------------------------------------------------------------

def make_store(uri: str) -> None:
    """Experiment 'grid' (a sweep parent, jobs with known metrics) and 'empty' (no job runs)."""
    from mlflow.tracking import MlflowClient

    client = MlflowClient(tracking_uri=uri)
    eid = client.create_experiment("grid")
    parent = client.create_run(eid, run_name="grid", tags={"aegis.kind": "sweep", "aegis.sweep": "grid"})
    jobs = [(HC, 0.9, 0, 1.0, 0.8, "FINISHED"), (HC, 0.9, 1, 0.9, 0.6, "FINISHED"),
            (HC, 0.5, 0, 0.5, math.nan, "FINISHED"), (HC, 0.5, 1, None, None, "FAILED")]
    for task, alpha, seed, fr, crr, status in jobs:
        run = client.create_run(eid, run_name=f"{task}-a{alpha}-n8-s{seed}", tags={
            "mlflow.parentRunId": parent.info.run_id, "aegis.kind": "job", "aegis.sweep": "grid",
            "aegis.task": task, "aegis.method": "aegis",
            "aegis.config_digest": f"{alpha}-{seed}"})
        for key, value in {"alpha": alpha, "penalty": 8.0, "seed": seed, "method": "aegis"}.items():
            client.log_param(run.info.run_id, key, value)
        if fr is not None:
            client.log_metric(run.info.run_id, "eval/fr/2.0", 0.0, step=10)  # an earlier eval
            client.log_metric(run.info.run_id, "eval/fr/2.0", fr, step=20)
            client.log_metric(run.info.run_id, "eval/crr/2.0", crr, step=20)
        client.set_terminated(run.info.run_id, status)
    client.set_terminated(parent.info.run_id)
    client.create_experiment("empty")


@pytest.fixture(scope="module")
def store(tmp_path_factory) -> str:
    uri = f"sqlite:///{tmp_path_factory.mktemp('store') / 'mlflow.db'}"
    make_store(uri)
    return uri


def test_table_reads_mlflow_in_a_subprocess(store):
    env = {**os.environ, "MLFLOW_TRACKING_URI": store}
    out = subprocess.run([sys.executable, "-m", "aegis", "table", "--experiment", "grid",
                          "--by", "alpha", "--sweep", "grid", "--paper"],
                         cwd=ROOT, env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    cells = _md_cells(out.stdout)
    # The latest value of each metric is the final evaluation (step 20, not the step-10 0.0).
    # No run has an eval.csv, so the interval resamples the two seeds' values: the replicate
    # means are 0.9, 0.95, 1.0 with chances 1/4, 1/2, 1/4, so its 2.5% and 97.5% quantiles are
    # the two values themselves. One seed has no interval.
    assert cells[HC]["α=0.9 FR"] == "0.95 ± 0.07 (2; 0.90–1.00) [1.00]"
    assert cells[HC]["α=0.9 CRR"] == "0.70 ± 0.14 (2; 0.60–0.80) [0.84]"
    assert cells[HC]["α=0.5 FR"] == "0.50 (1) [1.00]"
    assert cells[HC]["α=0.5 CRR"] == "n/f [0.96]"
    assert "- HalfCheetahVel α=0.5: seed 1 FAILED (run HalfCheetahVel-a0.5-n8-s1); " \
           "CRR n/f (no feasible episode) for seed 0" in out.stdout
    assert out.stdout.startswith("Experiment grid, sweep grid, by alpha")


def test_table_csv_in_process(store, monkeypatch, capsys):
    monkeypatch.setenv("MLFLOW_TRACKING_URI", store)
    assert main(["table", "--experiment", "grid", "--by", "alpha", "--format", "csv"]) == 0
    captured = capsys.readouterr()
    rows = {(r["task"], r["alpha"], r["metric"]): r for r in csv.DictReader(io.StringIO(captured.out))}
    assert float(rows[(HC, "0.9", "FR")]["mean"]) == pytest.approx(0.95)
    assert "seed 1 FAILED" in captured.err  # the notes go to stderr with csv


@pytest.mark.parametrize("argv, message", [
    (["--experiment", "nope", "--by", "alpha"],
     "aegis table: error: no MLflow experiment 'nope' at {uri}; experiments there: Default, empty, grid"),
    (["--experiment", "empty", "--by", "alpha"],
     "aegis table: error: experiment 'empty' has no job runs (runs tagged aegis.kind=job)"),
    (["--experiment", "grid", "--by", "alpha", "--sweep", "other"],
     "aegis table: error: experiment 'grid' has no job runs of sweep 'other'; sweeps there: grid"),
    (["--experiment", "grid", "--by", "alpha", "--budget", "3"],
     "aegis table: error: no FINISHED job run logged eval/fr/3.0; budgets logged: 2.0 "
     "(pick one with --budget)"),
])
def test_cli_errors_are_one_line_exit_2(store, monkeypatch, capsys, argv, message):
    monkeypatch.setenv("MLFLOW_TRACKING_URI", store)
    assert main(["table", *argv]) == 2
    err = capsys.readouterr().err
    assert err == message.format(uri=store) + "\n"


def test_bad_by_and_missing_store_are_one_line(tmp_path, monkeypatch, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["table", "--experiment", "x", "--by", "tau"])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "argument --by: invalid choice: 'tau'" in err
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    monkeypatch.chdir(tmp_path)
    assert main(["table", "--experiment", "x", "--by", "alpha"]) == 2
    assert capsys.readouterr().err == (f"aegis table: error: no MLflow store at {tmp_path / 'mlflow.db'} "
                                       "(set MLFLOW_TRACKING_URI or run where the sweep ran)\n")
    assert not (tmp_path / "mlflow.db").exists()  # nothing created
    (tmp_path / "mlflow.db").write_text("not a database")
    assert main(["table", "--experiment", "x", "--by", "alpha"]) == 2
    assert capsys.readouterr().err == (
        f"aegis table: error: cannot read the MLflow store sqlite:///{tmp_path / 'mlflow.db'}: "
        "(sqlite3.DatabaseError) file is not a database\n")


def test_by_uniform_weights_puts_the_control_beside_aegis_and_has_no_paper_column():
    def control(seed, uniform, fr, crr):
        run = job(HC, 0.9, seed, fr, crr, digest=f"{seed}/{uniform}")
        return JobRun(**{**run.__dict__, "params": {**run.params, "uniform_weights": str(uniform)}})

    runs = [control(0, False, 1.0, 0.3), control(1, False, 0.8, 0.1),
            control(0, True, 0.6, 0.2), control(1, True, 0.4, 0.4)]
    table = build_table(runs, "uniform_weights")
    assert table.levels == ("False", "True")
    assert cell_texts(table, HC, "False") == ("0.90 ± 0.14 (2)", "0.20 ± 0.14 (2)")
    assert cell_texts(table, HC, "True") == ("0.50 ± 0.14 (2)", "0.30 ± 0.14 (2)")
    assert "uniform=True FR" in render_md(table)
    with pytest.raises(ConfigError, match="^the paper has no table by uniform_weights; drop --paper$"):
        build_table(runs, "uniform_weights", paper_rows=read_csv("paper_tables.csv"))


def test_a_deleted_experiment_is_missing_and_not_listed(tmp_path, monkeypatch, capsys):
    from mlflow.tracking import MlflowClient

    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    make_store(uri)
    client = MlflowClient(tracking_uri=uri)
    client.delete_experiment(client.get_experiment_by_name("empty").experiment_id)
    monkeypatch.setenv("MLFLOW_TRACKING_URI", uri)
    capsys.readouterr()  # MLflow's own lines about creating the schema
    assert main(["table", "--experiment", "empty", "--by", "alpha"]) == 2
    assert capsys.readouterr().err == (f"aegis table: error: no MLflow experiment 'empty' at {uri}; "
                                       "experiments there: Default, grid\n")


def test_an_unreachable_server_is_one_line_at_once(monkeypatch, capsys):
    import socket

    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"http://127.0.0.1:{port}")
    assert main(["table", "--experiment", "grid", "--by", "alpha"]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"aegis table: error: cannot reach the MLflow server http://127.0.0.1:{port}: ")
    assert err.count("\n") == 1


def test_a_quote_in_sweep_is_an_error_not_a_filter(store, monkeypatch, capsys):
    monkeypatch.setenv("MLFLOW_TRACKING_URI", store)
    assert main(["table", "--experiment", "grid", "--by", "alpha", "--sweep", "g' or '1"]) == 2
    assert capsys.readouterr().err == ("aegis table: error: --sweep must not contain a quote, "
                                       "got \"g' or '1\"\n")


def test_only_job_runs_are_read_and_each_metric_is_its_latest_value(store):
    from aegis.tables import read_job_runs

    runs = read_job_runs("grid", uri=store)
    assert sorted(r.name for r in runs) == sorted(f"{HC}-a{a}-n8-s{s}" for a, s in
                                                  ((0.9, 0), (0.9, 1), (0.5, 0), (0.5, 1)))
    by_name = {r.name: r for r in runs}
    first = by_name[f"{HC}-a0.9-n8-s0"]
    assert first.status == "FINISHED" and first.metrics["eval/fr/2.0"] == 1.0
    assert first.digest == "0.9-0" and first.task == HC and first.level("method") == "aegis"
    assert by_name[f"{HC}-a0.5-n8-s1"].status == "FAILED"
    assert read_job_runs("grid", sweep="grid", uri=store) and len(read_job_runs("grid", "grid", store)) == 4
