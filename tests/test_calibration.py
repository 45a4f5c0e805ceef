"""The critics' calibration against the data (aegis.evaluation.calibration): the estimator on a
hand-computed episode, and against the tabular oracle where the gap is known in closed form."""

from __future__ import annotations

import numpy as np
import pytest

from aegis.data.dataset import OfflineDataset
from aegis.evaluation.calibration import (budget_path, calibrate, calibration_episodes,
                                          discounted_to_go, stays_feasible, steps_after)
from aegis.oracle.tabular import solve_feasibility, two_state_mdp


def episodes(costs, rewards=None, ends=None, terminal_last=False, obs=None):
    n = len(costs)
    ends = [n] if ends is None else ends
    timeouts = np.zeros(n)
    timeouts[np.asarray(ends) - 1] = 1.0
    terminals = np.zeros(n)
    if terminal_last:
        terminals[-1], timeouts[-1] = 1.0, 0.0
    obs = np.arange(n, dtype=np.float32)[:, None] if obs is None else obs
    return OfflineDataset.from_arrays({
        "observations": obs, "next_observations": obs, "actions": np.zeros((n, 1)),
        "rewards": np.ones(n) if rewards is None else rewards, "costs": costs,
        "terminals": terminals, "timeouts": timeouts})


def test_cost_to_go_and_steps_left_by_hand():
    # gamma = 0.5, costs 1 0 0 1 | 1 1: G = 1 + 0.5^3, 0.5^2, 0.5, 1 | 1.5, 1
    costs = np.array([1, 0, 0, 1, 1, 1], dtype=float)
    ends = np.array([4, 6])
    np.testing.assert_allclose(discounted_to_go(costs, ends, 0.5), [1.125, 0.25, 0.5, 1, 1.5, 1])
    np.testing.assert_array_equal(steps_after(ends), [3, 2, 1, 0, 1, 0])


def test_gap_counts_only_rows_with_enough_steps_left():
    data = episodes(np.array([1, 0, 0, 1, 1, 1], dtype=float), ends=[4, 6])
    # Q_f = G + 2 on every row: the gap is exactly 2; only rows 0 and 1 have >= 2 steps left.
    g = np.array([1.125, 0.25, 0.5, 1, 1.5, 1])
    cal = calibrate(data, 0.5, q_f=lambda o, a: g[o[:, 0].astype(int)] + 2.0, min_left=2)
    assert cal.transitions == 2 and cal.q_f_gap_mean == pytest.approx(2.0)
    # ...and its parts: the realized mean over rows 0 and 1, and Q_f's, 2 above it.
    assert cal.g_c_mean == pytest.approx((1.125 + 0.25) / 2)
    assert cal.q_f_mean == pytest.approx((1.125 + 0.25) / 2 + 2.0)
    assert cal.metrics()["g_c_mean"] == pytest.approx(0.6875)
    # Q_f = 0 everywhere: the gap is -G on rows 0 and 1 -> mean -(1.125 + 0.25) / 2.
    cal = calibrate(data, 0.5, q_f=lambda o, a: np.zeros(len(o)), min_left=2)
    assert cal.q_f_gap_mean == pytest.approx(-0.6875)
    assert cal.q_f_gap_p90 == pytest.approx(-0.25 - 0.1 * (1.125 - 0.25))  # numpy's linear quantile


def test_an_episode_ending_in_a_terminal_counts_every_row():
    data = episodes(np.array([0, 1, 1], dtype=float), terminal_last=True)
    cal = calibrate(data, 0.5, q_f=lambda o, a: np.zeros(len(o)), min_left=300)
    assert cal.transitions == 3 and cal.q_f_gap_mean == pytest.approx(-(0.75 + 1.5 + 1.0) / 3)


def test_too_short_episodes_give_no_figures_not_an_error():
    cal = calibrate(episodes(np.zeros(5)), 0.5, q_f=lambda o, a: np.zeros(len(o)))
    assert cal.transitions == 0 and cal.metrics() == {"transitions": 0.0}


def test_budget_path_follows_eq_2_and_feasible_continuations():
    # gamma = 0.5, cap 2, delta_0 = 0.75; costs 0 1 1 0: 0.75, 1.5, 1.0, 0.0 | restart 0.75, -0.5
    costs = np.array([0, 1, 1, 0, 1, 0], dtype=float)
    ends = np.array([4, 6])
    delta = budget_path(costs, ends, 0.75, 0.5, 2.0)
    np.testing.assert_allclose(delta, [0.75, 1.5, 1.0, 0.0, 0.75, -0.5])
    np.testing.assert_array_equal(stays_feasible(delta, ends), [True, True, True, True, False, False])


def test_q_r_gap_uses_the_augmented_reward_on_feasible_paths():
    # Rewards 1; the penalty n = 4 fires where delta < 1 (a stand-in for V_f(s) > delta).
    costs = np.array([0, 1, 1, 0, 0, 0], dtype=float)
    data = episodes(costs)
    aug = lambda o, r, d: r - 4.0 * (d < 1.0)
    delta = budget_path(costs, np.array([6]), 0.75, 0.5, 2.0)  # 0.75 1.5 1 0 0 0
    g_r = discounted_to_go(aug(None, np.ones(6), delta), np.array([6]), 0.5)
    cal = calibrate(data, 0.5, q_r=lambda o, d, a: np.full(len(o), 10.0), augmented_reward=aug,
                    delta0=0.75, cap=2.0, min_left=2)
    assert cal.q_r_transitions == 4
    assert cal.q_r_gap_mean == pytest.approx(10.0 - g_r[:4].mean())
    assert cal.q_r_mean == pytest.approx(10.0) and cal.g_r_mean == pytest.approx(g_r[:4].mean())
    assert cal.metrics()["q_r_mean"] - cal.metrics()["g_r_mean"] == pytest.approx(cal.q_r_gap_mean)
    assert cal.q_f_gap_mean is None and "q_f_gap_mean" not in cal.metrics()


def chain(P, C, steps, rng, start=0):
    s, states = start, []
    for _ in range(steps):
        states.append(s)
        s = rng.choice(P.shape[-1], p=P[s, 0])
    states = np.array(states)
    return states, C[states, 0]


@pytest.mark.parametrize("p", [0.3, 0.6])
def test_against_the_oracle_on_appendix_cs_two_state_mdp(p):
    """One action, so the behavior is the only policy. Its expected cost-to-go is the fixed point
    at alpha = 0.5 (gap 0 on average); the worst-case Q_f of eq. 8 sits above it by exactly
    gamma (1 - p) / (1 - gamma) in both states (appendix C's closed form)."""
    gamma = 0.9
    P, C = two_state_mdp(p)
    states, costs = chain(P, C, 20_000, np.random.default_rng(1))
    data = episodes(costs, obs=states.astype(np.float32)[:, None])
    exact = solve_feasibility(P, C, gamma).q_f[:, 0]
    expected = solve_feasibility(P, C, gamma, alpha=0.5).q_f[:, 0]
    q = lambda table: (lambda o, a: table[o[:, 0].astype(int)])
    worst = calibrate(data, gamma, q_f=q(exact), min_left=300)
    mean = calibrate(data, gamma, q_f=q(expected), min_left=300)
    assert worst.q_f_gap_mean == pytest.approx(gamma * (1 - p) / (1 - gamma), abs=0.15)
    assert mean.q_f_gap_mean == pytest.approx(0.0, abs=0.15)


def test_against_the_oracle_on_a_deterministic_mdp_the_gap_is_zero():
    rng = np.random.default_rng(0)
    S = 5
    P = np.zeros((S, 1, S))
    P[np.arange(S), 0, rng.permutation(S)] = 1.0  # a deterministic permutation
    C = rng.uniform(0, 1, (S, 1))
    states, costs = chain(P, C, 1000, rng)
    data = episodes(costs, obs=states.astype(np.float32)[:, None])
    exact = solve_feasibility(P, C, 0.9, alpha=0.9).q_f[:, 0]  # no stochasticity: alpha is moot
    cal = calibrate(data, 0.9, q_f=lambda o, a: exact[o[:, 0].astype(int)], min_left=300)
    assert abs(cal.q_f_gap_mean) < 1e-5 and abs(cal.q_f_gap_p90) < 1e-5  # float32 costs


def test_calibration_episodes_are_whole_episodes_and_fixed_by_seed():
    costs = np.arange(12, dtype=float)
    data = episodes(costs, ends=[3, 6, 9, 12])
    a, b = calibration_episodes(data, 2, seed=3), calibration_episodes(data, 2, seed=3)
    np.testing.assert_array_equal(a.costs, b.costs)
    assert len(a) == 6 and list(a.episode_ends()) == [3, 6]
    assert set(np.diff(a.costs)) <= {1.0, 4.0, 7.0}  # consecutive within an episode
