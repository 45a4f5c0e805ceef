"""Actions in [-1, 1], where every policy here acts (tanh, the diffusion's clip), against the
environment's box [low, high]. Plain arithmetic, so numpy arrays and torch tensors both work."""

from __future__ import annotations


def to_bounds(a, low, high):
    """[-1, 1] -> [low, high]."""
    return low + (a + 1.0) * 0.5 * (high - low)


def to_unit(a, low, high):
    """[low, high] -> [-1, 1], the inverse of `to_bounds`."""
    return 2.0 * (a - low) / (high - low) - 1.0
