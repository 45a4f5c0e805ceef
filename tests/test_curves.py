"""`aegis curves`: points from hand-made runs (values worked out by hand), grouping by config
without the seed, absent metrics, and a round trip through a real MLflow store with a parent run."""

from __future__ import annotations

import csv
import dataclasses
import io
import math
import re

import numpy as np
import pytest
from scipy.stats import bootstrap

from aegis.cli import main
from aegis.curves import (BOOTSTRAP_SEED, CurveRun, build_curves, group_runs, halfway_rows,
                          flat_from, halfway_step, metric_keys, plateau_rows, plateau_window_rows, render_md,
                          seed_interval, window_change_interval, window_readings)
from aegis.errors import ConfigError, DataError

HC = "HalfCheetahVel"
FR, CRR, GAP = "eval/fr/2.0", "eval/crr/2.0", "calib/q_f_gap_mean"


def run(seed, history, alpha=0.5, penalty=8.0, status="FINISHED", start=0, task=HC, **params):
    """A job run as the launcher tags it; `history` is {key: [(step, value), ...]}."""
    name = f"{task}-a{alpha:g}-n{penalty:g}-s{seed}"
    return CurveRun(
        run_id=f"{name}-{status}-{start}", name=name, status=status, start_time=start,
        params={"task": f"Offline{task}", "alpha": str(alpha), "penalty": str(penalty),
                "seed": str(seed), "method": "aegis", **{k: str(v) for k, v in params.items()}},
        tags={"aegis.kind": "job", "aegis.task": task},
        metrics={k: h[-1][1] for k, h in history.items()}, history=history)


def cells(curves, group, metric):
    return {p.step: (p.mean, p.low, p.high, p.n) for p in curves.curve(group, metric)}


def test_two_seeds_give_their_mean_and_min_max_and_one_seed_no_interval():
    runs = [run(0, {FR: [(10, 0.2), (20, 0.6)]}), run(1, {FR: [(10, 0.4), (20, 1.0)]}),
            # Seed 2 is behind: step 10 has three values, step 20 two.
            run(2, {FR: [(10, 0.9)]}, status="RUNNING"),
            run(0, {FR: [(10, 0.5)]}, alpha=0.9)]
    curves = build_curves(runs, ["eval/fr"])
    assert [g.label for g in curves.groups] == [f"{HC} a=0.5", f"{HC} a=0.9"]
    at_05 = cells(curves, f"{HC} a=0.5", FR)
    assert at_05[20] == (pytest.approx(0.8), 0.6, 1.0, 2)
    assert at_05[10][0] == pytest.approx(0.5) and at_05[10][3] == 3
    assert cells(curves, f"{HC} a=0.9", FR) == {10: (0.5, None, None, 1)}
    assert curves.metrics == (FR,)
    assert any(n == f"RUNNING, so partial: {HC}-a0.5-n8-s2" for n in curves.notes)
    md = render_md(curves)
    assert f"| {HC} a=0.5 | 3 (1 running) | 20   | 0.80 [0.60, 1.00] (2) |" in md
    assert f"| {HC} a=0.9 | 1             | 10   | 0.50 (1)              |" in md


def test_halfway_table_reads_each_curve_at_half_the_actors_steps_and_at_its_end():
    assert halfway_step(30000, 20000) == 25000 and halfway_step(10000) == 5000
    # The actor trains steps 20-40 after a critic warmup of 20: S/2 is step 30, not 20.
    runs = [run(0, {CRR: [(25, 0.1), (30, 0.40), (35, 0.0), (40, 0.35)],
                    FR: [(25, 0.2), (30, 0.8), (35, 1.0), (40, 0.9)]}, steps=40, critic_warmup=20),
            run(1, {CRR: [(25, 0.3), (30, 0.30), (35, 0.2), (40, 0.25)],
                    FR: [(25, 0.0), (30, 1.0), (35, 0.7), (40, 1.0)]}, steps=40, critic_warmup=20),
            # No warmup and no evaluation at S/2 = 15.
            run(0, {CRR: [(10, 0.2), (20, 0.3)], FR: [(10, 1.0), (20, 1.0)]}, alpha=0.9, steps=30)]
    curves = build_curves(runs, ["eval/fr", "eval/crr"])
    rows = {r[0]: r[1:] for r in halfway_rows(curves)}
    # Means 0.35 at 30 and 0.30 at 40: -0.05. The lowest FR skips each seed's first evaluation
    # (0.2 and 0.0 at step 25), so it is seed 1's 0.7.
    assert rows[f"{HC} a=0.5 critic_warmup=20 steps=40"] == ["20", "0.35 [0.30, 0.40] (2)", "0.30 [0.25, 0.35] (2)",
                                            "-0.050", "0.70", "—"]
    assert rows[f"{HC} a=0.9 critic_warmup=0 steps=30"] == ["30", "— (none at 15)", "— (none at 30)", "—", "1.00", "—"]
    md = render_md(curves)
    assert "| S (the actor's steps) | CRR at S/2" in md and "| -0.050 |" in md
    # Without CRR among the metrics there is nothing to read halfway.
    assert "CRR at S/2" not in render_md(build_curves(runs, ["eval/fr"]))


def test_plateau_table_reads_a_longer_run_at_the_shorter_groups_end_and_at_its_own():
    # S = 20 actor steps after a warmup of 20; seeds 0 and 1 trained on to 3S (80 in all).
    short = [run(0, {CRR: [(30, 0.2), (40, 0.30)]}, steps=40, critic_warmup=20),
             run(1, {CRR: [(30, 0.1), (40, 0.25)]}, steps=40, critic_warmup=20)]
    long = [run(0, {CRR: [(50, 0.3), (80, 0.27)]}, steps=80, critic_warmup=20),
            # Seed 1 is still running: its latest reading stands in for its end, flagged at the actor's
            # step (60 less the warmup's 20), as the row's other steps are.
            run(1, {CRR: [(50, 0.2), (60, 0.40)]}, steps=80, critic_warmup=20, status="RUNNING"),
            # Seed 2 has no shorter run and no reading at S of its own.
            run(2, {CRR: [(80, 0.5)]}, steps=80, critic_warmup=20),
            # Another alpha is another config: no row pairs it with the a=0.5 groups.
            run(0, {CRR: [(80, 0.9)]}, alpha=0.9, steps=80, critic_warmup=20)]
    curves = build_curves(short + long, ["eval/crr"])
    rows = {(r[0], r[1]): r[2:] for r in plateau_rows(curves)}
    label = f"{HC} a=0.5 steps=80"
    assert set(rows) == {(label, "0"), (label, "1"), (label, "2")}
    assert rows[(label, "0")] == ["20", "60", "0.300", "0.270", "-0.030"]
    assert rows[(label, "1")] == ["20", "60", "0.250", "0.400 @40 (running)", "+0.150"]
    assert rows[(label, "2")] == ["20", "60", "—", "0.500", "—"]
    assert re.search(r"\| CRR at S +\| CRR at its end +\| change", render_md(curves))
    # With no pair of groups apart in steps alone, there is no table.
    assert "CRR at its end" not in render_md(build_curves(short, ["eval/crr"]))


def test_window_readings_take_the_half_open_window_up_to_the_step():
    history = [(10, 0.1), (20, 0.2), (30, float("nan")), (40, 0.4), (50, 0.5)]
    # (20, 50]: 20 is out, NaN is dropped.
    assert window_readings(history, 50, 30) == [0.4, 0.5]
    assert window_readings(history, 20, 100) == [0.1, 0.2]
    assert window_readings(history, 5, 10) == []


def test_window_change_interval_matches_a_hand_case_and_scipy():
    # Constant windows: every replicate's change is 0.5 - 0.4.
    low, high = window_change_interval([0.4, 0.4, 0.4], [0.5, 0.5])
    assert low == pytest.approx(0.1) and high == pytest.approx(0.1)
    assert window_change_interval([0.4], [0.5, 0.6]) is None
    a, b = [0.40, 0.42, 0.45, 0.41], [0.46, 0.44, 0.50, 0.47, 0.45]
    low, high = window_change_interval(a, b)
    ref = bootstrap((np.array(b), np.array(a)), lambda x, y: np.mean(x) - np.mean(y), paired=False,
                    vectorized=False, n_resamples=10_000, method="percentile",
                    random_state=np.random.default_rng(1)).confidence_interval
    # Another generator, so the ends agree to Monte Carlo error; both hold the point change 0.0475.
    assert low == pytest.approx(ref.low, abs=0.004) and high == pytest.approx(ref.high, abs=0.004)
    assert low < 0.0475 < high


def test_flat_from_is_the_first_window_from_which_every_later_mean_stays_in_the_band():
    # Warmup 100, windows of 10 ending at 110, 120, 130, 140, 150: means 0.10, 0.30, 0.33, 0.36, 0.31.
    history = [(105, 0.1), (110, 0.1), (115, 0.3), (120, 0.3), (130, 0.33), (140, 0.36), (150, 0.31)]
    # From 120 (0.30) the 0.36 at 140 is 0.06 off; from 130 (0.33) every later one is within 0.03.
    assert flat_from(history, 100, 150, 10, band=0.05) == 30
    assert flat_from(history, 100, 150, 10, band=0.1) == 20
    assert flat_from(history, 100, 150, 10, band=0.3) == 10
    # From 140 (0.36) the last is 0.05 off: with a band of 0.02 only the last window is left.
    assert flat_from(history, 100, 150, 10, band=0.02) is None
    # An empty window leaves the curve unread.
    assert flat_from([(110, 0.1), (130, 0.2)], 100, 130, 10) is None


def test_plateau_window_table_reads_means_over_the_window_up_to_s_and_up_to_the_end():
    # S = 40 actor steps after a warmup of 20 (steps 60), trained on to 3S (steps 140); window 20.
    short = [run(0, {CRR: [(30, 0.9), (45, 0.30), (50, 0.34), (60, 0.32)]}, steps=60, critic_warmup=20)]
    long = [run(0, {CRR: [(45, 0.30), (50, 0.34), (60, 0.32), (120, 0.0), (130, 0.40), (140, 0.44)]},
                steps=140, critic_warmup=20),
            # Seed 1 has no shorter run of its own (its long run stands in); it is still running at 130.
            run(1, {CRR: [(50, 0.2), (60, 0.4), (125, 0.5), (130, 0.6)]}, steps=140,
                critic_warmup=20, status="RUNNING")]
    curves = build_curves(short + long, ["eval/crr"])
    rows = {(r[0], r[1]): r[2:] for r in plateau_window_rows(curves, 20)}
    label = f"{HC} steps=140"  # one alpha: the label leaves it out
    # Seed 0: (40, 60] holds 0.30, 0.34, 0.32 (mean 0.32; step 30's 0.9 is out); (120, 140] holds
    # 0.40 and 0.44 (120's 0.0 is out): +0.10. Every resample of the end side is within [0.40, 0.44]
    # and of the S side within [0.30, 0.34], so the interval lies within [+0.06, +0.14].
    s0 = rows[(label, "0")]
    assert s0[:5] == ["40", "120", "0.320 (3)", "0.420 (2)", "+0.100"]
    low, high = (float(x) for x in s0[5].strip("[]").split(", "))
    assert 0.06 <= low < 0.1 < high <= 0.14
    assert s0[6] == "—"  # its window (20, 40] holds no reading, so where it flattens is unread
    # Seed 1 ends at 130, the actor's 110: (110, 130] holds 0.5 and 0.6, flagged as running; (40, 60] its own 0.2, 0.4.
    assert rows[(label, "1")][:5] == ["40", "120", "0.300 (2)", "0.550 (2) @110 (running)", "+0.250"]
    md = render_md(curves, window=20)
    assert re.search(r"\| window mean at S +\| window mean at its end +\| change +\| 95% interval"
                     r" +\| flat from \(±0.05\)", md)
    assert "the CRR readings in the 20 steps up to it" in md


def test_a_longer_run_stands_in_for_its_seed_up_to_a_shorter_configs_steps():
    hour = 3_600_000
    # Seeds 0 and 1 ran to S (steps 40); seed 2 only as a 3S check (steps 80), which is the same
    # training up to step 40, so it counts at S: three seeds there, its own group unchanged.
    short = [dataclasses.replace(run(0, {CRR: [(30, 0.2), (40, 0.30)]}, steps=40, critic_warmup=20),
                                 end_time=hour),
             dataclasses.replace(run(1, {CRR: [(30, 0.1), (40, 0.24)]}, steps=40, critic_warmup=20),
                                 end_time=3 * hour)]
    long = [dataclasses.replace(run(2, {CRR: [(30, 0.3), (40, 0.36), (60, 0.5), (80, 0.7)],
                                        FR: [(40, 0.9), (80, 1.0)]}, steps=80, critic_warmup=20),
                                end_time=50 * hour),
            # A seed the short group has keeps its own run there.
            run(0, {CRR: [(40, 0.99), (80, 0.8)]}, steps=80, critic_warmup=20),
            # Another alpha is another config: it stands in for nothing.
            run(3, {CRR: [(40, 0.9)]}, alpha=0.9, steps=80, critic_warmup=20)]
    curves = build_curves(short + long, ["eval/fr", "eval/crr"])
    at_s = cells(curves, f"{HC} a=0.5 steps=40", CRR)
    assert at_s[40][0] == pytest.approx(0.30) and at_s[40][3] == 3  # (0.30 + 0.24 + 0.36) / 3
    assert at_s[30][0] == pytest.approx(0.2) and set(at_s) == {30, 40}  # nothing past S
    assert cells(curves, f"{HC} a=0.5 steps=40", FR) == {40: (0.9, None, None, 1)}
    assert cells(curves, f"{HC} a=0.5 steps=80", CRR)[80][3] == 2
    assert f"seed 2 of {HC} a=0.5 steps=40: its run of steps = 80 up to step 40, the same training there" in curves.notes
    (row,) = [r for r in halfway_rows(curves) if r[0] == f"{HC} a=0.5 steps=40"]
    # S/2 = 30: (0.2 + 0.1 + 0.3) / 3. Hours are the group's own runs': the median of 1 and 3,
    # not the 3S check's 50.
    assert row[2].startswith("0.20 ") and row[3].startswith("0.30 ") and row[-1] == "2.00 (2)"
    assert re.search(rf"\| {HC} a=0\.5 steps=40 +\| 3 +\|", render_md(curves))


def test_a_longer_run_that_has_not_reached_s_stands_in_as_running():
    short = [run(0, {CRR: [(30, 0.2), (40, 0.3)]}, steps=40, critic_warmup=20)]
    long = [run(1, {CRR: [(30, 0.4)]}, steps=80, critic_warmup=20, status="RUNNING"),
            # No point up to S: nothing to stand in with.
            run(2, {CRR: [(60, 0.5)]}, steps=80, critic_warmup=20)]
    curves = build_curves(short + long, ["eval/crr"])
    (group,) = [g for g in curves.groups if g.label.endswith("steps=40")]
    assert [(r.seed, r.status, r.read_from) for r in group.runs] == [("0", "FINISHED", ""), ("1", "RUNNING", "80")]


def test_hours_a_job_take_the_runs_own_wall_seconds_else_mlflows_start_to_end():
    hour = 3_600_000
    runs = [run(0, {CRR: [(10, 0.1)], "train/wall_seconds": [(10, 1800.0)]}, steps=10),
            # Resumed the next day: MLflow's 20 hours are not what it took; its 1.5 hours are.
            dataclasses.replace(run(1, {CRR: [(10, 0.2)], "train/wall_seconds": [(10, 5400.0)]},
                                    steps=10), start_time=0, end_time=20 * hour),
            # Predates the metric: MLflow's start to end.
            dataclasses.replace(run(2, {CRR: [(10, 0.3)]}, steps=10), start_time=hour, end_time=3 * hour),
            run(3, {CRR: [(10, 0.3)], "train/wall_seconds": [(10, 99.0)]}, steps=10, status="RUNNING")]
    assert [r.hours for r in runs] == [0.5, 1.5, 2.0, 99.0 / 3600]
    (row,) = halfway_rows(build_curves(runs, ["eval/crr"]))
    assert row[-1] == "1.50 (3)"  # the median of 0.5, 1.5 and 2.0; the RUNNING run is left out


def test_three_seeds_bootstrap_the_mean_reproducibly():
    # Six irregular values: enough distinct resample means that another seed moves the endpoints.
    values = [0.11, 0.52, 0.73, 0.97, 0.34, 0.08]
    runs = [run(s, {FR: [(5, v)]}) for s, v in enumerate(values)]
    [point] = build_curves(runs, ["eval/fr"]).points
    assert point.mean == pytest.approx(0.4583333) and point.n == 6
    assert min(values) <= point.low < point.mean < point.high <= max(values)
    # The percentile bootstrap with the fixed seed, so a rerun gives the same endpoints.
    expected = bootstrap((np.array(values),), np.mean, method="percentile",
                         random_state=BOOTSTRAP_SEED).confidence_interval
    assert (point.low, point.high) == (expected.low, expected.high)
    assert build_curves(runs, ["eval/fr"]).points == (point,)
    assert seed_interval(values) == (point.low, point.high)
    other = bootstrap((np.array(values),), np.mean, method="percentile",
                      random_state=BOOTSTRAP_SEED + 1).confidence_interval
    assert (other.low, other.high) != (point.low, point.high)  # so the seed is what fixes them
    assert seed_interval([0.3, 0.3, 0.3]) == (0.3, 0.3)


def test_grouping_drops_only_the_seed_and_how_a_run_ran():
    # compile and keep_checkpoints say how a run ran, not what it computed: they pool.
    runs = [run(0, {FR: [(1, 1.0)]}, tau_f="0.90", compile="on"),
            run(1, {FR: [(1, 0.0)]}, tau_f="0.9", compile="auto", keep_checkpoints=True),
            run(1, {FR: [(1, 0.5)]}, tau_f="0.7"), run(0, {FR: [(1, 0.2)]}, task="SwimmerVel",
                                                      tau_f="0.9")]
    groups, warnings = group_runs(runs)
    # tau_f 0.90 and 0.9 are one value; seeds 0 and 1 pool; tau_f 0.7 and the other task do not.
    assert [(g.label, [r.seed for r in g.runs]) for g in groups] == [
        (f"{HC} tau_f=0.7", ["1"]), (f"{HC} tau_f=0.9", ["0", "1"]),
        ("SwimmerVel tau_f=0.9", ["0"])]
    assert warnings == []
    assert all(not {"seed", "compile", "keep_checkpoints"} & set(dict(g.params)) for g in groups)
    assert dict(groups[1].params)["alpha"] == "0.5"
    curves = build_curves(runs, ["eval/fr"])
    assert cells(curves, f"{HC} tau_f=0.9", FR) == {1: (0.5, 0.0, 1.0, 2)}


def test_precision_auto_groups_with_the_precision_it_took():
    # seed 0 asked for auto on an AVX2 CPU (fp32), seed 1 for fp32; seed 2's auto took bf16
    bf16 = "train/bf16"
    runs = [run(0, {FR: [(1, 1.0)], bf16: [(1, 0.0)]}, precision="auto"),
            run(1, {FR: [(1, 0.0)], bf16: [(1, 0.0)]}, precision="fp32"),
            run(2, {FR: [(1, 0.5)], bf16: [(1, 1.0)]}, precision="auto")]
    groups, _ = group_runs(runs)
    assert [(g.label, [r.seed for r in g.runs]) for g in groups] == [
        (f"{HC} precision=bf16", ["2"]), (f"{HC} precision=fp32", ["0", "1"])]
    # a run that never logged what it took keeps its 'auto'
    [alone] = group_runs([run(0, {FR: [(1, 1.0)]}, precision="auto")])[0]
    assert dict(alone.params)["precision"] == "auto"


def test_a_run_recorded_before_a_field_existed_groups_with_its_config():
    # seed 0 predates candidate_pick and critic_warmup; seed 1 logs their defaults, seed 2 not
    runs = [run(0, {FR: [(1, 1.0)]}), run(1, {FR: [(1, 0.0)]}, candidate_pick="q_r", critic_warmup=0),
            run(2, {FR: [(1, 0.5)]}, candidate_pick="first_feasible")]
    groups, _ = group_runs(runs)
    assert [(g.label, [r.seed for r in g.runs]) for g in groups] == [
        (f"{HC} candidate_pick=first_feasible", ["2"]), (f"{HC} candidate_pick=q_r", ["0", "1"])]


def test_a_rerun_counts_once_and_a_finished_run_beats_a_running_one():
    runs = [run(0, {FR: [(1, 0.1)]}, start=1), run(0, {FR: [(1, 0.3)]}, start=2),
            run(1, {FR: [(1, 0.9)]}, start=3), run(1, {FR: [(1, 0.5)]}, status="RUNNING", start=4)]
    curves = build_curves(runs, ["eval/fr"])
    # seed 0: the later FINISHED run (0.3); seed 1: the FINISHED run (0.9) over the newer RUNNING
    # one.
    assert cells(curves, HC, FR) == {1: (pytest.approx(0.6), 0.3, 0.9, 2)}
    [warning] = curves.warnings
    assert warning.startswith(f"2 FINISHED runs of one job ({HC}, seed 0)")
    assert not curves.groups[0].running


def test_a_resumed_job_s_curve_is_stitched_onto_its_killed_attempts():
    # Seed 0 was killed twice (after step 20, then after 30) and resumed; each attempt re-logs
    # its checkpoint's step, and the latest value of a step stands.
    runs = [run(0, {CRR: [(10, 0.1), (20, 0.2)], FR: [(10, 1.0)]}, status="KILLED", start=1),
            run(0, {CRR: [(20, 0.25), (30, 0.3)]}, status="KILLED", start=2),
            run(0, {CRR: [(30, 0.35), (40, 0.4)]}, start=3),
            # A KILLED run newer than the one chosen is not an earlier attempt of it.
            run(0, {CRR: [(50, 9.0)]}, status="KILLED", start=4),
            # Seed 1 has only a FAILED run: no curve of its own.
            run(1, {CRR: [(10, 0.9)]}, status="FAILED", start=5)]
    curves = build_curves(runs, ["eval/fr", "eval/crr"])
    assert [r.seed for r in curves.groups[0].runs] == ["0"]
    assert {s: v[0] for s, v in cells(curves, HC, CRR).items()} == {
        10: 0.1, 20: 0.25, 30: 0.35, 40: 0.4}
    assert cells(curves, HC, FR) == {10: (1.0, None, None, 1)}
    # Only KILLED or FAILED runs: nothing to draw.
    with pytest.raises(DataError, match="no FINISHED job run logged"):
        build_curves(runs[:2], ["eval/crr"])


def test_a_job_trained_on_from_a_shorter_config_has_that_run_s_curve_up_to_where_it_left_off():
    # a: 20 steps, killed after 10 and resumed; b (30 steps) trained on from a's step 20; c (40
    # steps) from b's step 30, killed after 35 and resumed. a's and b's later points are not c's.
    def tagged(r, digest, source=None):
        tags = {**r.tags, "aegis.config_digest": digest}
        return dataclasses.replace(r, tags={**tags, **({"aegis.continued_from": source} if source else {})})

    runs = [tagged(run(0, {CRR: [(5, 0.05), (10, 0.1)]}, steps=20, status="KILLED", start=1), "a"),
            tagged(run(0, {CRR: [(10, 0.11), (15, 0.15), (20, 0.2)]}, steps=20, start=2), "a"),
            tagged(run(0, {CRR: [(25, 0.25), (30, 0.3)]}, steps=30, start=3), "b", "a@20"),
            tagged(run(0, {CRR: [(35, 0.35)]}, steps=40, status="KILLED", start=4), "c", "b@30"),
            tagged(run(0, {CRR: [(35, 0.36), (40, 0.4)]}, steps=40, start=5), "c"),
            # seed 1 names a source that is not in the store: its own points alone
            tagged(run(1, {CRR: [(35, 0.5), (40, 0.6)]}, steps=40, start=6), "d", "gone@30")]
    groups, _ = group_runs(runs)
    curve = {g.params: {r.seed: dict(r.history[CRR]) for r in g.runs} for g in groups}
    [c] = [v for k, v in curve.items() if ("steps", "40") in k]
    assert c == {"0": {5: 0.05, 10: 0.11, 15: 0.15, 20: 0.2, 25: 0.25, 30: 0.3, 35: 0.36, 40: 0.4},
                 "1": {35: 0.5, 40: 0.6}}
    [b] = [v for k, v in curve.items() if ("steps", "30") in k]
    assert b == {"0": {5: 0.05, 10: 0.11, 15: 0.15, 20: 0.2, 25: 0.25, 30: 0.3}}


def test_missing_metrics_are_absent_and_nan_is_left_out_of_n():
    old = run(0, {FR: [(10, 1.0)], CRR: [(10, math.nan)]})  # an older run: no calib metrics
    new = run(1, {FR: [(10, 0.5)], CRR: [(10, 0.4)], GAP: [(10, 0.3), (10, 0.2)]})
    curves = build_curves([old, new])
    assert curves.metrics == (FR, CRR, GAP)
    assert cells(curves, HC, CRR) == {10: (0.4, None, None, 1)}
    # A step logged twice (a resumed job's re-evaluation) keeps its later value, from one seed.
    assert cells(curves, HC, GAP) == {10: (0.2, None, None, 1)}
    assert {p.metric for p in curves.points} == {FR, CRR, GAP}
    assert curves.notes[0].startswith(
        "not logged by any run (left out): eval/cost_return_undiscounted/2.0,")
    # Asked for by name, a metric no run logged is an error; a wrong budget names the logged ones.
    with pytest.raises(DataError, match=r"^no FINISHED job run logged calib/q_r_gap_p90$"):
        build_curves([old, new], ["eval/fr", "calib/q_r_gap_p90"], required=True)
    with pytest.raises(DataError, match=r"logged eval/fr/4.0; budgets logged: 2.0 \(pick one"):
        build_curves([old, new], ["eval/fr"], budget=4.0, required=True)


def test_metric_names_map_to_logged_keys_and_an_unknown_one_is_named():
    assert metric_keys(["eval/fr", "calib/q_f_gap_p90"], 4) == {
        "eval/fr": "eval/fr/4.0", "calib/q_f_gap_p90": "calib/q_f_gap_p90"}
    with pytest.raises(ConfigError, match=r"^unknown metric 'eval/frr'; metrics: eval/fr, "):
        metric_keys(["eval/frr"])


# ---- through MLflow -----------------------------------------------------------------------------

def make_store(uri: str, artifacts) -> str:
    """Experiment 'grid': a sweep parent; alpha 0.5 with seeds 0, 1 FINISHED and seed 2 RUNNING,
    seed 3 FAILED; alpha 0.9 with seed 0. Experiment 'empty' has no runs, 'orphans' one job run
    with no parent. Returns the parent id."""
    from mlflow.tracking import MlflowClient

    client = MlflowClient(tracking_uri=uri)
    eid = client.create_experiment("grid", artifact_location=artifacts.as_uri())
    parent = client.create_run(eid, run_name="grid",
                               tags={"aegis.kind": "sweep", "aegis.sweep": "grid"})
    jobs = [(0.5, 0, "FINISHED", [0.2, 0.6]), (0.5, 1, "FINISHED", [0.4, 1.0]),
            (0.5, 2, "RUNNING", [0.9]), (0.5, 3, "FAILED", [0.0]), (0.9, 0, "FINISHED", [0.3, 0.7])]
    for alpha, seed, status, frs in jobs:
        run_ = client.create_run(eid, run_name=f"{HC}-a{alpha}-n8-s{seed}", tags={
            "mlflow.parentRunId": parent.info.run_id, "aegis.kind": "job", "aegis.sweep": "grid",
            "aegis.task": HC, "aegis.config_digest": f"{alpha}-{seed}"})
        rid = run_.info.run_id
        for key, value in {"task": "OfflineHalfCheetahVelocityGymnasium-v1", "alpha": alpha,
                           "penalty": 8.0, "seed": seed}.items():
            client.log_param(rid, key, value)
        for i, fr in enumerate(frs):
            client.log_metric(rid, FR, fr, step=100 * (i + 1))
            client.log_metric(rid, GAP, 0.1 * seed, step=100 * (i + 1))
        if status != "RUNNING":
            client.set_terminated(rid, status)
    client.create_experiment("empty")
    orphans = client.create_experiment("orphans", artifact_location=artifacts.as_uri())
    orphan = client.create_run(orphans, run_name=f"{HC}-a0.5-n8-s0", tags={"aegis.kind": "job"})
    client.log_param(orphan.info.run_id, "seed", 0)
    client.log_metric(orphan.info.run_id, FR, 0.5, step=100)
    client.set_terminated(orphan.info.run_id)
    return parent.info.run_id


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("store")
    uri = f"sqlite:///{tmp / 'mlflow.db'}"
    return uri, make_store(uri, tmp / "artifacts")


def test_curves_from_mlflow_write_csv_png_and_log_them_on_the_parent(store, tmp_path, monkeypatch,
                                                                     capsys):
    from mlflow.tracking import MlflowClient

    uri, parent = store
    monkeypatch.setenv("MLFLOW_TRACKING_URI", uri)
    assert main(["curves", "--experiment", "grid", "--out", str(tmp_path / "out")]) == 0
    out = capsys.readouterr().out
    rows = list(csv.DictReader(io.StringIO((tmp_path / "out" / "curves.csv").read_text())))
    assert list(rows[0]) == ["group", "metric", "step", "mean", "low", "high", "n"]
    by_key = {(r["group"], r["metric"], r["step"]): r for r in rows}
    # alpha 0.5, step 100: seeds 0, 1 and the RUNNING seed 2 (0.2, 0.4, 0.9); the FAILED seed 3
    # does not count. Step 200: seeds 0 and 1 only, so min-max.
    first = by_key[(f"{HC} a=0.5", FR, "100")]
    assert float(first["mean"]) == pytest.approx(0.5) and first["n"] == "3"
    assert 0.2 <= float(first["low"]) < 0.5 < float(first["high"]) <= 0.9
    assert by_key[(f"{HC} a=0.5", FR, "200")] == {
        "group": f"{HC} a=0.5", "metric": FR, "step": "200", "mean": "0.8", "low": "0.6",
        "high": "1.0", "n": "2"}
    assert by_key[(f"{HC} a=0.9", FR, "200")]["mean"] == "0.7"
    assert by_key[(f"{HC} a=0.9", FR, "200")]["low"] == ""
    assert {r["metric"] for r in rows} == {FR, GAP}  # nothing else was logged
    assert (tmp_path / "out" / "curves.png").read_bytes().startswith(b"\x89PNG")
    assert f"| {HC} a=0.5 | 3 (1 running) | 200  |" in out
    assert f"logged both on the sweep's parent run {parent} (artifacts curves/)" in out
    logged = {a.path for a in MlflowClient(tracking_uri=uri).list_artifacts(parent, "curves")}
    assert logged == {"curves/curves.csv", "curves/curves.png"}


def test_finished_only_no_log_and_no_parent(store, tmp_path, monkeypatch, capsys):
    uri, _ = store
    monkeypatch.setenv("MLFLOW_TRACKING_URI", uri)
    assert main(["curves", "--experiment", "grid", "--finished-only", "--no-log",
                 "--metric", "eval/fr", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    rows = list(csv.DictReader(io.StringIO((tmp_path / "curves.csv").read_text())))
    step_100 = next(r for r in rows if r["group"] == f"{HC} a=0.5" and r["step"] == "100")
    assert (step_100["mean"], step_100["low"], step_100["high"], step_100["n"]) == (
        "0.30000000000000004", "0.2", "0.4", "2")
    assert {r["metric"] for r in rows} == {FR}
    assert "running" not in out and "logged" not in out
    # Job runs without a sweep parent: the files are written, logging is skipped with a note.
    assert main(["curves", "--experiment", "orphans", "--out", str(tmp_path / "orphans")]) == 0
    assert ("not logged: the runs have no sweep parent run (aegis.kind=sweep) in the experiment"
            in capsys.readouterr().out)
    assert (tmp_path / "orphans" / "curves.png").is_file()


@pytest.mark.parametrize("argv, message", [
    (["--experiment", "nope"],
     "aegis curves: error: no MLflow experiment 'nope' at {uri}; experiments there: Default, "
     "empty, grid, orphans"),
    (["--experiment", "empty"],
     "aegis curves: error: experiment 'empty' has no job runs (runs tagged aegis.kind=job)"),
    (["--experiment", "grid", "--metric", "eval/frr"],
     "aegis curves: error: unknown metric 'eval/frr'; metrics: eval/fr, eval/crr, "
     "eval/cost_return_undiscounted, eval/mean_speed, eval/discounted_speed, eval/fallback_rate, eval/disagree_rate, eval/v_f_initial, eval/first_in_budget_step, eval/q_f_gap_policy, eval/filter_overspend, eval/overspend_warned, eval/q_r_gap_policy, calib/q_f_gap_mean, "
     "calib/q_f_gap_p90, calib/q_r_gap_mean, calib/q_r_gap_p90, calib/q_f_mean, calib/g_c_mean, "
     "calib/q_r_mean, calib/g_r_mean"),
    (["--experiment", "grid", "--metric", "eval/crr"],
     "aegis curves: error: no FINISHED or RUNNING job run logged eval/crr/2.0"),
    (["--experiment", "grid", "--pool", "evalevery"],
     "aegis curves: error: --pool: unknown config field 'evalevery'"),
    (["--experiment", "grid", "--window", "0"],
     "aegis curves: error: --window must be a positive number of steps, got 0"),
    (["--experiment", "grid", "--band", "nan"],
     "aegis curves: error: --band must be a positive number, got nan"),
])
def test_cli_errors_are_one_line_exit_2(store, tmp_path, monkeypatch, capsys, argv, message):
    uri, _ = store
    monkeypatch.setenv("MLFLOW_TRACKING_URI", uri)
    assert main(["curves", *argv, "--out", str(tmp_path)]) == 2
    assert capsys.readouterr().err == message.format(uri=uri) + "\n"
    assert not (tmp_path / "curves.csv").exists()


def test_step_tick_labels_are_short():
    from aegis.curves import _step_label

    assert [_step_label(x) for x in (500, 2500, 12500, 1_000_000, 0)] == ["500", "2.5k", "12.5k", "1M", "0"]


def test_pooling_eval_every_joins_seeds_read_at_different_steps_and_averages_what_each_step_has():
    # Seed 0 evaluated every 10 steps, seeds 1-2 every 5: unpooled they are two groups.
    runs = [run(0, {CRR: [(30, 0.30), (40, 0.40)]}, steps=40, critic_warmup=20, eval_every=10),
            run(1, {CRR: [(25, 0.0), (30, 0.10), (35, 0.2), (40, 0.25)]}, steps=40, critic_warmup=20,
                eval_every=5),
            run(2, {CRR: [(25, 0.1), (30, 0.20), (35, 0.3), (40, 0.55)]}, steps=40, critic_warmup=20,
                eval_every=5),
            run(0, {CRR: [(40, 0.9)]}, alpha=0.9, steps=40, critic_warmup=20, eval_every=10)]
    assert len(build_curves(runs[:3], ["eval/crr"]).groups) == 2
    curves = build_curves(runs, ["eval/crr"], pool=("eval_every",))
    assert [g.label for g in curves.groups] == [f"{HC} a=0.5", f"{HC} a=0.9"]
    at = cells(curves, f"{HC} a=0.5", CRR)
    assert at[30][0] == pytest.approx(0.2) and at[30][3] == 3
    assert at[35] == (pytest.approx(0.25), 0.2, 0.3, 2)  # seed 0 was not read there
    (row, _) = halfway_rows(curves)
    assert row[2].startswith("0.20") and row[3].startswith("0.40") and row[4] == "+0.200"
    assert any(n.startswith("pooled over eval_every") for n in curves.notes)


@pytest.mark.parametrize("field, message", [
    ("eval_evry", "--pool: unknown config field 'eval_evry'"),
    ("task", "--pool: 'task' cannot be pooled over (a curve is of one task)"),
    ("seed", "--pool: 'seed' cannot be pooled over (seeds are pooled always)")])
def test_a_bad_pool_field_is_named(field, message):
    with pytest.raises(ConfigError, match=re.escape(message)):
        build_curves([run(0, {CRR: [(1, 0.1)]})], ["eval/crr"], pool=(field,))
