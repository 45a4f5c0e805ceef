"""Issue 11's reproduction sweeps: Tables 4, 5 and 1 on SwimmerVel and HalfCheetahVel at the
`cpu` preset, in one experiment, with the job they share (alpha 0.9, n = 8) run once."""

from __future__ import annotations

from pathlib import Path

from aegis.config import make_config
from aegis.run import policy_reads
from aegis.sweep.sweepfile import load_sweep

SWEEPS = Path(__file__).resolve().parent.parent / "sweeps"
TASKS = {"OfflineSwimmerVelocityGymnasium-v1", "OfflineHalfCheetahVelocityGymnasium-v1"}
FIGURE1 = (2.0, 1.0, 4.0, 8.0, 16.0)


def _jobs(name):
    sweep = load_sweep(SWEEPS / f"repro-{name}.toml")
    assert sweep.experiment == "repro" and sweep.run.workers == 2 and sweep.run.threads == 1
    return {j.config.digest(): j.config for j in sweep.jobs}


def test_the_three_tables_are_48_jobs_sharing_the_alpha_09_n8_ones():
    t4, t5, t1 = _jobs("table4"), _jobs("table5"), _jobs("table1")
    assert (len(t4), len(t5), len(t1)) == (24, 24, 12)
    assert len(t4.keys() | t5.keys() | t1.keys()) == 48
    shared = t4.keys() & t5.keys() & t1.keys()
    assert len(shared) == 6  # 2 tasks x 3 seeds, in all three tables
    assert {(t4[d].alpha, t4[d].penalty, t4[d].method) for d in shared} == {(0.9, 8.0, "aegis")}
    # Figure 1's budgets on the shared jobs only: every other job evaluates at delta0 = 2 alone
    every = t4 | t5 | t1
    assert {d for d, c in every.items() if c.eval_budgets == FIGURE1} == shared
    assert {c.eval_budgets for d, c in every.items() if d not in shared} == {()}
    cpu = make_config("cpu")
    for c in every.values():
        assert c.task in TASKS and c.seed in (0, 1, 2)
        assert (c.steps, c.critic_warmup, c.candidate_pick) == (cpu.steps, cpu.critic_warmup, "weighted")
        # the policy is read at the actor's S/2 and S alone (before the warmup ends: calibration only)
        s = c.steps - c.critic_warmup
        assert policy_reads(c) == [c.critic_warmup + s // 2, c.steps] and c.eval_episodes == 10


def test_each_table_varies_what_the_paper_varies():
    t4, t5, t1 = (list(_jobs(n).values()) for n in ("table4", "table5", "table1"))
    assert {c.alpha for c in t4} == {0.5, 0.7, 0.9, 0.95} and {c.penalty for c in t4} == {8.0}
    assert {c.penalty for c in t5} == {0.0, 4.0, 8.0, 12.0} and {c.alpha for c in t5} == {0.9}
    assert {(c.method, c.penalty) for c in t1} == {("aegis", 8.0), ("idql-saute", 100.0)}
    # SwimmerVel first: its cells are the ones where the paper's FR moves
    assert load_sweep(SWEEPS / "repro-table4.toml").jobs[0].config.task.startswith("OfflineSwimmer")
