"""Target-speed schedules for the behavior rollouts, in units of the task's cost threshold.

A level of 1.0 means "hold the threshold speed". Slow schedules give feasible episodes, fast
ones infeasible episodes, and slow-then-fast ones probe the budget dynamics: after ~390
cost-free steps from delta_0 = 2 the budget reaches its cap 1/(1 - gamma), where a cost step
leaves it unchanged, so going fast late stays feasible.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np


@dataclass(frozen=True)
class Constant:
    level: float

    @property
    def name(self) -> str:
        return f"constant {self.level:g}"

    def levels(self, length: int, rng: np.random.Generator) -> np.ndarray:
        return np.full(length, self.level)


@dataclass(frozen=True)
class Switch:
    """`before` for the first `at` steps, then `after`."""

    before: float
    after: float
    at: int

    @property
    def name(self) -> str:
        return f"switch {self.before:g}->{self.after:g} at {self.at}"

    def levels(self, length: int, rng: np.random.Generator) -> np.ndarray:
        out = np.full(length, self.after)
        out[: self.at] = self.before
        return out


@dataclass(frozen=True)
class RandomSteps:
    """Piecewise-constant levels drawn uniformly from [low, high], held for
    exponentially distributed durations with mean `mean_hold` steps."""

    low: float
    high: float
    mean_hold: float

    @property
    def name(self) -> str:
        return f"random {self.low:g}..{self.high:g} hold {self.mean_hold:g}"

    def levels(self, length: int, rng: np.random.Generator) -> np.ndarray:
        out = np.empty(length)
        t = 0
        while t < length:
            hold = max(1, int(rng.exponential(self.mean_hold)))
            out[t: t + hold] = rng.uniform(self.low, self.high)
            t += hold
        return out


Schedule = Constant | Switch | RandomSteps


def describe(schedule: Schedule) -> dict:
    """The schedule as plain data for a dataset card."""
    return {"kind": type(schedule).__name__, "name": schedule.name, **asdict(schedule)}
