"""Figures made from the exact solver."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from aegis.atomic import atomic_write
from aegis.oracle.tabular import solve_feasibility, two_state_mdp


def expectile_ratio_curve(p: float, gamma: float, alphas: np.ndarray) -> np.ndarray:
    """Q_f^alpha(H) / Q_f(H) on appendix C's two-state MDP, for each alpha."""
    P, C = two_state_mdp(p)
    exact = solve_feasibility(P, C, gamma).q_f[0, 0]
    return solve_feasibility(P, C, gamma, np.asarray(alphas)).q_f[:, 0, 0] / exact


def plot_figure5(path: str | Path, gamma: float = 0.99, ps: Sequence[float] = (0.1, 0.3, 0.5, 0.7),
                 alphas: np.ndarray | None = None) -> Path:
    """The paper's Figure 5: Q_f^alpha / Q_f against alpha, one curve per p, as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    alphas = np.linspace(0.5, 0.995, 60) if alphas is None else alphas
    fig, ax = plt.subplots(figsize=(5, 3.6))
    for p in ps:
        ax.plot(alphas, expectile_ratio_curve(p, gamma, alphas), label=f"p = {p:g}")
    ax.axhline(1.0, color="gray", lw=0.8, ls="--")
    ax.set_xlabel(r"expectile level $\alpha$")
    ax.set_ylabel(r"$Q_f^\alpha(H) / Q_f(H)$")
    ax.set_title(rf"two-state MDP, $\gamma$ = {gamma:g}")
    ax.set_ylim(0, 1.05)
    ax.legend()
    fig.tight_layout()
    out = atomic_write(path, lambda tmp: fig.savefig(tmp, format="png", dpi=120))
    plt.close(fig)
    return out
