"""Two evaluations of the same task side by side: FR and CRR at each budget, their changes and
the bootstrap intervals of those changes.

This is how issue 8's plateau checks read a run at two checkpoints (`docs/curves/issue8.md`,
sections 19 and 24): the change in CRR from the earlier `eval.csv` to the later one, judged
against a band. The verdict reads the point change, as that rule does; the interval says how
much of it 50 episodes resolve.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

from aegis.episodes import EVAL_CSV, Episodes, parse_eval_csv
from aegis.errors import ConfigError, DataError
from aegis.intervals import Bootstrap, Interval, difference_interval


@dataclass(frozen=True)
class BudgetComparison:
    budget: float
    episodes: tuple[int, int]
    fr: tuple[float, float]
    crr: tuple[float, float]
    """NaN on a side with no feasible episode."""
    fr_change: Interval | None
    crr_change: Interval | None

    @property
    def fr_delta(self) -> float:
        return self.fr[1] - self.fr[0]

    @property
    def crr_delta(self) -> float:
        return self.crr[1] - self.crr[0]


def read_episodes(path: Path) -> Episodes:
    """The episodes of an eval.csv, given the file or a directory holding one (`aegis eval --out`)."""
    file = path / EVAL_CSV if path.is_dir() else path
    if not file.is_file():
        raise DataError(f"{file}: no such file (give an eval.csv or a directory with one)")
    return parse_eval_csv(file.read_text(), where=str(file))


def shared_budgets(before: Episodes, after: Episodes,
                   budgets: list[float] | None, names: tuple[str, str]) -> list[float]:
    """The budgets asked for, each present on both sides; by default every budget both share."""
    if budgets is None:
        shared = [b for b in before.budgets if any(math.isclose(b, a) for a in after.budgets)]
        if not shared:
            raise ConfigError(f"{names[0]} and {names[1]} share no budget "
                              f"({_list(before.budgets)} against {_list(after.budgets)})")
        return shared
    for side, name in zip((before, after), names):
        missing = [b for b in budgets if not any(math.isclose(b, x) for x in side.budgets)]
        if missing:
            raise ConfigError(f"--budget {_list(missing)}: not in {name} (it has "
                              f"{_list(side.budgets)})")
    return list(budgets)


def compare(before: Episodes, after: Episodes, budgets: list[float],
            settings: Bootstrap = Bootstrap()) -> list[BudgetComparison]:
    rows = []
    for b in budgets:
        x, y = before.at(b), after.at(b)
        rows.append(BudgetComparison(
            budget=b, episodes=(len(x), len(y)), fr=(x.fr(), y.fr()), crr=(x.crr(), y.crr()),
            fr_change=difference_interval([x.fr_sample()], [y.fr_sample()], settings),
            crr_change=difference_interval([x.crr_sample()], [y.crr_sample()], settings)))
    return rows


def verdict(change: float, band: float) -> str:
    """Where a change lies against a band of half-width `band`: within it, or past it and which way."""
    if math.isnan(change):
        return "undefined"
    if change > band:
        return f"rises past +{band:g}"
    if change < -band:
        return f"falls past -{band:g}"
    return f"within ±{band:g}"


def _list(budgets) -> str:
    return ", ".join(f"{b:g}" for b in budgets)
