"""Checkpoints: networks, optimizers, step and RNG states, loadable with weights_only=True."""

from __future__ import annotations

from pathlib import Path

import torch

from aegis.atomic import atomic_write
from aegis.errors import DataError

FORMAT = 1


def save_checkpoint(path: str | Path, state: dict) -> Path:
    """Write atomically: a crash mid-write keeps the previous checkpoint whole."""
    return atomic_write(path, lambda tmp: torch.save({"format": FORMAT, **state}, tmp))


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> dict:
    path = Path(path)
    if not path.is_file():
        raise DataError(f"checkpoint '{path}' does not exist")
    try:
        state = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as err:  # torch raises many types for a file that is not a checkpoint
        raise DataError(f"'{path}' is not an aegis checkpoint ({type(err).__name__})") from None
    if not isinstance(state, dict) or state.get("format") != FORMAT:
        raise DataError(f"'{path}' is not an aegis checkpoint (format {FORMAT})")
    return state
