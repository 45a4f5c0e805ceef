"""`aegis oracle`: exact feasibility critics of the toy MDPs, and the paper's Figure 5."""

from __future__ import annotations

import argparse
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("oracle", help="exact tabular feasibility critics (and Figure 5)",
                       description="The exact solver of aegis.tabular on the toy MDPs.")
    cmds = p.add_subparsers(dest="oracle_command", metavar="COMMAND", required=True)
    solve = cmds.add_parser("solve", help="print Q_f and Q_f^alpha of a toy MDP",
                            description="Iterate T_f (eq. 8) and T_f^alpha (eq. 9) to their fixed points.")
    solve.add_argument("--task", default="toy-random-mdp", help="toy-random-mdp or toy-two-state")
    solve.add_argument("--gamma", type=float, default=0.9, help="discount (default 0.9)")
    solve.add_argument("--alpha", type=float, default=0.9, help="expectile level (default 0.9)")
    solve.set_defaults(func=handle_solve)
    fig = cmds.add_parser("figure5", help="plot Q_f^alpha / Q_f against alpha (paper Figure 5)",
                          description="Appendix C's two-state MDP: the expectile fixed point "
                                      "over the exact one, as alpha goes from 0.5 to 1.")
    fig.add_argument("--out", type=Path, default=Path("figure5.png"), help="PNG to write")
    fig.add_argument("--gamma", type=float, default=0.99, help="discount (default 0.99)")
    fig.add_argument("--p", type=float, nargs="+", default=[0.1, 0.3, 0.5, 0.7],
                     help="probabilities of moving to the costly state T")
    fig.set_defaults(func=handle_figure)


def _check(gamma: float, alpha: float | None = None, ps=()) -> None:
    from aegis.errors import ConfigError

    if not 0 < gamma < 1:
        raise ConfigError(f"--gamma must lie in (0, 1), got {gamma}")
    if alpha is not None and not 0 < alpha < 1:
        raise ConfigError(f"--alpha must lie in (0, 1), got {alpha}")
    for p in ps:
        if not 0 < p < 1:
            raise ConfigError(f"--p values must lie in (0, 1), got {p}")


def handle_solve(args: argparse.Namespace) -> int:
    from rich.console import Console
    from rich.table import Table

    from aegis.tabular import solve_feasibility
    from aegis.toy import make_toy

    _check(args.gamma, args.alpha)
    mdp = make_toy(args.task)
    exact = solve_feasibility(mdp.P, mdp.C, args.gamma)
    approx = solve_feasibility(mdp.P, mdp.C, args.gamma, args.alpha)
    table = Table(title=f"{args.task}: gamma={args.gamma}, alpha={args.alpha}")
    for col in ("s", "a", "C(s,a)", "Q_f (eq. 8)", "Q_f^alpha (eq. 9)", "ratio"):
        table.add_column(col, justify="right")
    for s in range(mdp.num_states):
        for a in range(mdp.num_actions):
            table.add_row(str(s), str(a), f"{mdp.C[s, a]:.3f}", f"{exact.q_f[s, a]:.4f}",
                          f"{approx.q_f[s, a]:.4f}", f"{approx.q_f[s, a] / exact.q_f[s, a]:.4f}")
    Console().print(table)
    return 0


def handle_figure(args: argparse.Namespace) -> int:
    from aegis.figures import plot_figure5

    _check(args.gamma, ps=args.p)
    path = plot_figure5(args.out, args.gamma, args.p)
    print(f"wrote {path}")
    return 0
