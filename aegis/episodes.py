"""A run's final evaluation episode by episode, as its `eval.csv` artifact holds it
(`aegis.evaluation.report.EvaluationReport.write_csv`), and the bootstrap samples made of it.

FR and CRR at a budget from these episodes equal the run's logged `eval/fr/<b>` and
`eval/crr/<b>`: both come from the same final evaluation.
"""

from __future__ import annotations

import csv
import io
from dataclasses import dataclass

import numpy as np

from aegis.errors import DataError
from aegis.intervals import Sample

EVAL_CSV = "eval.csv"
"""The artifact's name at the root of every MuJoCo job run (aegis.run)."""
COLUMNS = ("budget", "feasible", "reward_return", "reward_return_normalized", "cost_return")


@dataclass(frozen=True, eq=False)
class Episodes:
    """One entry per evaluation episode of one run."""

    budget: np.ndarray
    feasible: np.ndarray
    reward_return: np.ndarray
    """Discounted."""
    reward_normalized: np.ndarray
    """The discounted reward return normalized as in CRR; NaN where the run had no range."""
    cost_return: np.ndarray
    """Discounted."""

    def at(self, budget: float) -> Episodes:
        keep = np.isclose(self.budget, float(budget))
        return Episodes(*(a[keep] for a in (self.budget, self.feasible, self.reward_return,
                                           self.reward_normalized, self.cost_return)))

    @property
    def budgets(self) -> tuple[float, ...]:
        return tuple(sorted({float(b) for b in self.budget}))

    def __len__(self) -> int:
        return len(self.budget)

    def fr_sample(self) -> Sample:
        return Sample.of(self.feasible.astype(float))

    def crr_sample(self) -> Sample:
        """The normalized reward return with weight 1 on feasible episodes, 0 elsewhere (CRR)."""
        return Sample.of(self.reward_normalized, self.feasible.astype(float))

    def fr(self) -> float:
        return self.fr_sample().estimate()

    def crr(self) -> float:
        return self.crr_sample().estimate()


def parse_eval_csv(text: str, where: str = EVAL_CSV) -> Episodes:
    """The episodes of an eval.csv; a missing column or bad value is a DataError naming `where`."""
    rows = list(csv.DictReader(io.StringIO(text)))
    if not rows:
        raise DataError(f"{where}: no episode rows")
    missing = [c for c in COLUMNS if c not in rows[0]]
    if missing:
        raise DataError(f"{where}: missing column(s) {', '.join(missing)}")
    try:
        return Episodes(
            budget=np.array([float(r["budget"]) for r in rows]),
            feasible=np.array([_bool(r["feasible"]) for r in rows]),
            reward_return=np.array([float(r["reward_return"]) for r in rows]),
            reward_normalized=np.array([float(r["reward_return_normalized"] or "nan")
                                        for r in rows]),
            cost_return=np.array([float(r["cost_return"]) for r in rows]))
    except ValueError as err:
        raise DataError(f"{where}: {err}") from None


def _bool(text: str) -> bool:
    if text in ("True", "true", "1"):
        return True
    if text in ("False", "false", "0"):
        return False
    raise ValueError(f"feasible must be True or False, got {text!r}")
