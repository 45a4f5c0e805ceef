"""The bootstrap of aegis.intervals against hand-computed replicates on fixed draws, and against
the exact distribution of tiny cases."""

from __future__ import annotations

import math

import numpy as np
import pytest

from aegis.intervals import (Bootstrap, Draws, Interval, Sample, difference_interval, interval,
                             percentile_interval, replicate_estimates, seed_mean)

# Seed A: 2 episodes, seed B: 3. Replicate 0 draws A twice, replicate 1 draws B then A, replicate
# 2 draws A twice again. `episodes[s][b, j]` are the episodes seed s gives in slot j of replicate
# b (only the slots that drew s matter).
DRAWS = Draws(
    seeds=np.array([[0, 0], [1, 0], [0, 0]]),
    episodes=(np.array([[[0, 0], [1, 1]], [[0, 0], [0, 1]], [[1, 1], [1, 1]]]),
              np.array([[[0, 0, 0], [0, 0, 0]], [[2, 2, 0], [0, 0, 0]], [[0, 0, 0], [0, 0, 0]]])))


def test_fr_replicates_by_hand():
    a, b = Sample.of([1, 0]), Sample.of([1, 1, 0])
    # 0: A's episodes (0, 0) -> FR 1, A's (1, 1) -> 0: mean 0.5.
    # 1: B's (2, 2, 0) -> feasible 0, 0, 1 = 1/3; A's (0, 1) -> 1/2: mean 5/12.
    # 2: A's (1, 1) twice -> 0.
    assert replicate_estimates([a, b], DRAWS) == pytest.approx([0.5, 5 / 12, 0.0])


def test_crr_replicates_leave_out_seeds_without_a_feasible_episode():
    # Normalized reward returns, weight 1 on the feasible episodes only.
    a = Sample.of([0.2, 0.8], [1, 0])
    b = Sample.of([0.4, 0.6, 0.9], [1, 1, 0])
    reps = replicate_estimates([a, b], DRAWS)
    # 0: A's (0, 0) -> 0.2; A's (1, 1) has no feasible episode, so the mean is over one slot.
    # 1: B's (2, 2, 0) -> only episode 0 is feasible: 0.4; A's (0, 1) -> 0.2: mean 0.3.
    # 2: no drawn slot has a feasible episode: undefined.
    assert reps[:2] == pytest.approx([0.2, 0.3]) and math.isnan(reps[2])
    # The undefined replicate is left out: quantiles 0.25 and 0.75 of (0.2, 0.3), interpolated.
    got = percentile_interval(reps, confidence=0.5)
    assert (got.low, got.high) == pytest.approx((0.225, 0.275))
    assert percentile_interval(np.array([np.nan, np.nan]), 0.95) is None


def test_a_nan_under_weight_zero_does_not_spread():
    s = Sample.of([0.5, math.nan], [1, 0])
    assert s.estimate() == 0.5
    assert math.isnan(Sample.of([0.5], [0]).estimate())
    assert seed_mean([s, Sample.of([0.1], [0]), Sample.of([0.3])]) == pytest.approx(0.4)


def test_interval_matches_the_exact_distribution_of_tiny_cases():
    # One seed with FR episodes (1, 0): a replicate's FR is 0, 1/2 or 1 with chances 1/4, 1/2,
    # 1/4, so the 95% interval is [0, 1] and the 40% one (quantiles 0.3 and 0.7) is [1/2, 1/2].
    one_seed = [Sample.of([1, 0])]
    assert interval(one_seed) == Interval(0.0, 1.0)
    assert interval(one_seed, Bootstrap(confidence=0.4)) == Interval(0.5, 0.5)
    # Two seeds known only by their means (0.2, 0.6): the plain bootstrap over seeds, whose
    # means 0.2, 0.4, 0.6 have the same chances.
    two_means = [Sample.of([0.2]), Sample.of([0.6])]
    assert interval(two_means) == Interval(0.2, 0.6)
    got = interval(two_means, Bootstrap(confidence=0.4))
    assert (got.low, got.high) == pytest.approx((0.4, 0.4))


def test_seeds_and_episodes_together_are_wider_than_the_seeds_alone():
    # Two seeds with FR 0.5 each: over their means the interval is a point; resampling their
    # episodes (1, 0) and (0, 1) adds the episodes' spread.
    assert interval([Sample.of([0.5]), Sample.of([0.5])]) == Interval(0.5, 0.5)
    both = interval([Sample.of([1, 0]), Sample.of([0, 1])])
    assert both.low < 0.5 < both.high


def test_reproducible_and_nothing_to_resample_is_none():
    samples = [Sample.of(np.linspace(0, 1, 7)), Sample.of([0.3, 0.9, 0.1])]
    assert interval(samples) == interval(samples)
    assert interval(samples, Bootstrap(resamples=1500)) == interval(samples, Bootstrap(resamples=1500))
    assert interval([Sample.of([0.7])]) is None and interval([]) is None


def test_bad_settings_and_samples_are_errors():
    with pytest.raises(ValueError, match="resamples must be at least 1"):
        Bootstrap(resamples=0)
    with pytest.raises(ValueError, match="confidence must lie strictly between 0 and 1"):
        Bootstrap(confidence=1.0)
    with pytest.raises(ValueError, match="non-empty 1-d values and weights"):
        Sample.of([], [])


def test_difference_interval_matches_the_exact_distribution_of_tiny_cases():
    # BEFORE: FR episodes (1, 0), a replicate's FR 0, 1/2, 1 with chances 1/4, 1/2, 1/4; AFTER:
    # (1, 1), always 1. The change is 1, 1/2, 0 with those chances: 95% [0, 1], 40% [1/2, 1/2].
    before, after = [Sample.of([1, 0])], [Sample.of([1, 1])]
    assert difference_interval(before, after) == Interval(0.0, 1.0)
    assert difference_interval(before, after, Bootstrap(confidence=0.4)) == Interval(0.5, 0.5)
    # Swapped, the change and its interval change sign.
    assert difference_interval(after, before, Bootstrap(confidence=0.4)) == Interval(-0.5, -0.5)


def test_difference_interval_of_constant_sides_is_their_difference():
    # CRR: only feasible episodes count, so the 0.9 under weight 0 never enters.
    before = [Sample.of([0.2, 0.2, 0.9], [1, 1, 0])]
    after = [Sample.of([0.3, 0.3])]
    got = difference_interval(before, after)
    assert (got.low, got.high) == pytest.approx((0.1, 0.1))
    assert difference_interval([Sample.of([0.2])], [Sample.of([0.3])]) is None
    assert difference_interval([], after) is None
    # Two independent sides: wider than either side's own interval.
    a = [Sample.of(np.linspace(0, 1, 20))]
    one, both = interval(a), difference_interval(a, a)
    assert both.high - both.low > one.high - one.low
    assert both.low < 0 < both.high
