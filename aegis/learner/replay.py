"""The offline dataset as tensors, and uniform minibatch sampling."""

from __future__ import annotations

import torch

from aegis.action_scaling import to_unit
from aegis.learner.agent import AgentSpec, Batch
from aegis.data.dataset import OfflineDataset


class TransitionTensors:
    """All transitions on one device, normalized as the agent's spec says: observations
    standardized, actions scaled to [-1, 1], rewards multiplied by `reward_scale`. Sampling
    draws from torch's global RNG, whose state checkpoints save."""

    def __init__(self, data: OfflineDataset, spec: AgentSpec, device: torch.device | str = "cpu"):
        def t(x):
            return torch.as_tensor(x, dtype=torch.float32, device=device)

        mean = t(spec.obs_mean) if spec.obs_mean else torch.zeros(data.obs_dim, device=device)
        std = t(spec.obs_std) if spec.obs_std else torch.ones(data.obs_dim, device=device)
        low, high, reward_scale = t(spec.action_low), t(spec.action_high), spec.reward_scale
        self.obs = (t(data.observations) - mean) / std
        self.act = to_unit(t(data.actions), low, high).clamp(-1.0, 1.0)
        self.reward = t(data.rewards) * reward_scale
        self.cost = t(data.costs)
        self.next_obs = (t(data.next_observations) - mean) / std
        # Only true terminals stop bootstrapping: a timeout truncates the episode, not the MDP.
        self.terminal = t(data.terminals)
        self.size = len(data)
        self.device = device

    def sample(self, rows: int) -> Batch:
        idx = torch.randint(0, self.size, (rows,), device=self.device)
        return Batch(self.obs[idx], self.act[idx], self.reward[idx], self.cost[idx],
                     self.next_obs[idx], self.terminal[idx])
