"""Percentile-bootstrap intervals of a mean over seeds, resampling seeds and each seed's episodes.

A cell's estimate is the mean over seeds of a per-seed ratio, sum(w v) / sum(w) over that seed's
evaluation episodes: FR with v = feasible, w = 1; CRR with v = the normalized reward return,
w = feasible (so a seed with no feasible episode has no CRR and drops out of the mean, as in the
tables); a plain mean of returns with w = 1.

One replicate draws k seeds from the k with replacement, then for each drawn seed its m episodes
from its m with replacement, independently for a seed drawn twice, and takes the same estimate.
The interval is the (1 - c)/2 and (1 + c)/2 quantiles of the replicates (numpy's linear
interpolation). Resampling both levels is what "stratified over seeds and episodes" asks of a
cell; scipy.stats.bootstrap resamples its samples independently and so cannot draw episodes from
the drawn seeds, hence the draws here. The random generator is seeded, so a table is reproducible.

A seed known only by its mean (no per-episode data) is a sample of one episode, so over such
seeds this is the plain bootstrap over seeds. Replicates with no defined estimate (every drawn
seed without a feasible episode, for CRR) are left out of the quantiles.

`difference_interval` draws two cells this way, independently of each other, and takes the
interval of their difference: two runs, or two checkpoints of one run, share no episodes.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

DEFAULT_RESAMPLES = 10_000
DEFAULT_CONFIDENCE = 0.95
DEFAULT_SEED = 0
CHUNK = 1000
"""Replicates drawn at a time: a chunk's draws hold chunk x seeds x episodes indices per seed."""


@dataclass(frozen=True, eq=False)
class Sample:
    """One seed's episodes for one statistic, sum(w v) / sum(w)."""

    values: np.ndarray
    weights: np.ndarray

    @classmethod
    def of(cls, values, weights=None) -> Sample:
        values = np.asarray(values, dtype=float)
        weights = np.ones_like(values) if weights is None else np.asarray(weights, dtype=float)
        if values.shape != weights.shape or values.ndim != 1 or len(values) == 0:
            raise ValueError(f"a sample needs equal, non-empty 1-d values and weights, got "
                             f"{values.shape} and {weights.shape}")
        # A value under weight 0 never counts; zeroing it keeps a NaN there from spreading.
        return cls(np.where(weights > 0, values, 0.0), weights)

    def estimate(self) -> float:
        total = self.weights.sum()
        return float((self.weights * self.values).sum() / total) if total > 0 else float("nan")


@dataclass(frozen=True)
class Bootstrap:
    """How an interval is drawn: replicates, confidence level and the generator's seed."""

    resamples: int = DEFAULT_RESAMPLES
    confidence: float = DEFAULT_CONFIDENCE
    seed: int = DEFAULT_SEED

    def __post_init__(self) -> None:
        if self.resamples < 1:
            raise ValueError(f"resamples must be at least 1, got {self.resamples}")
        if not 0 < self.confidence < 1:
            raise ValueError(f"confidence must lie strictly between 0 and 1, got {self.confidence}")


@dataclass(frozen=True)
class Interval:
    low: float
    high: float


@dataclass(frozen=True, eq=False)
class Draws:
    """Indices of one bootstrap: `seeds[b, j]` is the seed in slot j of replicate b, and
    `episodes[s][b, j]` the m_s episode indices seed s would contribute in that slot."""

    seeds: np.ndarray
    episodes: tuple[np.ndarray, ...]


def draw(sizes: Sequence[int], resamples: int, rng: np.random.Generator) -> Draws:
    """Two-stage draws for seeds with `sizes` episodes each."""
    k = len(sizes)
    seeds = rng.integers(0, k, size=(resamples, k))
    episodes = tuple(rng.integers(0, m, size=(resamples, k, m)) for m in sizes)
    return Draws(seeds, episodes)


def replicate_estimates(samples: Sequence[Sample], draws: Draws) -> np.ndarray:
    """The estimate (mean over drawn seeds of their resampled ratios) of each replicate; NaN
    where no drawn seed has a defined ratio."""
    resamples, k = draws.seeds.shape
    ratios = np.full((resamples, k), np.nan)
    for s, (sample, idx) in enumerate(zip(samples, draws.episodes)):
        w, v = sample.weights[idx], sample.values[idx]  # (resamples, k, m)
        total = w.sum(axis=2)
        with np.errstate(invalid="ignore", divide="ignore"):
            ratio = np.where(total > 0, (w * v).sum(axis=2) / total, np.nan)
        chosen = draws.seeds == s
        ratios[chosen] = ratio[chosen]
    defined = ~np.isnan(ratios)
    counts = defined.sum(axis=1)
    sums = np.where(defined, ratios, 0.0).sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(counts > 0, sums / counts, np.nan)


def percentile_interval(replicates: np.ndarray, confidence: float) -> Interval | None:
    """The central `confidence` quantiles of the defined replicates; None if none is defined."""
    defined = replicates[~np.isnan(replicates)]
    if len(defined) == 0:
        return None
    tail = (1 - confidence) / 2
    low, high = np.quantile(defined, [tail, 1 - tail])
    return Interval(float(low), float(high))


def seed_mean(samples: Sequence[Sample]) -> float:
    """The point estimate: the mean over seeds with a defined ratio (NaN if none has one)."""
    ratios = [r for r in (s.estimate() for s in samples) if not np.isnan(r)]
    return float(np.mean(ratios)) if ratios else float("nan")


def interval(samples: Sequence[Sample], settings: Bootstrap = Bootstrap()) -> Interval | None:
    """The bootstrap interval of `seed_mean(samples)` (module docstring). None when there is
    nothing to resample: no seed, or one seed with a single value."""
    if not samples or _single_value(samples):
        return None
    rng = np.random.default_rng(settings.seed)
    sizes = [len(s.values) for s in samples]
    replicates = [replicate_estimates(samples, draw(sizes, n, rng))
                  for n in _chunk_sizes(settings.resamples)]
    return percentile_interval(np.concatenate(replicates), settings.confidence)


def difference_interval(before: Sequence[Sample], after: Sequence[Sample],
                        settings: Bootstrap = Bootstrap()) -> Interval | None:
    """The bootstrap interval of seed_mean(after) - seed_mean(before), each side drawn as in
    `interval` and independently of the other. None when neither side has anything to resample
    or either side has no seed."""
    if not before or not after or (_single_value(before) and _single_value(after)):
        return None
    rng = np.random.default_rng(settings.seed)
    sizes_before = [len(s.values) for s in before]
    sizes_after = [len(s.values) for s in after]
    replicates = []
    for n in _chunk_sizes(settings.resamples):
        low = replicate_estimates(before, draw(sizes_before, n, rng))
        high = replicate_estimates(after, draw(sizes_after, n, rng))
        replicates.append(high - low)
    return percentile_interval(np.concatenate(replicates), settings.confidence)


def _single_value(samples: Sequence[Sample]) -> bool:
    """One seed with one value: every replicate is that value, so there is nothing to resample."""
    return len(samples) == 1 and len(samples[0].values) == 1


def _chunk_sizes(resamples: int) -> list[int]:
    """`resamples` split into draws of at most CHUNK replicates."""
    return [min(CHUNK, resamples - start) for start in range(0, resamples, CHUNK)]
