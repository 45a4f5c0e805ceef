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
    """The chosen candidate is not the first feasible one (the policy's own sample), so Q_r
    changed the action, (E,). False at a fallback and under pick = 'first_feasible'."""


def resample_by_weight(q_r: torch.Tensor, feasible: torch.Tensor, beta: float,
                       generator: torch.Generator | None = None) -> torch.Tensor:
    """One candidate per row, drawn with probability w_i / sum_j w_j, w = 1{feasible} exp(beta Q_r)
    (eq. 24's weight; V_r(s, delta) is the same for every candidate of a row, so it cancels).
    Candidates drawn from the policy and resampled so are draws from the policy that eq. 23
    trains toward (self-normalized importance sampling). A row with no feasible candidate
    draws uniformly, and the caller's fallback replaces it. q_r, feasible: (E, N) -> indices (E,)."""
    logits = (beta * q_r.float()).masked_fill(~feasible, -torch.inf)
    probs = torch.softmax(logits, -1).nan_to_num(1.0)  # a row of -inf softmaxes to NaN
    return torch.multinomial(probs.cpu(), 1, generator=generator).squeeze(-1).to(q_r.device)


def selection_details(q_r: torch.Tensor, q_f: torch.Tensor, delta: torch.Tensor,
                      pick: str = "q_r", beta: float | None = None,
                      generator: torch.Generator | None = None) -> Selection:
    """`select_feasible_highest_reward` with its diagnostics; pick = 'first_feasible' takes the
    first candidate that passes the filter instead, 'weighted' one drawn by eq. 24's weight at
    inverse temperature beta (AegisConfig.candidate_pick). q_r, q_f: (E, N); delta: (E,)."""
    feasible = q_f <= delta.unsqueeze(-1)
    any_feasible = feasible.any(-1)
    first_feasible = feasible.to(torch.int8).argmax(-1)  # argmax returns the first maximum
    if pick == "weighted":
        if beta is None:
            raise ValueError("pick = 'weighted' needs beta")
        chosen = resample_by_weight(q_r, feasible, beta, generator)
    elif pick == "first_feasible":
        chosen = first_feasible
    else:
        chosen = torch.where(feasible, q_r, torch.full_like(q_r, -torch.inf)).argmax(-1)
    index = torch.where(any_feasible, chosen, q_f.argmin(-1))
    return Selection(index=index, fallback=~any_feasible, min_q_f=q_f.min(-1).values,
                     disagree=any_feasible & (chosen != first_feasible))
