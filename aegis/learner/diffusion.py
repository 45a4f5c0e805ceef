"""The diffusion process of the policy: the 'vp' beta schedule and DDPM sampling (IDQL/FISOR).

Diffusion steps are k = 1..T as in the paper; arrays below are indexed k - 1.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

VP_BETA_MIN = 0.1
VP_BETA_MAX = 10.0
ACTION_CLIP = 1.0  # actions live in [-1, 1]; samples are clipped at every step (FISOR)


@dataclass(frozen=True)
class DiffusionSchedule:
    betas: torch.Tensor
    alphas: torch.Tensor
    alpha_bars: torch.Tensor
    """bar-alpha_k = prod_{j <= k} alpha_j, the cumulative product in eq. 23."""

    @property
    def steps(self) -> int:
        return len(self.betas)


def vp_beta_schedule(steps: int, beta_min: float = VP_BETA_MIN,
                     beta_max: float = VP_BETA_MAX) -> DiffusionSchedule:
    """The variance-preserving schedule discretized at T steps:
    alpha_k = exp(-beta_min / T - (beta_max - beta_min) (2k - 1) / (2 T^2))."""
    k = torch.arange(1, steps + 1, dtype=torch.float64)
    alphas = torch.exp(-beta_min / steps - 0.5 * (beta_max - beta_min) * (2 * k - 1) / steps**2)
    alphas = alphas.float()
    return DiffusionSchedule(betas=1.0 - alphas, alphas=alphas, alpha_bars=torch.cumprod(alphas, 0))


def noise_actions(actions: torch.Tensor, k: torch.Tensor, eps: torch.Tensor,
                  schedule: DiffusionSchedule) -> torch.Tensor:
    """a_k = sqrt(bar-alpha_k) a + sqrt(1 - bar-alpha_k) eps, the noise model's input  # eq. 23"""
    abar = schedule.alpha_bars.to(actions.device)[k - 1].unsqueeze(-1)
    return abar.sqrt() * actions + (1.0 - abar).sqrt() * eps


@torch.no_grad()
def ddpm_sample(noise_model, obs: torch.Tensor, budget_code: torch.Tensor, act_dim: int,
                schedule: DiffusionSchedule, generator: torch.Generator | None = None) -> torch.Tensor:
    """Draw one action per row of `obs` by running the reverse process from k = T to 1."""
    rows = obs.shape[0]
    x = torch.randn(rows, act_dim, generator=generator, device=obs.device, dtype=obs.dtype)
    alphas, alpha_bars, betas = (t.to(obs.device) for t in
                                 (schedule.alphas, schedule.alpha_bars, schedule.betas))
    for k in range(schedule.steps, 0, -1):
        steps = torch.full((rows,), float(k), device=obs.device)
        eps = noise_model(x, obs, budget_code, steps).to(x.dtype)
        x = (x - betas[k - 1] / (1.0 - alpha_bars[k - 1]).sqrt() * eps) / alphas[k - 1].sqrt()
        if k > 1:
            z = torch.randn(x.shape, generator=generator, device=obs.device, dtype=x.dtype)
            x = x + betas[k - 1].sqrt() * z
        x = x.clamp(-ACTION_CLIP, ACTION_CLIP)
    return x
