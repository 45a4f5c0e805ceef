"""The single `aegis` command. Each subcommand lives in its own module with a `register`.

Heavy libraries (torch, mlflow, optuna) are imported inside the handlers, so `aegis --help`
answers at once. The top layer: it may import every package; none imports it.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

from aegis.errors import AegisError, NonFiniteLossError

# Module names under aegis.cli, in the order `aegis --help` lists them.
COMMANDS: tuple[str, ...] = ("train", "evaluate", "compare", "data", "oracle", "sweep", "study", "table",
                             "curves", "report", "runs", "ui")


class OneLineParser(argparse.ArgumentParser):
    """argparse, but a usage error is one line on stderr and exit code 2."""

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message}\n")


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineParser(
        prog="aegis", description="AEGIS: almost-surely-safe offline RL experiments.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=OneLineParser)
    sub.required = True
    for name in COMMANDS:
        importlib.import_module(f"aegis.cli.{name}").register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    from aegis.cli.study import normalize_argv

    args = build_parser().parse_args(normalize_argv(sys.argv[1:] if argv is None else list(argv)))
    from aegis.logs import log_to_stderr

    log_to_stderr()
    # Against a tracking server, MLflow's client writes two "View run/experiment at" lines to
    # stdout for every run it ends (and fetches the run again to do so): a sweep's output would
    # carry them for each job. `aegis ui` prints the links that matter.
    os.environ.setdefault("MLFLOW_SUPPRESS_PRINTING_URL_TO_STDOUT", "true")
    # Tables and reports download each run's eval.csv; a progress bar per file is noise.
    os.environ.setdefault("MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR", "false")
    try:
        return int(args.func(args) or 0)
    except AegisError as err:
        print(f"aegis {args.command}: error: {err}", file=sys.stderr)
        return err.exit_code
    except NonFiniteLossError as err:
        print(f"aegis {args.command}: error: {err}", file=sys.stderr)
        return err.exit_code
    except KeyboardInterrupt:
        print(f"aegis {args.command}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        # The reader went away (`aegis sweep FILE --dry-run | head`): stop quietly, as a program
        # killed by SIGPIPE would, and keep the final flush at exit from raising again.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141


if __name__ == "__main__":
    sys.exit(main())
