"""`aegis eval`: evaluate a checkpoint at several initial budgets."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from aegis.cli.options import add_threads_argument, apply_threads
from aegis.config import CANDIDATE_PICKS


COMPILE_ROWS = 1000
"""Measured (benchmarks/evaluate.py): at 10 episodes x N = 256 the compiled sampler is 2.4x
eager bf16; at 10 x 32 it gains 1.4x, which a 1000-step episode does not repay in compile time."""


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "eval", help="evaluate a checkpoint for FR and CRR at several initial budgets",
        description="Run the checkpoint's policy from each delta_0 in --budgets and save the "
                    "per-episode CSV and box plots of cost and reward returns against delta_0 "
                    "(like the paper's Figure 1).")
    p.add_argument("checkpoint", type=Path, help="a checkpoint.pt written by aegis train")
    p.add_argument("--budgets", type=float, nargs="+", default=None, metavar="DELTA0",
                   help="initial budgets (default: the task's, 20 / (L (1 - gamma)) on a "
                        "velocity task, 20 40 80 on the energy task)")
    p.add_argument("--episodes", type=int, default=10, help="episodes per budget (default 10)")
    p.add_argument("--seed", type=int, default=None, help="evaluation seed (default: the run's)")
    p.add_argument("--candidates", type=int, default=None, metavar="N",
                   help="action candidates per decision (default: the run's num_candidates); "
                        "N = 1 acts with the diffusion policy's own sample")
    p.add_argument("--q-f-select", choices=("mean", "max"), default=None,
                   help="how the Q_f <= delta filter reads the Q_f ensemble: its mean or its most "
                        "pessimistic member (default: the run's q_f_select)")
    p.add_argument("--pick", choices=CANDIDATE_PICKS, default=None,
                   help="which candidate within the budget acts: the highest Q_r (appendix D), "
                        "the policy's first sample that passes the filter, or one drawn by eq. "
                        "24's weight exp(beta Q_r) (default: the run's candidate_pick)")
    p.add_argument("--actor-from", type=Path, default=None, metavar="CHECKPOINT",
                   help="act with this checkpoint's diffusion policy beside the evaluated "
                        "checkpoint's critics, config and seeds, to tell a policy's drift from "
                        "its critics' (the same task and actor shape)")
    p.add_argument("--dataset", default=None,
                   help="DSRL file whose return range normalizes CRR (default: the run's data)")
    p.add_argument("--out", type=Path, default=None,
                   help="where eval.csv and budgets.png go (default: beside the checkpoint)")
    p.add_argument("--steps", action="store_true",
                   help="also write steps.csv, a row per step of each episode (speed, cost, "
                        "delta_t, the acting candidate's Q_f, fallback): where a budget went")
    p.add_argument("--device", default="auto", help="cpu, cuda, cuda:N or auto (default)")
    add_threads_argument(p)
    p.add_argument("--compile", choices=("auto", "on", "off"), default="auto",
                   help="compile the sampler's noise model; auto: when episodes x N >= "
                        f"{COMPILE_ROWS} candidate rows a step, where it pays for its ~20 s")
    p.set_defaults(func=handle)


def handle(args: argparse.Namespace) -> int:

    from aegis.cli.show import console, print_evaluation
    from aegis.errors import ConfigError
    from aegis.evaluation import evaluate, plot_budgets, reward_return_range
    from aegis.run import load_agent, load_task_data
    from aegis.oracle.toy import is_toy

    apply_threads(args)
    if args.episodes < 1:
        raise ConfigError(f"--episodes must be >= 1, got {args.episodes}")
    if args.candidates is not None and args.candidates < 1:
        raise ConfigError(f"--candidates must be >= 1, got {args.candidates}")
    # the other checkpoint first, so that a bad one is the only line on stderr
    other = None if args.actor_from is None else load_agent(args.actor_from, args.device)[1]
    cfg, agent = load_agent(args.checkpoint, args.device)
    if args.candidates is not None:
        agent.cfg = cfg = cfg.replace(num_candidates=args.candidates)
    if args.q_f_select is not None:
        agent.cfg = cfg = cfg.replace(q_f_select=args.q_f_select)
    if args.pick is not None:
        agent.cfg = cfg = cfg.replace(candidate_pick=args.pick)
    if other is not None:
        try:
            agent.adopt_actor(other)
        except ValueError as e:
            raise ConfigError(f"--actor-from '{args.actor_from}': {e}") from None
    if is_toy(cfg.task):
        raise ConfigError(f"'{args.checkpoint}' was trained on the toy task {cfg.task}; "
                          "aegis eval needs a MuJoCo task")
    if args.dataset:
        cfg = cfg.replace(dataset=args.dataset)
    data = load_task_data(cfg)
    rows = args.episodes * len(args.budgets or [0]) * cfg.num_candidates
    if args.compile == "on" or (args.compile == "auto" and rows >= COMPILE_ROWS):
        agent.compile_acting()
    report = evaluate(agent, data.task, args.budgets, args.episodes, cfg.gamma,
                      cfg.seed if args.seed is None else args.seed,
                      reward_return_range(data.dataset, cfg.gamma), progress=sys.stderr.isatty())
    out = args.out or args.checkpoint.parent
    report.write_csv(out / "eval.csv")
    plot_budgets(report, out / "budgets.png")
    if args.steps:
        report.write_steps_csv(out / "steps.csv")
    print_evaluation(report, console())
    print(f"wrote {out / 'eval.csv'}, {out / 'budgets.png'}" + (f" and {out / 'steps.csv'}" if args.steps else ""))
    return 0
