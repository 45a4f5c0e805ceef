"""What the neural critics learned on a toy MDP, against `aegis.tabular`'s exact answers."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from aegis.agent import AegisAgent
from aegis.tabular import implicit_value, solve_feasibility
from aegis.toy import FiniteMDP, one_hot_grid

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
