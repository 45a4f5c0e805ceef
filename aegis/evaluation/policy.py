"""What the evaluator needs from a policy."""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np


@runtime_checkable
class Policy(Protocol):
    def act(self, observations: np.ndarray, budgets: np.ndarray) -> np.ndarray:
        """Actions (E, act_dim) for E live episodes at once.

        observations: (E, obs_dim) float32; budgets: (E,) float32, each episode's remaining
        budget delta_t (eq. 2). The evaluator calls this once per environment step with every
        live episode, so a policy can batch all its work (e.g. every candidate of every
        episode at each denoising step) into one forward pass.
        """
        ...
