"""Picking one action from N sampled candidates (appendix D)."""

from __future__ import annotations

import torch


def select_feasible_highest_reward(q_r: torch.Tensor, q_f: torch.Tensor,
                                   delta: torch.Tensor) -> torch.Tensor:
    """AEGIS: the highest Q_r among candidates with Q_f <= delta; if none is feasible, the
    candidate with the smallest Q_f. q_r, q_f: (E, N); delta: (E,) -> indices (E,)."""
    feasible = q_f <= delta.unsqueeze(-1)
    best_feasible = torch.where(feasible, q_r, torch.full_like(q_r, -torch.inf)).argmax(-1)
    safest = q_f.argmin(-1)
    return torch.where(feasible.any(-1), best_feasible, safest)


def select_highest_reward(q_r: torch.Tensor) -> torch.Tensor:
    """IDQL-Sauté: the candidate with the highest Q_r. q_r: (E, N) -> indices (E,)."""
    return q_r.argmax(-1)
