"""The exact oracle: contraction, limits in alpha, and appendix C's closed form."""

import numpy as np
import pytest

from aegis.oracle.figures import expectile_ratio_curve, plot_figure5
from aegis.oracle.tabular import (expectile, expectile_feasibility_backup, feasibility_backup,
                           implicit_value, solve_feasibility, two_state_closed_form, two_state_mdp)
from aegis.oracle.toy import random_mdp

GAMMA = 0.9


def _bisection_expectile(x, p, tau):
    lo, hi = x[p > 0].min(), x[p > 0].max()
    for _ in range(200):
        m = (lo + hi) / 2
        u = x - m
        lo, hi = (m, hi) if (p * np.abs(tau - (u < 0)) * u).sum() > 0 else (lo, m)
    return (lo + hi) / 2


def test_expectile_matches_its_defining_equation():
    rng = np.random.default_rng(1)
    for _ in range(300):
        n = rng.integers(1, 7)
        x = rng.normal(size=n).round(1)  # rounding makes ties
        p = rng.dirichlet(np.ones(n))
        p[rng.random(n) < 0.3] = 0.0
        p = p / p.sum() if p.sum() > 0 else np.eye(n)[0]
        tau = rng.uniform(0.01, 0.99)
        assert expectile(x, p, tau) == pytest.approx(_bisection_expectile(x, p, tau), abs=1e-9)


def test_expectile_limits():
    x, p = np.array([0.0, 1.0, 10.0]), np.array([0.5, 0.3, 0.2])
    assert expectile(x, p, 0.5) == pytest.approx((x * p).sum())
    assert expectile(x, p, 1 - 1e-9) == pytest.approx(10.0, abs=1e-6)
    assert expectile(x, p, 1e-9) == pytest.approx(0.0, abs=1e-6)


def test_feasibility_operator_is_a_gamma_contraction():
    mdp = random_mdp(seed=3)
    rng = np.random.default_rng(0)
    ratios = []
    for _ in range(200):
        q1, q2 = rng.uniform(0, 10, mdp.C.shape), rng.uniform(0, 10, mdp.C.shape)
        for op in (lambda q: feasibility_backup(q, mdp.P, mdp.C, GAMMA),
                   lambda q: expectile_feasibility_backup(q, mdp.P, mdp.C, GAMMA, 0.8)):
            ratios.append(np.abs(op(q1) - op(q2)).max() / np.abs(q1 - q2).max())
    assert max(ratios) <= GAMMA + 1e-12
    assert max(ratios) > 0.3  # the bound is not met trivially


def test_half_expectile_is_the_expected_backup():
    mdp = random_mdp(seed=4)
    q = np.random.default_rng(0).uniform(0, 5, mdp.C.shape)
    expected = mdp.C + GAMMA * mdp.P @ q.min(1)
    assert expectile_feasibility_backup(q, mdp.P, mdp.C, GAMMA, 0.5) == pytest.approx(expected)


def test_expectile_fixed_point_rises_to_the_worst_case_fixed_point():
    mdp = random_mdp()
    exact = solve_feasibility(mdp.P, mdp.C, GAMMA).q_f
    alphas = [0.5, 0.7, 0.9, 0.99, 0.999]
    qs = [solve_feasibility(mdp.P, mdp.C, GAMMA, a).q_f for a in alphas]
    for lower, upper in zip(qs, qs[1:]):
        assert (upper >= lower - 1e-9).all()
    assert (qs[-1] <= exact + 1e-9).all()
    assert np.abs(qs[-1] - exact).max() < 0.02 * exact.max()
    assert np.abs(qs[0] - exact).max() > 0.1 * exact.max()  # alpha matters on this MDP
    vectorized = solve_feasibility(mdp.P, mdp.C, GAMMA, np.array(alphas)).q_f
    assert vectorized == pytest.approx(np.stack(qs), abs=1e-8)


def test_fixed_point_satisfies_its_operator():
    mdp = random_mdp()
    sol = solve_feasibility(mdp.P, mdp.C, GAMMA)
    assert feasibility_backup(sol.q_f, mdp.P, mdp.C, GAMMA) == pytest.approx(sol.q_f, abs=1e-9)
    assert sol.v_f == pytest.approx(sol.q_f.min(1))


@pytest.mark.parametrize("p", [0.1, 0.3, 0.7])
@pytest.mark.parametrize("gamma", [0.9, 0.99])
def test_two_state_closed_form(p, gamma):
    P, C = two_state_mdp(p)
    closed = two_state_closed_form(p, gamma)
    q = solve_feasibility(P, C, gamma).q_f
    assert q[0, 0] == pytest.approx(gamma / (1 - gamma), rel=1e-8)
    assert q[1, 0] == pytest.approx(1 / (1 - gamma), rel=1e-8)
    half = solve_feasibility(P, C, gamma, 0.5).q_f
    assert half[0, 0] / q[0, 0] == pytest.approx(p, rel=1e-6)
    assert half[1, 0] == pytest.approx(closed["q_half_T"], rel=1e-6)


def test_implicit_value_tends_to_min_as_its_level_falls():
    mdp = random_mdp()
    exact = solve_feasibility(mdp.P, mdp.C, GAMMA, 0.9).q_f
    gaps = [np.abs(solve_feasibility(mdp.P, mdp.C, GAMMA, 0.9,
                                     value=implicit_value(mdp.behavior(), level)).q_f - exact).max()
            for level in (0.3, 0.1, 0.01)]
    assert gaps[0] > gaps[1] > gaps[2]


def test_figure5_curve_and_png(tmp_path):
    alphas = np.array([0.5, 0.9, 0.999])
    curve = expectile_ratio_curve(0.3, 0.99, alphas)
    assert curve[0] == pytest.approx(0.3, rel=1e-6)
    assert (np.diff(curve) > 0).all() and curve[-1] == pytest.approx(1.0, abs=0.01)
    path = plot_figure5(tmp_path / "fig5.png", 0.99, [0.3], alphas)
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_bad_mdp_is_rejected():
    P, C = two_state_mdp(0.3)
    with pytest.raises(ValueError, match="probability"):
        solve_feasibility(P * 2, C, 0.9)
