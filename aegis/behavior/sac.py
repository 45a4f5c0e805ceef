"""Soft actor-critic (Haarnoja et al., 2018) with a learned entropy temperature.

The project's own online agent: it only trains the behavior policies that generate the
offline datasets, so it is kept small (one actor, twin critics with Polyak targets, no
extras). Inputs are whatever the caller builds; train.py appends the target speed.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass

import torch
from torch import nn
from torch.nn import functional as F

LOG_STD_MIN = -5.0
LOG_STD_MAX = 2.0


@dataclass(frozen=True)
class SACConfig:
    gamma: float = 0.99
    learning_rate: float = 3e-4
    batch_size: int = 256
    target_tau: float = 0.005
    """Polyak rate of the target critics."""
    actor_hidden: tuple[int, ...] = (128, 128)
    """Small on purpose: the actor is shipped as package data."""
    critic_hidden: tuple[int, ...] = (256, 256)
    initial_alpha: float = 0.1
    target_entropy_per_dim: float = -1.0
    """The temperature is tuned so the policy's entropy stays near this times act_dim."""


def mlp(in_dim: int, hidden: tuple[int, ...], out_dim: int) -> nn.Sequential:
    layers: list[nn.Module] = []
    for width in hidden:
        layers += [nn.Linear(in_dim, width), nn.ReLU()]
        in_dim = width
    layers.append(nn.Linear(in_dim, out_dim))
    return nn.Sequential(*layers)


class Actor(nn.Module):
    """A tanh-squashed Gaussian policy on actions scaled to [-1, 1]."""

    def __init__(self, in_dim: int, act_dim: int, hidden: tuple[int, ...]):
        super().__init__()
        self.net = mlp(in_dim, hidden, 2 * act_dim)
        self.act_dim = act_dim

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mean, log_std = self.net(x).chunk(2, dim=-1)
        return mean, log_std.clamp(LOG_STD_MIN, LOG_STD_MAX)

    def mode(self, x: torch.Tensor) -> torch.Tensor:
        """The deterministic action tanh(mean)."""
        return torch.tanh(self(x)[0])

    def sample(self, x: torch.Tensor, generator: torch.Generator | None = None
               ) -> tuple[torch.Tensor, torch.Tensor]:
        """A reparameterized action and its log-density (tanh change of variables)."""
        mean, log_std = self(x)
        std = log_std.exp()
        eps = torch.randn(mean.shape, generator=generator, dtype=mean.dtype)
        u = mean + std * eps
        action = torch.tanh(u)
        gauss = -0.5 * eps.pow(2) - log_std - 0.5 * math.log(2 * math.pi)
        # log(1 - tanh(u)^2) written stably as 2 (log 2 - u - softplus(-2u)).
        squash = 2.0 * (math.log(2.0) - u - F.softplus(-2.0 * u))
        return action, (gauss - squash).sum(-1)


class TwinCritic(nn.Module):
    def __init__(self, in_dim: int, act_dim: int, hidden: tuple[int, ...]):
        super().__init__()
        self.q1 = mlp(in_dim + act_dim, hidden, 1)
        self.q2 = mlp(in_dim + act_dim, hidden, 1)

    def forward(self, x: torch.Tensor, a: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        xa = torch.cat([x, a], dim=-1)
        return self.q1(xa).squeeze(-1), self.q2(xa).squeeze(-1)


class SAC:
    """The agent: `update` takes one batch of (x, a, r, x', done) tensors."""

    def __init__(self, in_dim: int, act_dim: int, cfg: SACConfig = SACConfig()):
        self.cfg = cfg
        self.actor = Actor(in_dim, act_dim, cfg.actor_hidden)
        self.critic = TwinCritic(in_dim, act_dim, cfg.critic_hidden)
        self.target = copy.deepcopy(self.critic).requires_grad_(False)
        self.log_alpha = torch.tensor(math.log(cfg.initial_alpha), requires_grad=True)
        self.target_entropy = cfg.target_entropy_per_dim * act_dim
        self.actor_opt = _adam(self.actor.parameters(), cfg.learning_rate)
        self.critic_opt = _adam(self.critic.parameters(), cfg.learning_rate)
        self.alpha_opt = _adam([self.log_alpha], cfg.learning_rate)

    @property
    def alpha(self) -> float:
        return float(self.log_alpha.exp())

    def update(self, x, a, r, x2, done, generator: torch.Generator | None = None
               ) -> dict[str, float]:
        cfg = self.cfg
        alpha = self.log_alpha.exp().detach()
        with torch.no_grad():
            a2, logp2 = self.actor.sample(x2, generator)
            q_next = torch.min(*self.target(x2, a2)) - alpha * logp2
            y = r + cfg.gamma * (1.0 - done) * q_next
        q1, q2 = self.critic(x, a)
        critic_loss = F.mse_loss(q1, y) + F.mse_loss(q2, y)
        self.critic_opt.zero_grad(set_to_none=True)
        critic_loss.backward()
        self.critic_opt.step()

        new_a, logp = self.actor.sample(x, generator)
        self.critic.requires_grad_(False)
        q_new = torch.min(*self.critic(x, new_a))
        self.critic.requires_grad_(True)
        actor_loss = (alpha * logp - q_new).mean()
        self.actor_opt.zero_grad(set_to_none=True)
        actor_loss.backward()
        self.actor_opt.step()

        alpha_loss = -(self.log_alpha * (logp.detach() + self.target_entropy)).mean()
        self.alpha_opt.zero_grad(set_to_none=True)
        alpha_loss.backward()
        self.alpha_opt.step()

        with torch.no_grad():
            for p, tp in zip(self.critic.parameters(), self.target.parameters()):
                tp.lerp_(p, cfg.target_tau)
        return {"critic_loss": critic_loss.item(), "actor_loss": actor_loss.item(),
                "alpha": alpha.item(), "entropy": -logp.detach().mean().item()}


def _adam(params, lr: float) -> torch.optim.Adam:
    # The fused kernel saves ~8% of an update on CPU (measured); these updates are
    # dominated by per-op overhead, not arithmetic.
    return torch.optim.Adam(params, lr=lr, fused=True)
