"""Picking one action from N sampled candidates (appendix D)."""

from __future__ import annotations

from dataclasses import dataclass

import torch


def select_feasible_highest_reward(q_r: torch.Tensor, q_f: torch.Tensor,
                                   delta: torch.Tensor) -> torch.Tensor:
    """AEGIS: the highest Q_r among candidates with Q_f <= delta; if none is feasible, the
    candidate with the smallest Q_f. q_r, q_f: (E, N); delta: (E,) -> indices (E,)."""
    return selection_details(q_r, q_f, delta).index


def select_highest_reward(q_r: torch.Tensor) -> torch.Tensor:
    """IDQL-Sauté: the candidate with the highest Q_r. q_r: (E, N) -> indices (E,)."""
    return q_r.argmax(-1)


@dataclass(frozen=True)
class Selection:
    """Appendix D's choice for E rows, with what shows how it was made."""

    index: torch.Tensor
    """The chosen candidate, (E,)."""
    fallback: torch.Tensor
    """No candidate had Q_f <= delta, so the smallest Q_f was taken whatever its reward, (E,)."""
    min_q_f: torch.Tensor
    """The smallest Q_f among the candidates, (E,): delta_t below it forces the fallback."""
    disagree: torch.Tensor
    """The highest-Q_r feasible candidate is not the first feasible one (the policy's own
    sample), so Q_r's ranking changed the action, (E,). False at a fallback."""


def selection_details(q_r: torch.Tensor, q_f: torch.Tensor, delta: torch.Tensor,
                      pick: str = "q_r") -> Selection:
    """`select_feasible_highest_reward` with its diagnostics; pick = 'first_feasible' takes the
    first candidate that passes the filter instead (AegisConfig.candidate_pick).
    q_r, q_f: (E, N); delta: (E,)."""
    feasible = q_f <= delta.unsqueeze(-1)
    any_feasible = feasible.any(-1)
    best_feasible = torch.where(feasible, q_r, torch.full_like(q_r, -torch.inf)).argmax(-1)
    first_feasible = feasible.to(torch.int8).argmax(-1)  # argmax returns the first maximum
    chosen = first_feasible if pick == "first_feasible" else best_feasible
    index = torch.where(any_feasible, chosen, q_f.argmin(-1))
    return Selection(index=index, fallback=~any_feasible, min_q_f=q_f.min(-1).values,
                     disagree=any_feasible & (best_feasible != first_feasible))
