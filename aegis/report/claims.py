"""The paper's four claims, each judged from the report's cells by one stated rule.

A claim is one or more comparisons of two estimates, each a mean with its interval: "upper rises
above lower" (strict) or "upper is at least lower". A comparison

- holds when upper's interval lies wholly above lower's,
- does not hold when it lies wholly below,
- for a strict claim, also does not hold when both intervals are the same single point (no
  change at all: FR 1.00 at every episode of every seed on both sides); for an "at least"
  claim, that case holds;
- is inconclusive otherwise (the intervals overlap, or an estimate has no interval);
- has no runs when either cell is missing.

A claim does not hold if any comparison does not; holds if every comparison holds; has no runs
if every comparison has none; and is inconclusive otherwise.
"""

from __future__ import annotations

import enum
from collections.abc import Sequence
from dataclasses import dataclass

from aegis.report.data import ReportData

SWIMMER, CHEETAH = "SwimmerVel", "HalfCheetahVel"
CLAIM_TASKS = (SWIMMER, CHEETAH)


class Verdict(enum.StrEnum):
    HOLDS = "holds"
    FAILS = "does not hold"
    INCONCLUSIVE = "inconclusive"
    NO_RUNS = "no runs"


@dataclass(frozen=True)
class Estimate:
    label: str
    mean: float
    low: float | None
    high: float | None
    """None for both when there was nothing to resample (one seed known by its mean)."""


@dataclass(frozen=True)
class Comparison:
    lower: Estimate | None
    upper: Estimate | None
    strict: bool
    what: str = ""
    """What is compared, for the line (the task, or the return)."""
    missing: str = ""
    """Why a side is missing (None)."""

    @property
    def verdict(self) -> Verdict:
        return compare(self.lower, self.upper, self.strict)


@dataclass(frozen=True)
class Claim:
    key: str
    statement: str
    comparisons: tuple[Comparison, ...]
    notes: tuple[str, ...] = ()
    """What was left out of the comparisons, and why."""

    @property
    def verdict(self) -> Verdict:
        return combine([c.verdict for c in self.comparisons])


def compare(lower: Estimate | None, upper: Estimate | None, strict: bool) -> Verdict:
    """One comparison under the module's rule."""
    if lower is None or upper is None:
        return Verdict.NO_RUNS
    if None in (lower.low, lower.high, upper.low, upper.high):
        return Verdict.INCONCLUSIVE
    if upper.low > lower.high:
        return Verdict.HOLDS
    if upper.high < lower.low:
        return Verdict.FAILS
    if lower.low == lower.high == upper.low == upper.high:
        return Verdict.FAILS if strict else Verdict.HOLDS
    return Verdict.INCONCLUSIVE


def combine(verdicts: Sequence[Verdict]) -> Verdict:
    """A claim's verdict from its comparisons' (module docstring)."""
    if not verdicts or all(v is Verdict.NO_RUNS for v in verdicts):
        return Verdict.NO_RUNS
    if Verdict.FAILS in verdicts:
        return Verdict.FAILS
    if all(v is Verdict.HOLDS for v in verdicts):
        return Verdict.HOLDS
    return Verdict.INCONCLUSIVE


def judge(data: ReportData) -> list[Claim]:
    """Claims (a) to (d) from the report's tables and Figure 1's summary."""
    return [
        Claim("a", f"FR rises with α from 0.5 to 0.9 and 0.95 on {SWIMMER} (Table 4)",
              tuple(_cell_comparison(data, "table4", SWIMMER, "0.5", hi, strict=True)
                    for hi in ("0.9", "0.95"))),
        Claim("b", f"FR rises with the penalty n from 0 to 8 on {SWIMMER} (Table 5)",
              (_cell_comparison(data, "table5", SWIMMER, "0", "8", strict=True),)),
        Claim("c", f"AEGIS's FR is at least IDQL-Sauté's at δ0 on {SWIMMER} and {CHEETAH} "
                   "(Table 1)",
              tuple(_cell_comparison(data, "table1", task, "idql-saute", "aegis", strict=False)
                    for task in CLAIM_TASKS)),
        Claim("d", "the discounted cost and reward returns rise with δ0, from the smallest δ0 "
                   "evaluated to the largest, on every task evaluated at two or more (Figure 1, "
                   "AEGIS at α = 0.9, n = 8)", *_budget_comparisons(data)),
    ]


LEVEL_LABEL = {"alpha": "α={}", "penalty": "n={}", "method": "{}"}
METHOD_LABEL = {"aegis": "AEGIS", "idql-saute": "IDQL-Sauté"}


def _cell_comparison(data: ReportData, table: str, task: str, lower: str, upper: str,
                     strict: bool) -> Comparison:
    found = data.tables.get(table)
    if found is None:
        return Comparison(None, None, strict, task, f"no {table} runs")
    ends = []
    missing = []
    for level in (lower, upper):
        label = LEVEL_LABEL[found.by].format(METHOD_LABEL.get(level, level))
        cell = found.cell(task, level, "FR")
        if cell is None or cell.mean is None:
            missing.append(label)
            ends.append(None)
        else:
            ends.append(Estimate(label, cell.mean, cell.low, cell.high))
    text = f"no FINISHED run at {' and '.join(missing)}" if missing else ""
    return Comparison(ends[0], ends[1], strict, task, text)


def _budget_comparisons(data: ReportData) -> tuple[tuple[Comparison, ...], tuple[str, ...]]:
    """(comparisons, notes): smallest against largest delta_0 for each task evaluated at two
    or more; a task evaluated at one is a note (a NO_RUNS comparison when no task has two)."""
    single = {t: data.budget_points(t, "cost_return") for t in data.figure1_tasks}
    single = {t: p[0].budget for t, p in single.items() if len(p) < 2}
    skipped = tuple(f"{t} evaluated at δ0 = {b:g} only" for t, b in single.items())
    tasks = [t for t in data.figure1_tasks if t not in single]
    if not tasks:
        reason = "; ".join(skipped or data.notes_of("figure1", "missing")) or "no Figure 1 runs"
        return (Comparison(None, None, True, "", reason),), ()
    out = []
    for task in tasks:
        for metric in ("cost_return", "reward_return"):
            points = data.budget_points(task, metric)
            first, last = points[0], points[-1]
            out.append(Comparison(_budget_estimate(first), _budget_estimate(last), True,
                                  f"{task} {metric.replace('_', ' ')}"))
    return tuple(out), skipped


def _budget_estimate(p) -> Estimate:
    return Estimate(f"δ0={p.budget:g}", p.mean, p.low, p.high)
