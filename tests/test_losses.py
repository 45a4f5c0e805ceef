"""Each loss and weight against values computed by hand."""

import math

import pytest
import torch

from aegis.learner import losses
from aegis.learner.budget import budget_transition

T = torch.tensor


def test_expectile_loss_at_half_is_half_the_squared_error():
    u = T([-2.0, 1.0, 3.0])
    assert losses.expectile_loss(u, 0.5).item() == pytest.approx(0.5 * (4 + 1 + 9) / 3)


def test_expectile_loss_weights_each_side():
    u = T([-2.0, 1.0])
    # tau = 0.9: negative error weighted 0.1, positive 0.9.
    assert losses.expectile_loss(u, 0.9).item() == pytest.approx((0.1 * 4 + 0.9 * 1) / 2)


def test_feasibility_q_loss_leans_worst_case():
    q = T([1.0, 1.0])
    target = T([3.0, 0.0])  # u = +2 (under-estimate) and -1
    expected = (0.9 * 4 + 0.1 * 1) / 2
    assert losses.feasibility_q_loss(q, target, 0.9).item() == pytest.approx(expected)


def test_feasibility_value_loss_leans_safe_side():
    # u = Q_f - V_f: V_f above Q_f (u < 0) is weighted by tau_f = 0.9, below by 0.1.
    q, v = T([1.0, 3.0]), T([2.0, 2.0])
    expected = (0.9 * 1 + 0.1 * 1) / 2
    assert losses.feasibility_value_loss(q, v, 0.9).item() == pytest.approx(expected)
    q, v = T([1.0]), T([2.0])
    assert losses.feasibility_value_loss(q, v, 0.9).item() == pytest.approx(0.9)
    assert losses.feasibility_value_loss(v, q, 0.9).item() == pytest.approx(0.1)


def test_feasibility_q_target_stops_at_terminals_and_clips():
    target = losses.feasibility_q_target(T([1.0, 1.0, 0.0]), T([5.0, 5.0, 500.0]), 0.9,
                                         T([0.0, 1.0, 0.0]), bound=10.0)
    assert target.tolist() == pytest.approx([1.0 + 4.5, 1.0, 10.0])


def test_augmented_reward_penalizes_only_beyond_the_feasible_set():
    r = losses.augmented_reward(T([1.0, 1.0, 1.0]), v_f=T([2.0, 2.0, 3.0]),
                                delta=T([3.0, 2.0, 2.5]), penalty=8.0)
    assert r.tolist() == [1.0, 1.0, -7.0]  # V_f <= delta keeps R (eq. 10, equality included)


def test_saute_reward_penalizes_negative_budgets():
    r = losses.saute_reward(T([1.0, 1.0, 1.0]), delta=T([0.5, 0.0, -0.1]), penalty=100.0)
    assert r.tolist() == [1.0, 1.0, -99.0]


def test_reward_q_target_bounds():
    t = losses.reward_q_target(T([1.0, -1.0]), T([1e6, -1e6]), 0.99, T([0.0, 0.0]), -5.0, 5.0)
    assert t.tolist() == [5.0, -5.0]
    t = losses.reward_q_target(T([1.0]), T([2.0]), 0.5, T([1.0]), -5.0, 5.0)
    assert t.item() == 1.0


def test_reward_q_loss_is_mean_squared_error():
    assert losses.reward_q_loss(T([1.0, 2.0]), T([2.0, 4.0])).item() == pytest.approx(2.5)


def test_feasible_action_uses_max_of_budget_and_value():
    q_f = T([1.0, 3.0, 3.0])
    v_f = T([0.0, 3.0, 2.0])
    delta = T([1.0, 0.5, 2.5])
    assert losses.feasible_action(q_f, v_f, delta).tolist() == [True, True, False]


def test_reward_value_weight_zeroes_infeasible_actions_except_low_side():
    u = T([1.0, -1.0, 1.0, -1.0])
    feasible = T([True, True, False, False])
    w = losses.reward_value_weight(u, 0.9, feasible)
    assert w.tolist() == pytest.approx([0.9, 0.1, 0.0, 0.1])


def test_reward_value_loss_value():
    q, v = T([3.0, 0.0]), T([1.0, 1.0])
    feasible = T([False, True])
    # u = [2, -1]: infeasible with u > 0 -> 0; feasible with u < 0 -> 0.1 * 1
    assert losses.reward_value_loss(q, v, 0.9, feasible).item() == pytest.approx(0.05)


def test_denoising_weight_exp_clip_and_mask():
    adv = T([0.0, math.log(2.0) / 3.0, 100.0, 1.0])
    feasible = T([True, True, True, False])
    w = losses.denoising_weight(adv, feasible, beta=3.0, max_weight=100.0)
    assert w.tolist() == pytest.approx([1.0, 2.0, 100.0, 0.0])
    assert torch.isfinite(losses.denoising_weight(T([1e9]), T([True]), 3.0)).all()


def test_weighted_denoising_loss_is_weighted_mean():
    eps = torch.zeros(2, 2)
    pred = T([[1.0, 1.0], [2.0, 0.0]])  # per-sample squared errors 1 and 2
    assert losses.weighted_denoising_loss(eps, pred, T([1.0, 3.0])).item() == pytest.approx(7 / 4)
    assert losses.weighted_denoising_loss(eps, pred, T([0.0, 0.0])).item() == 0.0


def test_effective_sample_fraction():
    assert losses.effective_sample_fraction(torch.ones(8)).item() == pytest.approx(1.0)
    assert losses.effective_sample_fraction(T([1.0, 0.0, 0.0, 0.0])).item() == pytest.approx(0.25)


def test_budget_transition_torch_and_cap():
    nxt = budget_transition(T([2.0, 2.0, 100.0]), T([0.0, 1.0, 1.0]), 0.99, 100.0)
    assert nxt.tolist() == pytest.approx([2 / 0.99, 1 / 0.99, 100.0])


def test_reward_value_weight_drop_zeroes_every_infeasible_action():
    u = T([1.0, -1.0, 1.0, -1.0])
    feasible = T([True, True, False, False])
    w = losses.reward_value_weight(u, 0.9, feasible, "drop")
    assert w.tolist() == pytest.approx([0.9, 0.1, 0.0, 0.0])
    q, v = T([3.0, -5.0]), T([1.0, 1.0])
    # the infeasible low one (u = -6) no longer pulls: only the feasible u = 2 counts, 0.9 * 4 / 2
    assert losses.reward_value_loss(q, v, 0.9, T([True, False]), "drop").item() == pytest.approx(1.8)
