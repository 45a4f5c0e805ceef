"""AEGIS's losses and weights, one pure function per equation of the paper (§4.2-4.4).

All functions take and return torch tensors of matching shapes (a leading batch axis, and an
optional ensemble axis in front). Nothing here holds state.
"""

from __future__ import annotations

import math

import torch

# Clip on the exp-advantage weight of eq. 24 (the same bound CORL's IQL uses); the config's
# `max_weight` overrides it.
EXP_ADV_MAX = 100.0


def augmented_reward(reward: torch.Tensor, v_f: torch.Tensor, delta: torch.Tensor,
                     penalty: float) -> torch.Tensor:
    """R~(s, delta, a) = R(s, a) - n * 1{V_f(s) > delta}  # eq. 10"""
    return reward - penalty * (v_f > delta).to(reward.dtype)


def saute_reward(reward: torch.Tensor, delta: torch.Tensor, penalty: float) -> torch.Tensor:
    """IDQL-Sauté's reward: R(s, a) - n * 1{delta < 0}, a penalty once the remaining budget
    is negative (Sootla et al., 2022), with no feasibility critic."""
    return reward - penalty * (delta < 0).to(reward.dtype)


def expectile_weight(u: torch.Tensor, tau: float) -> torch.Tensor:
    """w = |tau - 1{u < 0}|: tau > 0.5 weights positive errors more, leaning to the upper
    tail of the target distribution  # eq. 14, 17"""
    return torch.abs(tau - (u < 0).to(u.dtype))


def expectile_loss(u: torch.Tensor, tau: float) -> torch.Tensor:
    """E[|tau - 1{u < 0}| u^2]; at tau = 0.5 it is half the mean squared error  # eq. 12, 15"""
    return (expectile_weight(u, tau) * u.square()).mean()


def feasibility_q_target(cost: torch.Tensor, v_f_next: torch.Tensor, gamma: float,
                         terminal: torch.Tensor, bound: float) -> torch.Tensor:
    """C(s, a) + gamma * V_f(s'), with no future cost after a terminal state  # eq. 13

    Clipped to [0, bound], the range of Q_f (bound = 1/(1-gamma) for costs in [0, 1]).
    """
    return (cost + gamma * (1.0 - terminal) * v_f_next).clamp(0.0, bound)


def feasibility_q_loss(q_f: torch.Tensor, target: torch.Tensor, alpha: float) -> torch.Tensor:
    """L_Qf = E[|alpha - 1{u < 0}| u^2], u = target - Q_f(s, a); alpha > 0.5 approximates
    the essential supremum of the worst-case backup  # eq. 12-14"""
    return expectile_loss(target - q_f, alpha)


def feasibility_value_loss(q_f: torch.Tensor, v_f: torch.Tensor, tau_f: float) -> torch.Tensor:
    """L_Vf with u = Q_f(s, a) - V_f(s), leaning to the SAFE (low) side  # eq. 15-17

    The expectile level is 1 - tau_f, so tau_f = 0.9 weights over-estimates of V_f by 0.9 and
    makes V_f track min_a Q_f over dataset actions, as V_f = min_a Q_f in eq. 8-9 intends
    (see AegisConfig's docstring for why the literal reading of Table 2 fails).
    """
    return expectile_loss(q_f - v_f, 1.0 - tau_f)


def reward_q_target(reward_aug: torch.Tensor, v_r_next: torch.Tensor, gamma: float,
                    terminal: torch.Tensor, low: float, high: float) -> torch.Tensor:
    """R~_n(s, delta, a) + gamma * V_r(s', delta')  # eq. 19

    Clipped to [low, high] = [(r_min - n) / (1-gamma), r_max / (1-gamma)], the range any
    discounted sum of augmented rewards can take; it keeps the penalty from running away.
    """
    return (reward_aug + gamma * (1.0 - terminal) * v_r_next).clamp(low, high)


def reward_q_loss(q_r: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """L_Qr = E[u^2], u = target - Q_r(s, delta, a)  # eq. 18-19"""
    return (target - q_r).square().mean()


def feasible_action(q_f: torch.Tensor, v_f: torch.Tensor, delta: torch.Tensor) -> torch.Tensor:
    """1{Q_f(s, a) <= max(delta, V_f(s))}: the action keeps (s, delta) feasible, or is as good
    as the best action where nothing is feasible  # eq. 22, 24 (condition)"""
    return q_f <= torch.maximum(delta, v_f)


def reward_value_weight(u: torch.Tensor, tau_r: float, feasible: torch.Tensor,
                        infeasible: str = "retain") -> torch.Tensor:
    """Expectile weight for feasible actions; for infeasible ones (1-tau_r) 1{u < 0}, which keeps
    only their low-reward side so V_r stays monotone in delta  # eq. 22
    (infeasible = "drop": 0 for infeasible ones, AegisConfig.v_r_infeasible)"""
    below = (u < 0).to(u.dtype)
    low_side = (1.0 - tau_r) * below if infeasible == "retain" else torch.zeros_like(u)
    return torch.where(feasible, torch.abs(tau_r - below), low_side)


def reward_value_loss(q_r: torch.Tensor, v_r: torch.Tensor, tau_r: float,
                      feasible: torch.Tensor, infeasible: str = "retain") -> torch.Tensor:
    """L_Vr = E[w_Vr u^2], u = Q_r(s, delta, a) - V_r(s, delta)  # eq. 20-22"""
    u = q_r - v_r
    return (reward_value_weight(u, tau_r, feasible, infeasible) * u.square()).mean()


def denoising_weight(advantage: torch.Tensor, feasible: torch.Tensor, beta: float,
                     max_weight: float = EXP_ADV_MAX) -> torch.Tensor:
    """w = exp(beta (Q_r - V_r)) for feasible actions, 0 otherwise  # eq. 24

    The exponential is clipped at `max_weight` (and computed after clipping its argument, so
    it never overflows).
    """
    w = torch.exp(torch.clamp(beta * advantage, max=math.log(max_weight)))
    return torch.where(feasible, w, torch.zeros_like(w))


def weighted_denoising_loss(eps: torch.Tensor, eps_pred: torch.Tensor,
                            weight: torch.Tensor) -> torch.Tensor:
    """L_mu = sum_i w_i ||eps_i - mu(a_k, s~, k)||^2 / sum_i w_i  # eq. 23

    The paper writes the norm; the squared norm (per action dimension, averaged) is DDPM's and
    IDQL's choice. Dividing by the batch's total weight rather than its size keeps the loss
    scale independent of how many actions are feasible; an all-zero batch gives zero loss.
    """
    per_sample = (eps - eps_pred).square().mean(dim=-1)
    return (weight * per_sample).sum() / weight.sum().clamp_min(1e-8)


def effective_sample_fraction(weight: torch.Tensor) -> torch.Tensor:
    """(sum w)^2 / (B sum w^2): the share of the batch the weighted loss effectively uses
    (1 for uniform weights, 1/B when one sample carries all the weight)."""
    total = weight.sum()
    return total.square() / (weight.numel() * weight.square().sum()).clamp_min(1e-12)
