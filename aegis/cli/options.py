"""Config options shared by every command that builds an AegisConfig (train, sweep, study)."""

from __future__ import annotations

import argparse
import dataclasses

from aegis.config import PRESETS, AegisConfig, coerce, field_docs, make_config


def add_config_arguments(parser: argparse.ArgumentParser) -> None:
    """--preset plus one --field option per config field, its help the field's docstring."""
    parser.add_argument("--preset", default="paper", choices=sorted(PRESETS),
                        help="starting values for every field (default: paper = Table 2)")
    docs = field_docs()
    group = parser.add_argument_group("config fields (override the preset)")
    for f in dataclasses.fields(AegisConfig):
        flag = "--" + f.name.replace("_", "-")
        aliases = [flag] if "_" not in f.name else [flag, "--" + f.name]
        group.add_argument(*aliases, dest=f"cfg_{f.name}", default=None, metavar="VALUE",
                           help=docs.get(f.name, "").replace("%", "%%"))  # argparse formats help


def config_from_args(args: argparse.Namespace) -> AegisConfig:
    overrides = {f.name: coerce(f.name, getattr(args, f"cfg_{f.name}"))
                 for f in dataclasses.fields(AegisConfig)
                 if getattr(args, f"cfg_{f.name}", None) is not None}
    return make_config(args.preset, **overrides)


def add_threads_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--threads", type=int, default=0,
                        help="torch threads (default: torch's choice); use 1 per process when "
                             "running several")


def apply_threads(args: argparse.Namespace) -> None:
    """Set torch's thread count from --threads (0 leaves torch's choice)."""
    if args.threads < 0:
        from aegis.errors import ConfigError

        raise ConfigError(f"--threads must be >= 0, got {args.threads}")
    if args.threads:
        import torch

        torch.set_num_threads(args.threads)
