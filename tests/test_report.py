"""`aegis report`: verdicts against hand-made cells (one case for each verdict), and the command
on a small synthetic MLflow store: its cells, verdicts, figures, the parent runs' artifacts, the
`--from-csv` round trip and one-line errors."""

from __future__ import annotations

import csv
import io
from pathlib import Path

import pytest

from aegis.cli import main
from aegis.report.claims import Estimate, Verdict, combine, compare, judge
from aegis.report.data import parse
from aegis.report.sources import Sources

HC, SW = "HalfCheetahVel", "SwimmerVel"
TASK = {HC: "OfflineHalfCheetahVelocityGymnasium-v1", SW: "OfflineSwimmerVelocityGymnasium-v1"}
V = Verdict


# ---- the rule -----------------------------------------------------------------------------------

def est(mean, low, high, label="x"):
    return Estimate(label, mean, low, high)


@pytest.mark.parametrize("lower, upper, strict, verdict", [
    (est(0.4, 0.3, 0.5), est(0.9, 0.8, 1.0), True, V.HOLDS),           # wholly above
    (est(0.9, 0.8, 1.0), est(0.4, 0.3, 0.5), False, V.FAILS),          # wholly below
    (est(0.4, 0.3, 0.6), est(0.7, 0.6, 0.8), True, V.INCONCLUSIVE),    # touching counts as overlap
    (est(1.0, 1.0, 1.0), est(1.0, 1.0, 1.0), True, V.FAILS),           # no change: does not rise
    (est(1.0, 1.0, 1.0), est(1.0, 1.0, 1.0), False, V.HOLDS),          # ... but is at least
    (est(0.4, None, None), est(0.9, 0.8, 1.0), True, V.INCONCLUSIVE),  # one seed: no interval
    (None, est(0.9, 0.8, 1.0), True, V.NO_RUNS),
])
def test_compare_follows_the_stated_rule(lower, upper, strict, verdict):
    assert compare(lower, upper, strict) is verdict


def test_combine():
    assert combine([V.HOLDS, V.HOLDS]) is V.HOLDS
    assert combine([V.HOLDS, V.INCONCLUSIVE]) is V.INCONCLUSIVE
    assert combine([V.HOLDS, V.NO_RUNS]) is V.INCONCLUSIVE  # a claim on both tasks needs both
    assert combine([V.INCONCLUSIVE, V.FAILS, V.NO_RUNS]) is V.FAILS
    assert combine([V.NO_RUNS, V.NO_RUNS]) is V.NO_RUNS


# ---- verdicts from hand-made cells --------------------------------------------------------------

TABLE_HEADER = "task,{by},metric,mean,std,n,low,high,interval,gap,paper\n"


def cells_csv(by, cells):
    """A table CSV of (task, level, FR mean, low, high); CRR rows are gaps."""
    rows = [f"{t},{lv},FR,{m},0.0,3,{lo},{hi},seeds and episodes,,0.5\n{t},{lv},CRR,,,0,,,,n/f,"
            for t, lv, m, lo, hi in cells]
    return TABLE_HEADER.format(by=by) + "\n".join(rows) + "\n"


def figure1_csv(points):
    """Figure 1's summary of (task, budget, cost (mean, low, high), reward (mean, low, high))."""
    lines = ["task,budget,metric,mean,low,high,seeds,episodes,reward_normalized"]
    for task, budget, cost, reward in points:
        for metric, (m, lo, hi) in (("cost_return", cost), ("reward_return", reward)):
            lines.append(f"{task},{budget},{metric},{m},{lo},{hi},3,30,True")
    return "\n".join(lines) + "\n"


def hand_made(**files):
    base = {"meta.csv": "key,value\n", "notes.csv": "section,kind,text\n",
            "jobs.csv": "run,experiment,sweep,task,status,start_ms,end_ms,host,threads\n"}
    return parse(Sources({**base, **files}))


def test_one_case_for_each_verdict_from_hand_made_cells():
    data = hand_made(**{
        # (a) holds: 0.5 -> 0.9 and 0.5 -> 0.95 both clear.
        "table4.csv": cells_csv("alpha", [(SW, "0.5", 0.4, 0.3, 0.5), (SW, "0.9", 0.9, 0.8, 1.0),
                                          (SW, "0.95", 0.95, 0.9, 1.0)]),
        # (b) does not hold: n = 8 lies wholly below n = 0.
        "table5.csv": cells_csv("penalty", [(SW, "0", 0.8, 0.7, 0.9), (SW, "8", 0.3, 0.2, 0.4)]),
        # (c) inconclusive: SwimmerVel holds (AEGIS above), HalfCheetahVel overlaps.
        "table1.csv": cells_csv("method", [(SW, "idql-saute", 0.3, 0.2, 0.4),
                                           (SW, "aegis", 0.9, 0.8, 1.0),
                                           (HC, "idql-saute", 1.0, 0.9, 1.0),
                                           (HC, "aegis", 0.95, 0.85, 1.0)]),
    })
    verdicts = {c.key: c for c in judge(data)}
    assert [verdicts[k].verdict for k in "abcd"] == [V.HOLDS, V.FAILS, V.INCONCLUSIVE, V.NO_RUNS]
    assert [c.verdict for c in verdicts["c"].comparisons] == [V.HOLDS, V.INCONCLUSIVE]
    # (d) no runs: no Figure 1 data, and the line says so.
    assert verdicts["d"].comparisons[0].missing == "no Figure 1 runs"


def test_the_compute_section_says_when_a_tasks_runs_learned_from_two_datasets():
    from aegis.report.render import render_md

    rows = "".join(f"{run},repro,t4,{task},FINISHED,0,3600000,box,1,,{digest}\n" for run, task, digest in (
        ("r1", SW, "aaaa"), ("r2", SW, "aaaa"), ("r3", SW, "bbbb"), ("r4", HC, "cccc"), ("r5", HC, "")))
    data = hand_made(**{"jobs.csv": "run,experiment,sweep,task,status,start_ms,end_ms,host,threads,"
                                    "wall_seconds,data\n" + rows})
    text = render_md(data, judge(data), [], "reproduction", "aegis report --from-csv x")
    assert (f"- Data (dataset digests): {HC} cccc (1 run), not recorded (1 run); {SW} aaaa (2 runs), "
            f"bbbb (1 run): **its runs learned from 2 different datasets**.") in text


def test_rise_with_budget_from_hand_made_points():
    rise = figure1_csv([(SW, 1, (1.0, 0.8, 1.2), (0.1, 0.0, 0.2)),
                        (SW, 4, (2.0, 1.5, 2.5), (0.2, 0.1, 0.3)),
                        (SW, 16, (5.0, 4.0, 6.0), (0.5, 0.4, 0.6)),
                        (HC, 2, (1.0, 0.9, 1.1), (0.5, 0.4, 0.6))])
    claim = {c.key: c for c in judge(hand_made(**{"figure1.csv": rise}))}["d"]
    # First against last delta_0 (1 and 16), for cost and reward; HalfCheetahVel has one budget.
    assert [(c.what, c.lower.label, c.upper.label, c.verdict) for c in claim.comparisons] == [
        (f"{SW} cost return", "δ0=1", "δ0=16", V.HOLDS),
        (f"{SW} reward return", "δ0=1", "δ0=16", V.HOLDS)]
    assert claim.verdict is V.HOLDS and claim.notes == (f"{HC} evaluated at δ0 = 2 only",)
    flat = figure1_csv([(SW, 1, (1.0, 0.8, 1.2), (0.5, 0.3, 0.7)),
                        (SW, 16, (5.0, 4.0, 6.0), (0.5, 0.4, 0.6))])
    claim = {c.key: c for c in judge(hand_made(**{"figure1.csv": flat}))}["d"]
    assert [c.verdict for c in claim.comparisons] == [V.HOLDS, V.INCONCLUSIVE]
    assert claim.verdict is V.INCONCLUSIVE


def test_a_missing_cell_is_no_runs_and_named():
    data = hand_made(**{"table4.csv": cells_csv("alpha", [(SW, "0.9", 0.9, 0.8, 1.0)])})
    a = judge(data)[0]
    assert a.verdict is V.NO_RUNS
    assert a.comparisons[0].missing == "no FINISHED run at α=0.5"


# ---- a synthetic store --------------------------------------------------------------------------

BUDGETS = (1.0, 2.0, 4.0, 8.0, 16.0)
T0 = 1_790_000_000_000  # ms; each job takes half an hour, one after another
HALF_HOUR = 1_800_000


def episodes(feasible, reward, cost, budgets=(2.0,)):
    """eval.csv rows: per budget, one episode per entry of `feasible` (1/0); `reward` and
    `cost` are functions of (budget, episode index)."""
    return [(b, f, reward(b, i), cost(b, i)) for b in budgets for i, f in enumerate(feasible)]


def synthetic_jobs():
    """(sweep, task, method, alpha, penalty, seed, status, episodes) of every job run.

    SwimmerVel, Table 4: at alpha 0.5 no episode is feasible (FR 0, CRR n/f); at 0.9 (evaluated
    at every delta_0 of Figure 1) and 0.95 all are, the 0.95 seed 2 FAILED. Table 5: n = 0 is
    all feasible too, so FR does not rise from n = 0 to 8. Table 1: IDQL-Sauté's SwimmerVel
    episodes are half feasible; on HalfCheetahVel AEGIS has 2 of 4 feasible, IDQL-Sauté 3."""
    def rise(b, i):
        return 0.5 * b + 0.01 * i

    jobs = []
    for seed in range(3):
        flat = episodes([1, 1, 1, 1], lambda b, i: 0.3, rise)
        jobs += [
            ("t4", SW, "aegis", 0.5, 8, seed, "FINISHED", episodes([0, 0, 0, 0], lambda b, i: 0.1, rise)),
            ("t4", SW, "aegis", 0.9, 8, seed, "FINISHED",
             episodes([1, 1, 1, 1], lambda b, i, s=seed: 0.2 + 0.1 * (b ** 0.5) + 0.01 * s, rise,
                      BUDGETS)),
            ("t4", SW, "aegis", 0.95, 8, seed, "FAILED" if seed == 2 else "FINISHED", flat),
            ("t5", SW, "aegis", 0.9, 0, seed, "FINISHED", flat),
            ("t1", SW, "idql-saute", 0.9, 100, seed, "FINISHED",
             episodes([1, 0, 1, 0], lambda b, i: 0.4, rise)),
            ("t1", HC, "aegis", 0.9, 8, seed, "FINISHED", episodes([1, 0, 1, 0], lambda b, i: 0.6, rise)),
            ("t1", HC, "idql-saute", 0.9, 100, seed, "FINISHED",
             episodes([1, 1, 0, 1], lambda b, i: 0.5, rise)),
        ]
    return jobs


def make_store(uri: str, artifacts: Path) -> dict[str, str]:
    """The jobs of `synthetic_jobs` in experiment 'repro', one parent run per sweep; returns
    sweep -> parent run id. Also an experiment 'empty' with no runs."""
    from mlflow.entities import Metric, Param
    from mlflow.tracking import MlflowClient

    client = MlflowClient(tracking_uri=uri)
    eid = client.create_experiment("repro", artifact_location=artifacts.as_uri())
    parents = {s: client.create_run(eid, run_name=s, start_time=T0, tags={
        "aegis.kind": "sweep", "aegis.sweep": s}).info.run_id for s in ("t4", "t5", "t1")}
    for i, (sweep, task, method, alpha, penalty, seed, status, eps) in enumerate(synthetic_jobs()):
        name = f"{task}-a{alpha:g}-n{penalty:g}-s{seed}" + ("" if method == "aegis" else f"-{method}")
        start = T0 + i * HALF_HOUR
        rid = client.create_run(eid, run_name=name, start_time=start, tags={
            "mlflow.parentRunId": parents[sweep], "aegis.kind": "job", "aegis.sweep": sweep,
            "aegis.task": task, "aegis.method": method, "aegis.host": "box-a",
            "aegis.config_digest": f"{task}/{method}/{alpha}/{penalty}/{seed}",
            # Table 1's launcher recorded 2 threads a job; the others predate the tag.
            **({"aegis.threads": "2"} if sweep == "t1" else {})}).info.run_id
        params = {"task": TASK[task], "method": method, "alpha": alpha, "penalty": float(penalty),
                  "seed": seed, "uniform_weights": False}
        metrics = []
        for b in sorted({e[0] for e in eps}):
            at = [e for e in eps if e[0] == b]
            feasible = [e for e in at if e[1]]
            crr = sum(e[2] for e in feasible) / len(feasible) if feasible else float("nan")
            metrics += [Metric(f"eval/fr/{b!r}", len(feasible) / len(at), start, 100),
                        Metric(f"eval/crr/{b!r}", crr, start, 100)]
        if i == 0:  # trained 15 of its 30 minutes; it waited the rest to be resumed
            metrics.append(Metric("train/wall_seconds", 900.0, start, 100))
        client.log_batch(rid, metrics=metrics, params=[Param(k, str(v)) for k, v in params.items()])
        if status == "FINISHED":
            path = artifacts.parent / "upload" / rid / "eval.csv"
            path.parent.mkdir(parents=True)
            path.write_text("budget,feasible,reward_return,reward_return_normalized,cost_return\n"
                            + "".join(f"{b!r},{bool(f)},{r * 100},{r},{c}\n" for b, f, r, c in eps))
            client.log_artifact(rid, str(path))
        client.set_terminated(rid, status, end_time=start + HALF_HOUR)
    for parent in parents.values():
        client.set_terminated(parent)
    client.create_experiment("empty")
    return parents


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("store")
    uri = f"sqlite:///{tmp / 'mlflow.db'}"
    return uri, make_store(uri, tmp / "artifacts")


@pytest.fixture(scope="module")
def report(store, tmp_path_factory):
    """`aegis report --experiment repro` run once in a fresh folder: (folder, stdout, stderr)."""
    uri, _ = store
    folder = tmp_path_factory.mktemp("report")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("MLFLOW_TRACKING_URI", uri)
        mp.chdir(folder)
        capture = io.StringIO()
        mp.setattr("sys.stdout", capture)
        code = main(["report", "--experiment", "repro", "--resamples", "2000"])
    assert code == 0
    return folder, capture.getvalue()


def md_rows(text: str, section: str) -> dict[tuple[str, str], list[str]]:
    """(task, level) -> cells of the first markdown table under `## section`."""
    part = text.split(f"## {section}", 1)[1].split("\n## ", 1)[0]
    lines = [ln for ln in part.splitlines() if ln.startswith("|") and not ln.startswith("|-")]
    rows = [[c.strip() for c in ln.strip("|").split("|")] for ln in lines[1:]]
    return {(r[0], r[1]): r[2:] for r in rows}


def test_report_cells_from_the_store(report):
    folder, _ = report
    text = (folder / "docs" / "reproduction.md").read_text()
    t4 = md_rows(text, "Table 4")
    # FR, paper FR, CRR, paper CRR. Every episode of alpha 0.5 is infeasible: FR exactly 0.
    assert t4[(SW, "0.5")] == ["0.00 ± 0.00 (3; 0.00–0.00)", "0.43", "n/f", "0.20"]
    # HalfCheetahVel entered Table 4 through its 0.9/8 runs; its other alphas are named gaps.
    assert t4[(HC, "0.5")] == ["—", "1.00", "—", "0.96"]
    # At 0.9 the seeds' CRR at delta_0 = 2 is 0.2 + 0.1 sqrt(2) + 0.01 seed (0.341, 0.351,
    # 0.361): within a seed every episode is alike, so the interval is the seeds' bootstrap;
    # each extreme has chance 1/27 > 2.5%, so it spans the lowest and highest seed.
    assert t4[(SW, "0.9")] == ["1.00 ± 0.00 (3; 1.00–1.00)", "0.91", "0.35 ± 0.01 (3; 0.34–0.36)",
                               "0.20"]
    assert t4[(SW, "0.95")][0] == "1.00 ± 0.00 (2; 1.00–1.00)"  # seed 2 FAILED
    assert f"- {SW} α=0.95: seed 2 FAILED (run {SW}-a0.95-n8-s2)" in text
    t1 = md_rows(text, "Table 1")
    # Every seed alike, so a replicate is 12 episode draws of chance 1/2: its upper 2.5% lies
    # inside the 9-of-12 step (P(> 9) = 1.9%, P(>= 9) = 7.3%), its lower in the 3-of-12 one.
    assert t1[(HC, "AEGIS")][:2] == ["0.50 ± 0.00 (3; 0.25–0.75)", "1.00"]
    assert t1[(SW, "IDQL-Sauté")][1] == "0.95"
    # The CSV next to the report carries the same numbers with the interval's ends.
    rows = {(r["task"], r["alpha"], r["metric"]): r for r in
            csv.DictReader(io.StringIO((folder / "docs" / "reproduction" / "table4.csv").read_text()))}
    assert rows[(SW, "0.9", "FR")]["low"] == "1.0" and rows[(SW, "0.9", "FR")]["paper"] == "0.91"


def test_report_verdicts_from_the_store(report):
    folder, out = report
    text = (folder / "docs" / "reproduction.md").read_text()
    lines = {ln[5]: ln for ln in text.splitlines() if ln.startswith("- **(")}
    assert "FR rises with α from 0.5 to 0.9 and 0.95 on SwimmerVel (Table 4): **holds**. " \
           "SwimmerVel: α=0.5 0.00 (0.00–0.00) < α=0.9 1.00 (1.00–1.00)? holds" in lines["a"]
    # n = 0 and n = 8 both 1.00 at every episode: no rise.
    assert "**does not hold**" in lines["b"]
    assert "SwimmerVel: n=0 1.00 (1.00–1.00) < n=8 1.00 (1.00–1.00)? does not hold" in lines["b"]
    # SwimmerVel: AEGIS 1.00 above IDQL-Sauté's 0.50; HalfCheetahVel: 0.50 and 0.75, overlapping.
    assert "**inconclusive**" in lines["c"]
    assert "SwimmerVel: IDQL-Sauté 0.50" in lines["c"] and "AEGIS 1.00 (1.00–1.00)? holds" in lines["c"]
    assert "HalfCheetahVel: IDQL-Sauté 0.75" in lines["c"] and lines["c"].endswith("? inconclusive.")
    # Cost 0.5 delta_0 + 0.01 episode: 0.515 at delta_0 = 1, 8.015 at 16; HalfCheetahVel ran at delta_0 = 2 only.
    assert "**holds**" in lines["d"] and "SwimmerVel cost return: δ0=1 0.52 (0.51–0.52)" in lines["d"]
    assert lines["d"].endswith("Left out: HalfCheetahVel evaluated at δ0 = 2 only.")
    assert "(a) holds:" in out and "(b) does not hold:" in out and "(c) inconclusive:" in out
    # The rule is stated in the report.
    assert "Rule: a comparison *holds* when the interval of the side claimed larger" in text


def test_report_figures_compute_and_parent_artifacts(report, store):
    from mlflow.tracking import MlflowClient

    folder, out = report
    assets = folder / "docs" / "reproduction"
    text = (folder / "docs" / "reproduction.md").read_text()
    for png in ("table4-SwimmerVel.png", "table5-SwimmerVel.png", "figure1-SwimmerVel.png",
                "figure1-HalfCheetahVel.png"):
        assert (assets / png).read_bytes().startswith(b"\x89PNG")
        assert f"](reproduction/{png})" in text
    # At delta_0 = 16: cost 8 + 0.01 episode (8.015 on average; the interval resamples 12
    # episodes of sd 0.011: about ±0.006), reward 0.2 + 0.1 * 4 + 0.01 seed (0.60, 0.61, 0.62).
    part = text.split("### SwimmerVel", 1)[1]
    assert "| 16 | 8.01 (8.01–8.02) | 0.61 (0.60–0.62)           | 3     | 12       |" in part
    # 21 job runs of half an hour each, one after another, on one host; the first trained for a
    # quarter of an hour of its half (train/wall_seconds 900).
    assert "- Job runs: 21 (1 FAILED, 20 FINISHED), in experiments repro." in text
    assert ("- Job wall time: 10.25 hours in all: 1 run(s) by their train/wall_seconds (training "
            "time summed over resumes), 20 from MLflow's start to end.") in text
    # The 9 Table 1 runs at 2 threads, the 12 others at one core: 9 + 5.75 CPU-hours.
    assert ("- CPU-hours: 14.75, each run's wall time times its torch threads (tag aegis.threads); "
            "12 run(s) without a count, or with torch's default (0), counted as one core.") in text
    assert "- Elapsed: 2026-09-21 14:13 to 2026-09-22 00:43 UTC, 10.50 hours." in text
    assert "- Machine: box-a (21 job runs) (tag aegis.host)." in text
    assert (f"- Data (dataset digests): {HC} not recorded (6 runs); {SW} not recorded (15 runs)."
            in text)
    uri, parents = store
    client = MlflowClient(tracking_uri=uri)
    for parent in parents.values():
        logged = {a.path for a in client.list_artifacts(parent, "report")}
        assert "report/reproduction.md" in logged
        inner = {a.path for a in client.list_artifacts(parent, "report/reproduction")}
        assert {"report/reproduction/table4.csv", "report/reproduction/figure1-SwimmerVel.png"} <= inner
    assert "logged on the sweeps' parent run(s)" in out


def test_from_csv_rebuilds_the_same_markdown(report, tmp_path, monkeypatch, capsys):
    folder, _ = report
    original = (folder / "docs" / "reproduction.md").read_text()
    monkeypatch.chdir(folder)
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    (folder / "docs" / "reproduction.md").unlink()
    assert main(["report", "--from-csv", "docs/reproduction"]) == 0
    assert (folder / "docs" / "reproduction.md").read_text() == original
    # Into another file, from a copy of the CSVs alone: the same text but for the folder name.
    import shutil

    only_csv = tmp_path / "csv"
    only_csv.mkdir()
    for p in (folder / "docs" / "reproduction").glob("*.csv"):
        shutil.copy(p, only_csv)
    out = tmp_path / "again.md"
    assert main(["report", "--from-csv", str(only_csv), "--out", str(out)]) == 0
    again = out.read_text()
    assert f"`aegis report --from-csv {tmp_path / 'again'} --out {out}` rebuilds" in again
    body = original.split("## Verdicts", 1)[1]
    assert again.split("## Verdicts", 1)[1] == body.replace("](reproduction/", "](again/")
    assert (tmp_path / "again" / "figure1-SwimmerVel.png").is_file()
    assert "logged" not in capsys.readouterr().out


def test_where_leaving_no_swimmer_runs_says_no_runs(store, tmp_path, monkeypatch, capsys):
    uri, _ = store
    monkeypatch.setenv("MLFLOW_TRACKING_URI", uri)
    out = tmp_path / "hc.md"
    assert main(["report", "--experiment", "repro", "--where", f"task={TASK[HC]}",
                 "--resamples", "200", "--out", str(out), "--no-log"]) == 0
    text = out.read_text()
    lines = {ln[5]: ln for ln in text.splitlines() if ln.startswith("- **(")}
    assert "**no runs**" in lines["a"] and "SwimmerVel: no runs (no FINISHED run at α=0.5 and " \
                                            "α=0.9)" in lines["a"]
    assert "**no runs**" in lines["b"]
    # HalfCheetahVel's AEGIS runs at 0.9/8 are Table 5's n = 8 column too.
    assert f"| {HC} | 8 | 0.50 ± 0.00 (3; 0.25–0.75) |" in text
    assert "**no runs**" in lines["d"] and "HalfCheetahVel evaluated at δ0 = 2 only" in lines["d"]
    assert "logged" not in capsys.readouterr().out


@pytest.mark.parametrize("argv, message", [
    (["--experiment", "nope"],
     "aegis report: error: no MLflow experiment 'nope' at {uri}; experiments there: Default, "
     "empty, repro"),
    (["--experiment", "empty"],
     "aegis report: error: experiment 'empty' has no job runs (runs tagged aegis.kind=job)"),
    (["--from-csv", "{tmp}/nowhere"], "aegis report: error: --from-csv: no folder {tmp}/nowhere"),
    (["--from-csv", "{tmp}"],
     "aegis report: error: --from-csv: {tmp} holds no meta.csv, so it is not a report's CSV folder"),
    ([], "aegis report: error: give --experiment NAME (repeatable) or --from-csv DIR"),
    (["--experiment", "repro", "--resamples", "0"],
     "aegis report: error: --resamples must be at least 1 (the verdicts need intervals), got 0"),
])
def test_bad_input_is_one_line_exit_2(store, tmp_path, monkeypatch, capsys, argv, message):
    uri, _ = store
    monkeypatch.setenv("MLFLOW_TRACKING_URI", uri)
    monkeypatch.chdir(tmp_path)
    argv = [a.format(tmp=tmp_path) for a in argv]
    assert main(["report", *argv]) == 2
    assert capsys.readouterr().err == message.format(uri=uri, tmp=tmp_path) + "\n"
    assert not (tmp_path / "docs").exists()


def test_missing_store_and_malformed_csv_are_one_line(tmp_path, monkeypatch, capsys):
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    monkeypatch.chdir(tmp_path)
    assert main(["report", "--experiment", "x"]) == 2
    assert capsys.readouterr().err == (f"aegis report: error: no MLflow store at "
                                       f"{tmp_path / 'mlflow.db'} (set MLFLOW_TRACKING_URI or run "
                                       "where the sweep ran)\n")
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "meta.csv").write_text("key,value\n")
    (bad / "notes.csv").write_text("section,kind,text\n")
    (bad / "jobs.csv").write_text("run,status\n")
    assert main(["report", "--from-csv", str(bad)]) == 2
    assert capsys.readouterr().err == ("aegis report: error: the report's jobs.csv lacks column(s) "
                                       "experiment, sweep, task, start_ms, end_ms, host, threads\n")


def test_figure1_counts_a_job_once_and_warns_when_its_runs_differ():
    import math

    import numpy as np

    from aegis.episodes import Episodes
    from aegis.intervals import Bootstrap
    from aegis.report.sources import build_sources
    from aegis.tables import JobRun

    def run(seed, start, cost, steps="5000", digest=None):
        n = 2
        ep = Episodes(np.array([1.0, 1.0, 4.0, 4.0]), np.ones(2 * n, bool), np.zeros(2 * n),
                      np.full(2 * n, 0.5), np.array([cost, cost, 2 * cost, 2 * cost]))
        return JobRun(f"r{seed}-{start}", f"{SW}-a0.9-n8-s{seed}", "FINISHED", start,
                      {"alpha": "0.9", "penalty": "8.0", "seed": str(seed), "method": "aegis",
                       "steps": steps},
                      {"aegis.task": SW, "aegis.method": "aegis",
                       "aegis.config_digest": digest or f"d{seed}"},
                      {"eval/fr/1.0": 1.0, "eval/crr/1.0": 0.5}, ep)

    # Seed 0 ran twice (one digest): only its later run (cost 3) counts, so the mean cost at
    # delta_0 = 1 is (3 + 1) / 2 = 2, not (5 + 3 + 1) / 3.
    runs = [run(0, 1, 5.0), run(0, 2, 3.0), run(1, 1, 1.0)]
    data = parse(build_sources(runs, [], {}, 1.0, Bootstrap(200), []))
    cost = data.budget_points(SW, "cost_return")
    assert [(p.budget, p.mean, p.seeds) for p in cost] == [(1.0, 2.0, 2), (4.0, 4.0, 2)]
    assert not data.notes_of("figure1", "warning")
    assert not math.isnan(data.budget_points(SW, "reward_return")[0].mean)
    mixed = parse(build_sources(runs + [run(2, 1, 1.0, steps="9000")], [], {}, 1.0,
                                Bootstrap(200), []))
    assert mixed.notes_of("figure1", "warning") == [
        f"{SW} pools runs whose params differ: steps (5000, 9000)"]


def test_a_store_that_cannot_take_the_files_is_a_note_not_a_failure(store, tmp_path, monkeypatch,
                                                                    capsys):
    uri, _ = store
    monkeypatch.setenv("MLFLOW_TRACKING_URI", uri)

    def refuse(*args, **kwargs):
        raise PermissionError(13, "Permission denied", "/artifacts")

    monkeypatch.setattr("aegis.report.store.log_on_parents", refuse)
    assert main(["report", "--experiment", "repro", "--resamples", "100",
                 "--out", str(tmp_path / "r.md")]) == 0
    assert capsys.readouterr().err.endswith(
        "not logged on the sweeps' parent runs: [Errno 13] Permission denied: '/artifacts'\n")
    assert (tmp_path / "r.md").is_file()
