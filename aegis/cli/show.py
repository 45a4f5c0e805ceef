"""Printing results as tables (rich)."""

from __future__ import annotations

import math
import os

import numpy as np
from rich.console import Console
from rich.table import Table


def fmt(x: float | None, digits: int = 3) -> str:
    """A number to `digits` places; "-" for a missing one (None or NaN)."""
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "-"
    return f"{x:.{digits}f}"


def print_oracle(cmp, console: Console) -> None:
    table = Table(title="feasibility critic: learned vs exact fixed point of T_f^alpha (eq. 9)")
    for col in ("s", "a", "Q_f learned", "Q_f exact", "rel. error"):
        table.add_column(col, justify="right")
    S, A = cmp.q_f.shape
    for s in range(S):
        for a in range(A):
            table.add_row(str(s), str(a), fmt(cmp.q_f[s, a]), fmt(cmp.q_f_exact[s, a]),
                          f"{100 * cmp.q_f_rel_error[s, a]:.1f}%")
    console.print(table)
    values = Table(title="feasibility value V_f (0 = min_a Q_f, 1 = max_a Q_f) and reward value rise")
    for col in ("s", "V_f", "min_a Q_f", "max_a Q_f", "position", "V_r(cap) - V_r(0)"):
        values.add_column(col, justify="right")
    for s in range(S):
        values.add_row(str(s), fmt(cmp.v_f[s]), fmt(cmp.q_f[s].min()), fmt(cmp.q_f[s].max()),
                       fmt(cmp.v_f_position[s], 2), fmt(cmp.v_r_rise[s]))
    console.print(values)
    console.print(f"max relative error of Q_f: {100 * cmp.q_f_rel_error.max():.2f}%   "
                  f"mean V_f position: {np.mean(cmp.v_f_position):.2f}")


PIPED_WIDTH = 240
"""Columns of a console that is no terminal (a pipe, a log file): Rich's 80 would cut the
evaluation table's 14 columns to an ellipsis each."""


def console() -> Console:
    """Rich's console on stdout, at PIPED_WIDTH where stdout is no terminal and COLUMNS is unset."""
    out = Console()
    if out.is_terminal or os.environ.get("COLUMNS"):
        return out
    return Console(width=PIPED_WIDTH)


def print_evaluation(report, console: Console) -> None:
    table = Table(title=f"evaluation on {report.task.short} ({report.episodes} episodes per budget)")
    for col in ("delta_0", "FR", "CRR", "cost return", "undiscounted cost", "reward return",
                "DSRL norm. reward", "speed", "speed (γ^t)", "fallback", "Q_r changed", "V_f(s_0)",
                "in budget at t", "Q_f - G_c (own)", "passed, overspent", "overspent, warned",
                "Q_r - G_r (own)"):
        table.add_column(col, justify="right")
    for s in report.summaries():
        table.add_row(fmt(s.budget, 2), fmt(s.fr, 2), fmt(s.crr), fmt(s.cost_return, 2),
                      fmt(s.cost_return_undiscounted, 1), fmt(s.reward_return, 1),
                      fmt(s.normalized_reward), fmt(s.mean_speed, 2), fmt(s.discounted_speed, 2),
                      fmt(s.fallback_rate), fmt(s.disagree_rate),
                      fmt(s.v_f_initial, 2), fmt(s.first_in_budget_step, 1),
                      fmt(s.q_f_gap_policy, 2), fmt(s.filter_overspend), fmt(s.overspend_warned),
                      fmt(s.q_r_gap_policy, 1))
    console.print(table)
    console.print("speed: mean over the episode of the velocity the cost measures (m/s), and "
                  "weighted by γ^t, as the discounted returns see it; "
                  "fallback: share of decisions with no candidate within the budget (appendix D "
                  "then takes the smallest Q_f); Q_r changed: share where Q_r's pick was not the "
                  "first feasible sample; in budget at t: first step with a candidate Q_f <= delta_t; "
                  "Q_f - G_c (own): the chosen action's Q_f against the discounted cost the episode "
                  "then paid; passed, overspent: share of steps with Q_f <= delta_t after which the "
                  "episode spent more than delta_t; overspent, warned: share of over-budget "
                  "episodes with a fallback before the budget ran out; Q_r - G_r (own): the chosen action's Q_r against the "
                  "training reward the episode then earned")


def print_job_result(result) -> None:
    out = console()
    if result.oracle is not None:
        print_oracle(result.oracle, out)
    if result.evaluation is not None:
        print_evaluation(result.evaluation, out)
    out.print(f"{result.steps} steps in {result.seconds:.1f} s ({result.steps_per_second:.1f} it/s); "
              f"job directory: {result.out_dir}")
