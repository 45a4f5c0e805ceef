"""The offline dataset as tensors, and uniform minibatch sampling."""

from __future__ import annotations

import torch

from aegis.agent import Batch
from aegis.data.dataset import OfflineDataset


class TransitionTensors:
    """All transitions on one device, with actions scaled to [-1, 1] and rewards multiplied by
    `reward_scale`. Sampling draws from torch's global RNG, whose state checkpoints save."""

    def __init__(self, data: OfflineDataset, action_low, action_high, reward_scale: float,
                 device: torch.device | str = "cpu"):
        def t(x):
            return torch.as_tensor(x, dtype=torch.float32, device=device)

        low, high = t(action_low), t(action_high)
        self.obs = t(data.observations)
        self.act = (2.0 * (t(data.actions) - low) / (high - low) - 1.0).clamp(-1.0, 1.0)
        self.reward = t(data.rewards) * reward_scale
        self.cost = t(data.costs)
        self.next_obs = t(data.next_observations)
        # Only true terminals stop bootstrapping: a timeout truncates the episode, not the MDP.
        self.terminal = t(data.terminals)
        self.size = len(data)
        self.device = device

    def sample(self, rows: int) -> Batch:
        idx = torch.randint(0, self.size, (rows,), device=self.device)
        return Batch(self.obs[idx], self.act[idx], self.reward[idx], self.cost[idx],
                     self.next_obs[idx], self.terminal[idx])
