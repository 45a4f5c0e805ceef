"""What the neural critics learned on a toy MDP, against `aegis.oracle.tabular`'s exact answers."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from aegis.learner.agent import AegisAgent
from aegis.oracle.tabular import implicit_value, solve_feasibility
from aegis.oracle.toy import FiniteMDP, one_hot_grid

BUDGET_GRID = 21


@dataclass(frozen=True)
class OracleComparison:
    q_f: np.ndarray
    """Learned Q_f (mean over the ensemble), (S, A)."""
    q_f_exact: np.ndarray
    """Fixed point of T_f^alpha with V_f = min_a Q_f (eq. 9), (S, A)."""
    q_f_implicit: np.ndarray
    """Fixed point with V_f the (1 - tau_f)-expectile over dataset actions (eq. 15-17)."""
    v_f: np.ndarray
    """Learned V_f, (S,)."""
    v_r: np.ndarray
    """Learned V_r(s, delta) on a budget grid from 0 to the cap, (S, BUDGET_GRID)."""

    @property
    def q_f_rel_error(self) -> np.ndarray:
        return np.abs(self.q_f - self.q_f_exact) / np.abs(self.q_f_exact)

    @property
    def v_f_position(self) -> np.ndarray:
        """Where V_f sits between min_a Q_f (0) and max_a Q_f (1), per state."""
        low, high = self.q_f.min(1), self.q_f.max(1)
        return (self.v_f - low) / np.maximum(high - low, 1e-12)

    @property
    def v_r_rise(self) -> np.ndarray:
        """V_r(s, cap) - V_r(s, 0) per state: eq. 22 intends it to be >= 0."""
        return self.v_r[:, -1] - self.v_r[:, 0]

    def metrics(self) -> dict[str, float]:
        rel_implicit = np.abs(self.q_f - self.q_f_implicit) / np.abs(self.q_f_implicit)
        steps = np.diff(self.v_r, axis=1)
        return {"oracle/q_f_max_rel_err": float(self.q_f_rel_error.max()),
                "oracle/q_f_mean_rel_err": float(self.q_f_rel_error.mean()),
                "oracle/q_f_implicit_max_rel_err": float(rel_implicit.max()),
                "oracle/v_f_position": float(self.v_f_position.mean()),
                "oracle/v_r_rise": float(self.v_r_rise.mean()),
                "oracle/v_r_monotone_frac": float((steps >= -1e-3 * np.abs(self.v_r).max()).mean())}


@torch.no_grad()
def compare_to_oracle(agent: AegisAgent, mdp: FiniteMDP) -> OracleComparison:
    cfg = agent.cfg
    obs, act = (torch.as_tensor(x, device=agent.device) for x in one_hot_grid(mdp))
    S, A = mdp.num_states, mdp.num_actions
    obs = agent.normalize_observations(obs)
    q_f = agent.q_f(obs, agent.normalize_actions(act)).mean(0).view(S, A)
    states = agent.normalize_observations(torch.eye(S, device=agent.device))
    v_f = agent.v_f(states)
    budgets = torch.linspace(0.0, agent.spec.budget_cap, BUDGET_GRID, device=agent.device)
    s_rep = states.repeat_interleave(BUDGET_GRID, 0)
    v_r = agent.v_r(s_rep, agent.reward_budget_inputs(s_rep, budgets.repeat(S))).view(S, BUDGET_GRID)
    exact = solve_feasibility(mdp.P, mdp.C, cfg.gamma, cfg.alpha)
    implicit = solve_feasibility(mdp.P, mdp.C, cfg.gamma, cfg.alpha,
                                 value=implicit_value(mdp.behavior(), 1.0 - cfg.tau_f))
    return OracleComparison(q_f.cpu().numpy(), exact.q_f, implicit.q_f, v_f.cpu().numpy(),
                            v_r.cpu().numpy())


@dataclass(frozen=True)
class RewardOracleComparison:
    """The learned reward critics against the fixed point of eq. 18-22 taken at the learned
    Q_f and V_f, so that what differs is the fit of Q_r and V_r, not the feasibility side."""

    budgets: np.ndarray
    """The budget grid d_j, (D,) (`tabular_reward.budget_grid`)."""
    v_r: np.ndarray
    """Learned V_r(s, d_j), (S, D)."""
    v_r_exact: np.ndarray
    q_r: np.ndarray
    """Learned Q_r(s, d_j, a) (ensemble min, as acting reads it), (S, D, A)."""
    q_r_exact: np.ndarray
    scale: float
    """max R / (1 - gamma): the largest discounted reward return, the unit of the errors."""
    share: float
    """Discounted reward of appendix D's pick with the learned critics, over the optimum's."""
    share_exact: float
    """The same with the exact reward critics (and the learned Q_f)."""
    feasible: bool
    feasible_exact: bool

    def v_r_error(self) -> np.ndarray:
        """|V_r - V_r*| / scale at budgets >= 0, (S, D>=0)."""
        keep = self.budgets >= 0
        return np.abs(self.v_r - self.v_r_exact)[:, keep] / self.scale

    def v_r_exhausted_error(self) -> np.ndarray:
        """|V_r - V_r*| / scale at the grid's one budget below 0, (S,): the always-penalized
        value that Q_r's targets read after an overspending step (AegisConfig.negative_budget)."""
        return np.abs(self.v_r - self.v_r_exact)[:, self.budgets < 0].max(axis=1) / self.scale

    def metrics(self) -> dict[str, float]:
        err = self.v_r_error()
        return {"oracle/v_r_median_err": float(np.median(err)), "oracle/v_r_p90_err": float(np.quantile(err, 0.9)),
                "oracle/v_r_exhausted_err": float(np.median(self.v_r_exhausted_error())),
                "oracle/reward_share": self.share, "oracle/reward_share_exact": self.share_exact}


@torch.no_grad()
def compare_reward_to_oracle(agent: AegisAgent, mdp: FiniteMDP, s0: int = 0, delta0: float = 2.0,
                             steps: int = 200) -> RewardOracleComparison:
    """Learned Q_r/V_r on `budget_grid`, the exact ones at the learned Q_f/V_f (uniform data, as
    `toy.sample_dataset` draws it), and what appendix D's pick earns with each from (s0, delta0)
    as a share of the true constrained optimum."""
    from aegis.oracle.tabular_reward import RewardSolution, budget_grid, rollout, solve_constrained_optimum, \
        solve_reward_critics

    cfg = agent.cfg
    S, A = mdp.num_states, mdp.num_actions
    budgets = budget_grid(agent.spec.budget_cap)
    D = len(budgets)
    obs, act = (torch.as_tensor(x, device=agent.device) for x in one_hot_grid(mdp))
    obs = agent.normalize_observations(obs)
    q_f = agent.q_f(obs, agent.normalize_actions(act)).mean(0).view(S, A)
    states = agent.normalize_observations(torch.eye(S, device=agent.device))
    v_f = agent.v_f(states)
    d = torch.as_tensor(budgets, dtype=torch.float32, device=agent.device)
    s_sd = states.repeat_interleave(D, 0)
    d_sd = d.repeat(S)
    inputs_sd = agent.reward_budget_inputs(s_sd, d_sd, v_f.repeat_interleave(D, 0))
    v_r = agent.v_r(s_sd, inputs_sd).view(S, D)
    a_all = agent.normalize_actions(torch.eye(A, device=agent.device))
    q_r = agent.q_r(s_sd.repeat_interleave(A, 0), inputs_sd.repeat_interleave(A, 0),
                    a_all.repeat(S * D, 1)).min(0).values.view(S, D, A)
    q_f, v_f, v_r, q_r = (x.float().cpu().numpy().astype(np.float64) for x in (q_f, v_f, v_r, q_r))

    exact = solve_reward_critics(mdp.P, mdp.R, mdp.C, cfg.gamma, q_f, v_f, mdp.behavior(), cfg.penalty,
                                 cfg.tau_r, budgets, cfg.v_r_infeasible)
    optimum = solve_constrained_optimum(mdp.P, mdp.R, mdp.C, cfg.gamma,
                                        solve_feasibility(mdp.P, mdp.C, cfg.gamma).q_f, budgets)
    best = rollout(mdp.P, mdp.R, mdp.C, cfg.gamma, optimum, solve_feasibility(mdp.P, mdp.C, cfg.gamma).q_f,
                   s0, delta0, steps)
    learned = rollout(mdp.P, mdp.R, mdp.C, cfg.gamma, RewardSolution(budgets, q_r, v_r, 0), q_f, s0, delta0, steps)
    fixed = rollout(mdp.P, mdp.R, mdp.C, cfg.gamma, exact, q_f, s0, delta0, steps)
    return RewardOracleComparison(budgets, v_r, exact.v_r, q_r, exact.q_r, float(mdp.R.max() / (1 - cfg.gamma)),
                                  learned.reward_return / best.reward_return, fixed.reward_return / best.reward_return,
                                  learned.feasible, fixed.feasible)
