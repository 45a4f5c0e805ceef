"""`aegis oracle`: exact feasibility and reward critics of the toy MDPs, and the paper's Figure 5."""

from __future__ import annotations

import argparse
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("oracle", help="exact tabular critics (and Figure 5)",
                       description="The exact solvers of aegis.oracle.tabular and aegis.oracle.tabular_reward on the toy MDPs.")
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
    register_reward(cmds)
    learned = cmds.add_parser(
        "learned", help="train toy critics and score them against their exact fixed point",
        description="Train the toy preset's reward critics on toy-velocity for each combination of "
                    "the overrides (KEY=VALUE sets a config field, KEY=V1,V2,... makes it an axis, as "
                    "in `aegis sweep`), then solve eq. 18-22 exactly at the learned Q_f and V_f and "
                    "print what each pair of critics earns with appendix D's pick, as a share of the "
                    "constrained optimum, and the learned V_r's error (aegis.oracle.check).")
    learned.add_argument("overrides", nargs="*", metavar="KEY=VALUE",
                         help="config fields on top of the toy preset (default: penalty 8, tau_f 0.99)")
    learned.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    learned.set_defaults(func=handle_learned)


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
    from rich.table import Table

    from aegis.cli.show import console
    from aegis.oracle.tabular import solve_feasibility
    from aegis.oracle.toy import make_toy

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
    console().print(table)
    return 0


def handle_figure(args: argparse.Namespace) -> int:
    from aegis.oracle.figures import plot_figure5

    _check(args.gamma, ps=args.p)
    path = plot_figure5(args.out, args.gamma, args.p)
    print(f"wrote {path}")
    return 0


def register_reward(cmds: argparse._SubParsersAction) -> None:
    p = cmds.add_parser(
        "reward", help="the exact AEGIS policy on toy-velocity against the constrained optimum",
        description="Solve eq. 10 and 18-22 exactly on toy-velocity (a speed 0..10, brake / hold / "
                    "accelerate, cost above speed 6) on a budget grid, act by appendix D's rule from "
                    "speed 0 at delta_0, and compare the discounted reward with the best any policy "
                    "can earn within the budget. Each cell is one exact solve (~1 minute at gamma 0.99).")
    p.add_argument("--gamma", type=float, default=0.99, help="discount (default 0.99)")
    p.add_argument("--delta0", type=float, default=2.0, help="initial budget (default 2)")
    p.add_argument("--tau-f", type=float, default=0.99, help="tau_f of V_f (default 0.99)")
    p.add_argument("--alpha", type=float, default=0.9, help="alpha of eq. 9 (default 0.9)")
    p.add_argument("--tau-r", type=float, nargs="+", default=[0.9], help="tau_r levels (default 0.9)")
    p.add_argument("--penalty", type=float, nargs="+", default=[0.0, 4.0, 8.0], help="n levels")
    p.add_argument("--v-r-infeasible", nargs="+", choices=("retain", "drop"), default=["retain"],
                   help="eq. 22's rule for infeasible actions in V_r (retain) and/or drop "
                        "(AegisConfig.v_r_infeasible); default retain")
    p.add_argument("--behavior", choices=("uniform", "keep-going"), default="uniform",
                   help="the data's actions: uniform, or 90%% hold / 5%% brake / 5%% accelerate")
    p.add_argument("--steps", type=int, default=1000, help="rollout length (default 1000)")
    p.set_defaults(func=handle_reward)


def handle_reward(args: argparse.Namespace) -> int:
    import numpy as np
    from rich.table import Table

    from aegis.cli.show import console
    from aegis.learner.budget import budget_cap
    from aegis.errors import ConfigError
    from aegis.oracle.tabular import implicit_value, solve_feasibility
    from aegis.oracle.tabular_reward import budget_grid, rollout, solve_constrained_optimum, solve_reward_critics
    from aegis.oracle.toy import velocity_mdp

    _check(args.gamma, args.alpha)
    for name in ("tau_f", "tau_r"):
        for level in np.atleast_1d(getattr(args, name)):
            if not 0 < level < 1:
                raise ConfigError(f"--{name.replace('_', '-')} must lie in (0, 1), got {level}")
    cap = budget_cap(args.gamma)
    if not 0 <= args.delta0 <= cap:
        raise ConfigError(f"--delta0 must lie in [0, {cap:g}], got {args.delta0}")
    m = velocity_mdp()
    grid = budget_grid(cap)
    behavior = np.full((m.num_states, 3), 1 / 3) if args.behavior == "uniform" \
        else np.tile([0.05, 0.9, 0.05], (m.num_states, 1))
    exact = solve_feasibility(m.P, m.C, args.gamma)
    learned = solve_feasibility(m.P, m.C, args.gamma, args.alpha, value=implicit_value(behavior, 1 - args.tau_f))
    opt = solve_constrained_optimum(m.P, m.R, m.C, args.gamma, exact.q_f, grid)
    best = rollout(m.P, m.R, m.C, args.gamma, opt, exact.q_f, 0, args.delta0, args.steps)
    table = Table(title=f"toy-velocity, delta0 = {args.delta0:g}, gamma = {args.gamma:g}, "
                        f"{args.behavior} behavior, tau_f = {args.tau_f:g}")
    for col in ("V_r rule", "tau_r", "n", "reward / optimum", "discounted cost", "feasible", "cruise speed (first 300 steps)"):
        table.add_column(col, justify="right")
    table.add_row("optimum", "", "", "1.000", f"{best.cost_return:.3f}", str(best.feasible), _cruise(best))
    for rule in args.v_r_infeasible:
        for tau_r in args.tau_r:
            for n in args.penalty:
                sol = solve_reward_critics(m.P, m.R, m.C, args.gamma, learned.q_f, learned.v_f, behavior,
                                           n, tau_r, grid, rule)
                run = rollout(m.P, m.R, m.C, args.gamma, sol, learned.q_f, 0, args.delta0, args.steps)
                table.add_row(rule, f"{tau_r:g}", f"{n:g}", f"{run.reward_return / best.reward_return:.3f}",
                              f"{run.cost_return:.3f}", str(run.feasible), _cruise(run))
    console().print(table)
    return 0


def _cruise(run) -> str:
    import numpy as np

    return str(int(np.bincount(run.states[:300]).argmax()))


def handle_learned(args: argparse.Namespace) -> int:
    import itertools
    import time

    import torch
    from rich.table import Table

    from aegis.cli.show import console
    from aegis.config import make_config
    from aegis.errors import ConfigError
    from aegis.learner.trainer import Trainer, make_spec
    from aegis.oracle.check import compare_reward_to_oracle
    from aegis.oracle.toy import is_toy
    from aegis.overrides import parse_overrides
    from aegis.run import load_task_data

    def fail(message: str):
        raise ConfigError(message)

    torch.set_num_threads(max(1, args.threads))
    given = parse_overrides(args.overrides, fail)
    base = {"task": "toy-velocity", "penalty": 8.0, "tau_f": 0.99}
    base |= {o.key: o.values[0] for o in given if not o.axis}
    axes = [o for o in given if o.axis]
    tasks = [base["task"]] + [v for o in axes if o.key == "task" for v in o.values]
    for task in tasks:
        if not is_toy(task):
            raise ConfigError(f"task '{task}' has no exact oracle: use a toy task (toy-velocity)")
    table = Table(title=f"learned reward critics against their exact fixed point ({base['task']})")
    for col in (*(o.key for o in axes), "pick / optimum", "exact pick / optimum", "feasible",
                "V_r error median", "V_r error p90", "V_r error at d < 0", "seconds"):
        table.add_column(col, justify="right")
    for combo in itertools.product(*(o.values for o in axes)):
        cfg = make_config("toy", **base, **{o.key: v for o, v in zip(axes, combo)})
        data = load_task_data(cfg)
        start = time.perf_counter()
        trainer = Trainer(cfg, data.dataset, make_spec(cfg, data.dataset, data.action_low, data.action_high))
        trainer.run()
        cmp = compare_reward_to_oracle(trainer.agent, data.mdp)
        m = cmp.metrics()
        table.add_row(*map(str, combo), f"{cmp.share:.3f}", f"{cmp.share_exact:.3f}", str(cmp.feasible),
                      f"{m['oracle/v_r_median_err']:.3f}", f"{m['oracle/v_r_p90_err']:.3f}",
                      f"{m['oracle/v_r_exhausted_err']:.3f}", f"{time.perf_counter() - start:.0f}")
    console().print(table)
    print("errors in units of max R / (1 - gamma); the pick acts from speed 0 at delta0 = 2")
    return 0
