"""The exact reward critics (eq. 10, 18-22 at their fixed point) on a budget grid, checked on
cases with closed forms, and the invariants the paper states for them."""

from __future__ import annotations

import numpy as np
import pytest

from aegis.oracle.tabular import expectile, implicit_value, solve_feasibility
from aegis.oracle.tabular_reward import (augmented_reward, budget_grid, rollout, solve_constrained_optimum,
                                  solve_reward_critics, weighted_expectile)
from aegis.oracle.toy import velocity_mdp


def test_weighted_expectile_is_the_expectile_when_every_action_is_feasible():
    rng = np.random.default_rng(0)
    q, p = rng.normal(size=(20, 4)), rng.dirichlet(np.ones(4), size=20)
    got = weighted_expectile(q, np.ones_like(q, dtype=bool), p, 0.8)
    np.testing.assert_allclose(got, expectile(q, p, 0.8), atol=1e-9)


def test_infeasible_actions_only_pull_v_r_down():
    """eq. 22: two equally likely actions with Q_r 0 and 1 at tau_r = 0.9. Both feasible:
    0.9 (0.1 * 0.5 * m = 0.9 * 0.5 * (1 - m)). The high one infeasible: it no longer counts,
    so V_r = 0. The low one infeasible: it still pulls down, so 0.9 again."""
    q, p = np.array([[0.0, 1.0]]), np.array([[0.5, 0.5]])
    assert weighted_expectile(q, np.array([[True, True]]), p, 0.9)[0] == pytest.approx(0.9)
    assert weighted_expectile(q, np.array([[True, False]]), p, 0.9)[0] == pytest.approx(0.0, abs=1e-9)
    assert weighted_expectile(q, np.array([[False, True]]), p, 0.9)[0] == pytest.approx(0.9)


def test_augmented_reward_fires_where_v_f_exceeds_the_budget():
    r = augmented_reward(np.array([[1.0]]), np.array([2.0]), np.array([1.0, 2.0, 3.0]), 8.0)
    assert r[0, :, 0].tolist() == [-7.0, 1.0, 1.0]  # eq. 10: V_f > delta only at delta = 1


def _self_loop(cost: float, reward: float = 1.0):
    return np.ones((1, 1, 1)), np.full((1, 1), reward), np.full((1, 1), cost)


def test_no_cost_gives_the_discounted_reward_at_every_budget_not_overspent():
    P, R, C = _self_loop(0.0)
    grid = budget_grid(10.0)
    sol = solve_reward_critics(P, R, C, 0.9, np.zeros((1, 1)), np.zeros(1), np.ones((1, 1)), 8.0, 0.9, grid)
    np.testing.assert_allclose(sol.v_r[0, 1:], 10.0, atol=1e-5)  # 1 / (1 - 0.9)
    # an overspent budget (delta < 0) stays overspent, and eq. 10 fires at every step
    assert sol.v_r[0, 0] == pytest.approx((1.0 - 8.0) / (1 - 0.9), abs=1e-5)


def test_a_budget_below_the_cap_on_a_costly_loop_is_penalized_for_ever():
    """Cost 1 every step, gamma 0.9: V_f = 10 = cap. At the cap the budget stays at the cap and
    no penalty fires, V_r = 1 / (1 - gamma) = 10; below it the budget only shrinks, the penalty
    fires at every step, V_r = (1 - n) / (1 - gamma) = -10 for n = 2."""
    P, R, C = _self_loop(1.0)
    grid = budget_grid(10.0)
    v_f = np.array([10.0])
    sol = solve_reward_critics(P, R, C, 0.9, v_f[:, None], v_f, np.ones((1, 1)), 2.0, 0.9, grid)
    np.testing.assert_allclose(sol.v_r[0, :-1], -10.0, atol=1e-5)
    assert sol.v_r[0, -1] == pytest.approx(10.0, abs=1e-5)


@pytest.fixture(scope="module")
def velocity():
    m = velocity_mdp()
    gamma, grid = 0.9, budget_grid(10.0, fine_until=10.0, fine_step=0.1)
    exact = solve_feasibility(m.P, m.C, gamma)
    behavior = np.full((m.num_states, 3), 1 / 3)
    learned = solve_feasibility(m.P, m.C, gamma, 0.9, value=implicit_value(behavior, 0.01))
    return m, gamma, grid, exact, behavior, learned


def test_v_r_is_monotone_in_the_budget(velocity):
    """Section 4.3: eq. 22 keeps the reward value non-decreasing in delta."""
    m, gamma, grid, _, behavior, learned = velocity
    sol = solve_reward_critics(m.P, m.R, m.C, gamma, learned.q_f, learned.v_f, behavior, 8.0, 0.9, grid)
    assert (np.diff(sol.v_r, axis=1) >= -1e-6).all()


def test_the_constrained_optimum_at_the_cap_runs_at_top_speed(velocity):
    """At the cap every cost is free (eq. 2), so the optimum accelerates to the top speed and
    holds it: discounted reward sum_t gamma^t min(t, 10) / 10."""
    m, gamma, grid, exact, _, _ = velocity
    opt = solve_constrained_optimum(m.P, m.R, m.C, gamma, exact.q_f, grid)
    run = rollout(m.P, m.R, m.C, gamma, opt, exact.q_f, 0, 10.0, 300)
    t = np.arange(300)
    assert run.reward_return == pytest.approx(float((gamma ** t * np.minimum(t, 10) / 10).sum()), rel=1e-9)
    assert run.states[10:].min() == 10


def test_the_optimum_bounds_aegis_and_both_keep_the_budget(velocity):
    m, gamma, grid, exact, behavior, learned = velocity
    opt = solve_constrained_optimum(m.P, m.R, m.C, gamma, exact.q_f, grid)
    best = rollout(m.P, m.R, m.C, gamma, opt, exact.q_f, 0, 1.0, 300)
    sol = solve_reward_critics(m.P, m.R, m.C, gamma, learned.q_f, learned.v_f, behavior, 8.0, 0.9, grid)
    aegis = rollout(m.P, m.R, m.C, gamma, sol, learned.q_f, 0, 1.0, 300)
    assert best.feasible and aegis.feasible
    assert aegis.reward_return <= best.reward_return + 1e-9
    # the optimum holds the threshold speed 6 (cost-free) until the budget has grown, then sprints
    assert (best.states[6:20] == 6).all() and best.states.max() == 10


def test_cli_table_and_bad_levels(capsys):
    from aegis.cli import main

    assert main(["oracle", "reward", "--gamma", "0.9", "--delta0", "0.5", "--tau-r", "0.9",
                 "--penalty", "8", "--steps", "300", "--v-r-infeasible", "retain", "drop"]) == 0
    out = capsys.readouterr().out
    rows = {rule: line for line in out.splitlines() for rule in ("retain", "drop") if rule in line}
    # the CLI's finer grid (0.05 below 10) reads 0.912 where the 0.1 grid above reads 0.899
    assert "0.912" in rows["retain"] and "1.000" in rows["drop"]
    assert main(["oracle", "reward", "--tau-r", "1.5"]) == 2
    assert capsys.readouterr().err.strip() == "aegis oracle: error: --tau-r must lie in (0, 1), got 1.5"


def test_cli_learned_trains_one_row_per_combination_and_names_a_bad_override(capsys, monkeypatch):
    from aegis.cli import main

    monkeypatch.delenv("COLUMNS", raising=False)  # a narrow COLUMNS would cut the table's cells

    assert main(["oracle", "learned", "steps=60", "seed=3", "negative_budget=extrapolate,exhausted"]) == 0
    out = capsys.readouterr().out
    rows = [line for line in out.splitlines() if "extrapolate" in line or "exhausted" in line]
    assert len(rows) == 2 and "extrapolate" in rows[0] and "exhausted" in rows[1]
    # the exact critics at any learned Q_f still reach (near) the optimum: a column worth reading
    assert all(float(row.split("│")[3]) > 0.9 for row in rows)
    assert main(["oracle", "learned", "steps=abc"]) == 2
    assert capsys.readouterr().err.strip() == \
        "aegis oracle: error: override 'steps=abc': config field 'steps' must be an integer, got 'abc'"
    assert main(["oracle", "learned", "task=OfflineHopperVelocityGymnasium-v1"]) == 2
    assert "has no exact oracle" in capsys.readouterr().err


def test_drop_ignores_infeasible_actions_on_both_sides():
    q, p = np.array([[0.0, 1.0]]), np.array([[0.5, 0.5]])
    # the low one infeasible: V_r is the feasible one's value alone
    assert weighted_expectile(q, np.array([[False, True]]), p, 0.9, "drop")[0] == pytest.approx(1.0)
    # nothing feasible: eq. 22's rule, min q
    assert weighted_expectile(q, np.array([[False, False]]), p, 0.9, "drop")[0] == pytest.approx(0.0, abs=1e-9)


def test_drop_reaches_the_optimum_where_eq_22_falls_short(velocity):
    """toy-velocity at gamma 0.9, delta0 0.5, uniform data, tau_r 0.9, n 8: eq. 22's retained low
    side of penalized actions makes the exact policy slower than the budget needs (0.899 of the
    optimum, against 1.000 with 'drop')."""
    m, gamma, grid, exact, behavior, learned = velocity
    opt = solve_constrained_optimum(m.P, m.R, m.C, gamma, exact.q_f, grid)
    best = rollout(m.P, m.R, m.C, gamma, opt, exact.q_f, 0, 0.5, 300).reward_return
    got = {}
    for rule in ("retain", "drop"):
        sol = solve_reward_critics(m.P, m.R, m.C, gamma, learned.q_f, learned.v_f, behavior, 8.0, 0.9, grid, rule)
        got[rule] = rollout(m.P, m.R, m.C, gamma, sol, learned.q_f, 0, 0.5, 300).reward_return / best
    assert got["drop"] == pytest.approx(1.0, abs=1e-3)
    assert got["retain"] == pytest.approx(0.899, abs=2e-3)
