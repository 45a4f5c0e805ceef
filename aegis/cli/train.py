"""`aegis train`: one training job, on a toy MDP or a MuJoCo task."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from aegis.cli.options import (add_config_arguments, add_threads_argument, apply_threads,
                               config_from_args)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "train", help="train AEGIS (or IDQL-Sauté) on one task and evaluate it",
        description="Train on a toy MDP (the critics are compared with the exact tabular "
                    "answer) or a DSRL velocity task (the policy is evaluated for FR and CRR). "
                    "Rerunning with the same config and --out resumes from the checkpoint.")
    add_config_arguments(p)
    p.add_argument("--out", type=Path, default=None,
                   help="job directory (default: runs/<task>-<config digest>)")
    p.add_argument("--device", default="auto", help="cpu, cuda, cuda:N or auto (default)")
    add_threads_argument(p)
    p.add_argument("--no-progress", action="store_true", help="hide the progress bars")
    p.set_defaults(func=handle)


def default_out(cfg) -> Path:
    return Path("runs") / f"{cfg.task}-{cfg.digest()}"


def handle(args: argparse.Namespace) -> int:
    cfg = config_from_args(args)
    apply_threads(args)
    from aegis.cli.show import print_job_result
    from aegis.run import run_job

    from aegis.learner.hooks import PrintHook

    out = args.out or default_out(cfg)
    progress = not args.no_progress and sys.stderr.isatty()
    result = run_job(cfg, out, hooks=() if progress else (PrintHook(),), device=args.device,
                     progress=progress)
    print_job_result(result)
    return 0
