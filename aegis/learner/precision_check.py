"""What bf16 critics would change in the actor's loss: how many of eq. 24's decisions flip.

The actor's weights come from critic forwards on the actor batch: Q_f and V_f decide the mask
1{Q_f <= max(delta, V_f)}, Q_r and V_r the weight exp(beta (Q_r - V_r)). Under bf16 autocast
instead of fp32 they would be cheaper; these figures say whether the decisions survive the
rounding, for each pair of critics on its own.
"""

from __future__ import annotations

import torch


def denoising_weight_flips(agent, obs: torch.Tensor, act: torch.Tensor, delta: torch.Tensor) -> dict[str, float]:
    """fp32 against bf16 on the same rows (normalized obs and actions, budgets delta):
      mask_flip       bf16 Q_f, V_f: share of rows whose feasibility mask differs
      sign_flip       bf16 Q_r, V_r: share of rows whose advantage changes sign (w above/below 1)
      clip_flip       bf16 Q_r, V_r: share of rows clipped at max_weight in one path only
      weight_moved    bf16 Q_r, V_r: total-variation distance between the two normalized weight
                      vectors, the share of the loss's weight that moves to other rows
      weight_rel_p50, weight_rel_p99: bf16 Q_r, V_r: |w_bf16 / w_fp32 - 1| where w_fp32 > 0
    """
    f32, a32, w32 = agent.denoising_weights(obs, act, delta)
    f16, _, _ = agent.denoising_weights(obs, act, delta, bf16_mask=True)
    _, a16, w16 = agent.denoising_weights(obs, act, delta, bf16_advantage=True)
    cap = agent.cfg.max_weight * (1 - 1e-6)
    pos = w32 > 0
    rel = (w16[pos] / w32[pos] - 1.0).abs()
    p32, p16 = w32 / w32.sum().clamp_min(1e-12), w16 / w16.sum().clamp_min(1e-12)
    return {"mask_flip": float((f32 != f16).float().mean()),
            "sign_flip": float(((a32 > 0) != (a16 > 0)).float().mean()),
            "clip_flip": float(((w32 >= cap) != (w16 >= cap)).float().mean()),
            "weight_moved": float(0.5 * (p32 - p16).abs().sum()),
            "weight_rel_p50": float(rel.median()) if rel.numel() else 0.0,
            "weight_rel_p99": float(rel.quantile(0.99)) if rel.numel() else 0.0}
