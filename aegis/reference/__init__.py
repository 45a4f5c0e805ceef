"""Public facts used as data: the paper's tables and hyperparameters, DSRL's velocity tasks.

Copies of ../shared/reference/ (see README.md here), shipped as package data. A helper: it
imports no other aegis module.
"""

from __future__ import annotations

import csv
from pathlib import Path

HERE = Path(__file__).parent


def read_csv(name: str) -> list[dict[str, str]]:
    with open(HERE / name, newline="") as f:
        return list(csv.DictReader(f))
