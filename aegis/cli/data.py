"""`aegis data`: inspect DSRL files, build the built-in datasets, train behavior policies."""

from __future__ import annotations

import argparse
import importlib
import json
import sys
from pathlib import Path


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "data", help="offline datasets: inspect, build, train behavior policies",
        description="Offline datasets in DSRL's HDF5 format. Lookup order for a task's data: "
                    "$AEGIS_DATA_DIR (~/.aegis/datasets) {Task}.hdf5 or {Task}-{max_cost}-{n}.hdf5, "
                    "then DSRL's cache $DSRL_DATASET_DIR (~/.dsrl/datasets), then the built-in "
                    "$AEGIS_DATA_DIR/{Task}-aegis.hdf5 (built on first use). Nothing is downloaded.")
    sub = parser.add_subparsers(dest="data_command", metavar="SUBCOMMAND",
                                parser_class=type(parser))
    sub.required = True

    info = sub.add_parser("info", help="sizes and return ranges of a dataset file",
                          description="Print transitions, episodes and the range of episode reward "
                                      "and cost returns (undiscounted and discounted), and the "
                                      "dataset card if the file has one.")
    info.add_argument("file", metavar="FILE", help="a DSRL-format HDF5 file")
    info.add_argument("--task", default="", help="check the file against this task's environment "
                      "(default: the card's task, else the task the file name starts with)")
    info.add_argument("--gamma", type=float, default=0.99,
                      help="discount for the discounted returns (default: 0.99)")
    info.add_argument("--plot", metavar="OUT.png", default="",
                      help="also save a scatter of episode reward return against cost return")
    info.set_defaults(func=_info)

    make = sub.add_parser("make", help="build a task's built-in dataset from its behavior policies",
                          description="Roll out the package's behavior policies for TASK and write "
                                      "a DSRL-format file (default: $AEGIS_DATA_DIR/{Task}-aegis.hdf5).")
    make.add_argument("task", metavar="TASK", help="DSRL task name or the paper's short name")
    make.add_argument("--out", default="", help="output file (default: the built-in dataset path)")
    make.add_argument("--seed", type=int, default=0, help="rollout seed (default: 0)")
    make.set_defaults(func=_make)

    behavior = sub.add_parser("behavior", help="train the behavior policies a built-in dataset uses",
                              description="Train behavior policies for TASK (online RL in the "
                                          "task's environment, or for SwimmerVel a gait search) "
                                          "and save their weights. SAC training stopped by "
                                          "--max-minutes or SIGTERM keeps its state under "
                                          "$AEGIS_DATA_DIR/.behavior/, and the same command "
                                          "again resumes it.")
    behavior.add_argument("task", metavar="TASK", help="DSRL task name or the paper's short name")
    behavior.add_argument("--steps", type=int, default=None,
                          help="environment steps per policy, or for a gait search its step "
                               "budget (default: the task's)")
    behavior.add_argument("--seed", type=int, default=0, help="training seed (default: 0)")
    behavior.add_argument("--max-minutes", type=float, default=None,
                          help="stop SAC training after this many minutes of its CPU time (this "
                               "call's), keep checkpoints at fractions of the steps reached and its "
                               "state to resume from (default: no limit)")
    behavior.set_defaults(func=_behavior)


def _info(args: argparse.Namespace) -> int:
    from aegis.data.dsrl import read_card, read_dsrl
    from aegis.data.summary import format_summary, plot_returns, summarize
    from aegis.envs.tasks import get_task
    from aegis.errors import ConfigError

    if not 0.0 < args.gamma < 1.0:
        raise ConfigError(f"--gamma must lie in (0, 1), got {args.gamma}")
    path = Path(args.file)
    card = read_card(path)
    task_name, origin = _task_of(path, card, args.task)
    task = get_task(task_name) if task_name else None
    dataset = read_dsrl(path, task)
    print(f"{'file':<34} {path}")
    print(f"{'task':<34} {task.name + f' ({origin})' if task else 'unknown (pass --task to check)'}")
    print(format_summary(summarize(dataset, args.gamma, task)))
    if card is not None:
        print("card:")
        print(json.dumps(card, indent=2, sort_keys=True))
    if args.plot:
        print(f"plot written to {plot_returns(dataset, args.plot, args.gamma, task, title=path.name)}")
    return 0


def _task_of(path: Path, card: dict | None, given: str) -> tuple[str, str]:
    from aegis.envs.tasks import TASKS

    if given:
        return given, "--task"
    if card and isinstance(card.get("task"), str):
        return card["task"], "from the card"
    for name in TASKS:
        if path.name.startswith(name + "-") or path.name == name + ".hdf5":
            return name, "from the file name"
    return "", ""


def _make(args: argparse.Namespace) -> int:
    from aegis.data.lookup import builtin_path
    from aegis.envs.tasks import get_task

    task = get_task(args.task)
    make_dataset = _import_helper("aegis.behavior.build", "make_dataset", "dataset builder")
    if make_dataset is None:
        return 1
    out = Path(args.out) if args.out else builtin_path(task)
    path = make_dataset(task.name, out, seed=args.seed, progress=True)
    print(f"dataset written to {path}")
    _print_limits(path)
    return 0


def _print_limits(path: Path) -> None:
    """The built dataset's episodes, feasible share and early overlap against issue 9's limits."""
    from aegis.behavior.build import limit_violations
    from aegis.data.dsrl import read_card

    card = read_card(path) or {}
    feasible, overlap = card.get("feasible", {}), card.get("early_overlap", {})
    print(f"episodes {card.get('stats', {}).get('episodes')}, feasible at delta0 = "
          f"{feasible.get('budget')}: {feasible.get('share')}, early overlap share "
          f"{overlap.get('share')}")
    problems = limit_violations(card)
    for problem in problems:
        print(f"aegis data: warning: {problem}", file=sys.stderr)
    if not problems:
        print("meets the built-in dataset limits")


def _behavior(args: argparse.Namespace) -> int:
    from aegis.envs.tasks import get_task
    from aegis.errors import ConfigError

    task = get_task(args.task)
    if args.steps is not None and args.steps < 1:
        raise ConfigError(f"--steps must be >= 1, got {args.steps}")
    if args.max_minutes is not None and not args.max_minutes > 0:
        raise ConfigError(f"--max-minutes must be > 0, got {args.max_minutes}")
    train_behavior = _import_helper("aegis.behavior.train", "train_behavior", "behavior trainer")
    if train_behavior is None:
        return 1
    from aegis.behavior.resume import state_path

    max_seconds = args.max_minutes * 60 if args.max_minutes is not None else None
    state = state_path(task.short, args.seed)
    path = train_behavior(task.name, seed=args.seed, steps=args.steps, progress=True,
                          max_seconds=max_seconds, state_file=state)
    print(f"behavior policies written to {path}")
    if state.exists():
        print(f"stopped before its planned steps: the same command resumes from {state}")
    return 0


def _import_helper(module: str, name: str, what: str):
    try:
        return getattr(importlib.import_module(module), name)
    except ModuleNotFoundError as err:
        if not (err.name or "").startswith("aegis.behavior"):
            raise
    except AttributeError:
        pass
    print(f"aegis data: error: this installation has no {what} ({module}.{name})", file=sys.stderr)
    return None
