"""Oscillator gaits as behavior policies, for tasks where a gait is simpler and more reliable
than a speed-conditioned SAC agent (Swimmer: SAC at gamma 0.99 stalls far below its speeds).

Each joint j follows the open-loop pattern a_j = bias_j + amp_j sin(phi + offset_j), the phase
phi advancing 2 pi freq per environment step (freq in cycles per step). A policy is a table of
such gaits ordered by their measured mean speed; a target speed v* takes the parameters
interpolated between the two rows around it, so a schedule's speed change moves amplitude or
frequency while the phase runs on without a jump. Targets beyond the table clamp to its ends.

The tables come from a search (`search_gaits`): the cross-entropy method finds a fast gait,
then one of its parameters (amplitude or frequency) is scaled from 0 to 1 and the mean speed
is measured at each scale. Three tables ship per task: the fastest gait of an early search
iteration scaled by amplitude, and the final gait scaled by frequency and by amplitude. They
move differently at the same speed, which widens the data's state distribution the way the
SAC agents' earlier checkpoints do.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from aegis.errors import ConfigError

KIND = "gait"
"""The `kind` of a weights file holding gait tables (SAC files have no kind)."""

TABLE_KEYS = ("speed", "frequency", "amplitude", "offset", "bias")


@dataclass(frozen=True)
class GaitSearch:
    """How a task's gaits are searched for and measured."""

    frequency: tuple[float, float]
    """Range of the oscillator frequency, in cycles per environment step."""
    bias: float = 0.3
    """Joint biases (actions in [-1, 1]) are searched in [-bias, bias]."""
    iterations: int = 20
    """Cross-entropy iterations."""
    population: int = 24
    """Gaits evaluated per iteration."""
    elite: int = 6
    """Best gaits of an iteration that the next sampling distribution is fitted to."""
    eval_steps: int = 400
    """Steps per evaluation; the mean speed is taken over [warmup, eval_steps)."""
    warmup: int = 150
    table_rows: int = 11
    """Scales 0, 0.1, ..., 1 of the amplitude or frequency in each table."""
    early_fraction: float = 0.3
    """The early table's gait is the best of the search up to this fraction of iterations."""

    def __post_init__(self) -> None:
        low, high = self.frequency
        if not 0 < low < high <= 0.5:
            raise ConfigError(f"gait field 'frequency' must satisfy 0 < low < high <= 0.5 "
                              f"cycles per step, got {self.frequency!r}")
        for name in ("iterations", "population", "elite", "eval_steps", "table_rows"):
            if getattr(self, name) < (2 if name == "table_rows" else 1):
                raise ConfigError(f"gait field '{name}' must be >= "
                                  f"{2 if name == 'table_rows' else 1}, got {getattr(self, name)!r}")
        if self.elite > self.population:
            raise ConfigError(f"gait field 'elite' ({self.elite}) must not exceed "
                              f"'population' ({self.population})")
        if not 0 <= self.warmup < self.eval_steps:
            raise ConfigError(f"gait field 'warmup' must lie in [0, eval_steps), got {self.warmup!r}")
        if not 0 <= self.bias <= 1:
            raise ConfigError(f"gait field 'bias' must lie in [0, 1], got {self.bias!r}")

    @property
    def steps_per_iteration(self) -> int:
        return self.population * self.eval_steps


@dataclass(frozen=True)
class Gaits:
    """Gait parameters, one row per gait: frequency (K,), amplitude, offset, bias (K, D)."""

    frequency: np.ndarray
    amplitude: np.ndarray
    offset: np.ndarray
    bias: np.ndarray

    def __len__(self) -> int:
        return len(self.frequency)

    def actions(self, phase: np.ndarray) -> np.ndarray:
        """Actions in [-1, 1], (K, D), at each row's phase (K,)."""
        a = self.bias + self.amplitude * np.sin(phase[:, None] + self.offset)
        return np.clip(a, -1.0, 1.0)

    def row(self, i: int) -> Gaits:
        return Gaits(*(v[i: i + 1] for v in (self.frequency, self.amplitude, self.offset,
                                               self.bias)))


@dataclass(frozen=True)
class GaitPolicy:
    """A speed table of gaits, acting for a batch of environments."""

    name: str
    steps: int
    """Environment steps the search had spent when this table's gait was found."""
    speed: np.ndarray
    """Measured mean speed of each row (K,), strictly increasing."""
    gaits: Gaits
    action_low: np.ndarray
    action_high: np.ndarray

    def initial_state(self, rng: np.random.Generator) -> float:
        """A uniformly random starting phase."""
        return float(rng.uniform(0.0, 2.0 * math.pi))

    def at(self, target_speed: np.ndarray) -> Gaits:
        """The gaits interpolated at each target speed (B,)."""
        k = len(self.speed)
        u = np.interp(target_speed, self.speed, np.arange(k, dtype=np.float64))
        i = np.minimum(np.floor(u).astype(int), k - 2)
        w = (u - i)[:, None]
        g = self.gaits
        return Gaits(*(((1 - w[:, 0]) * v[i] + w[:, 0] * v[i + 1]) if v.ndim == 1
                       else (1 - w) * v[i] + w * v[i + 1]
                       for v in (g.frequency, g.amplitude, g.offset, g.bias)))

    def step(self, obs: np.ndarray, target_speed: np.ndarray, phase: np.ndarray
             ) -> tuple[np.ndarray, np.ndarray]:
        """Actions (B, act_dim) in the env's bounds and the next phases (B,)."""
        gaits = self.at(np.asarray(target_speed, dtype=np.float64))
        a = gaits.actions(np.asarray(phase, dtype=np.float64))
        next_phase = np.mod(phase + 2.0 * math.pi * gaits.frequency, 2.0 * math.pi)
        return self.action_low + (a + 1.0) * 0.5 * (self.action_high - self.action_low), next_phase


def gait_record(name: str, steps: int, speed: np.ndarray, gaits: Gaits) -> dict:
    """The fp16 form of one table, as stored in the weights file."""
    import torch

    values = {"speed": speed, "frequency": gaits.frequency, "amplitude": gaits.amplitude,
              "offset": gaits.offset, "bias": gaits.bias}
    return {"name": name, "steps": int(steps),
            "state": {k: torch.as_tensor(np.asarray(v), dtype=torch.float16).clone()
                      for k, v in values.items()}}


def gait_policies_from(weights: dict) -> list[GaitPolicy]:
    """The tables of a gait weights dict, in search order, as float64 policies."""
    low = np.asarray(weights["action_low"], dtype=np.float32)
    high = np.asarray(weights["action_high"], dtype=np.float32)
    policies = []
    for record in weights["policies"]:
        v = {k: record["state"][k].double().numpy() for k in TABLE_KEYS}
        policies.append(GaitPolicy(record["name"], record["steps"], v["speed"],
                                   Gaits(v["frequency"], v["amplitude"], v["offset"], v["bias"]),
                                   low, high))
    return policies


# ---- the search -----------------------------------------------------------------------------

def gait_speeds(task, gaits: Gaits, steps: int, warmup: int, seed: int = 0,
                noise: float = 0.0, same_start: bool = False) -> np.ndarray:
    """Mean speed over steps [warmup, steps) of each gait (open loop, phase 0 at reset), all
    rows stepped as one batch. Row i's env is reset with seed + i, or with `seed` for every
    row if `same_start` (a table's rows then differ by their gait only). An env that
    terminates counts its remaining steps as speed 0."""
    from aegis.behavior.specs import speed_of
    from aegis.envs.tasks import make_env

    envs = [make_env(task) for _ in range(len(gaits))]
    low, high = envs[0].action_space.low, envs[0].action_space.high
    rng = np.random.default_rng(seed)
    for i, env in enumerate(envs):
        env.reset(seed=seed if same_start else seed + i)
    phase = np.zeros(len(gaits))
    alive = np.ones(len(gaits), bool)
    total = np.zeros(len(gaits))
    for t in range(steps):
        a = gaits.actions(phase)
        if noise > 0:
            a = np.clip(a + noise * rng.standard_normal(a.shape), -1.0, 1.0)
        a = (low + (a + 1.0) * 0.5 * (high - low)).astype(np.float32)
        for i, env in enumerate(envs):
            if not alive[i]:
                continue
            _, _, terminated, _, info = env.step(a[i])
            if t >= warmup:
                total[i] += speed_of(task, info)
            alive[i] = not terminated
        phase = phase + 2.0 * math.pi * gaits.frequency
    for env in envs:
        env.close()
    return total / (steps - warmup)


def _from_vector(theta: np.ndarray, dim: int) -> Gaits:
    """Rows [freq, amp (D), offset (D), bias (D)] as Gaits."""
    return Gaits(theta[:, 0].copy(), theta[:, 1: 1 + dim].copy(),
                 theta[:, 1 + dim: 1 + 2 * dim].copy(), theta[:, 1 + 2 * dim:].copy())


def cross_entropy_search(task, search: GaitSearch, dim: int, seed: int = 0, log=None
                         ) -> tuple[list[tuple[int, Gaits, float]], int]:
    """The best gait after each iteration, as (env steps spent, gait row, speed), and the
    total env steps. Samples are clipped to the parameter box (offsets wrap around)."""
    rng = np.random.default_rng(seed)
    lo = np.r_[search.frequency[0], np.zeros(dim), np.full(dim, -math.pi), np.full(dim, -search.bias)]
    hi = np.r_[search.frequency[1], np.ones(dim), np.full(dim, math.pi), np.full(dim, search.bias)]
    mean, std = (lo + hi) / 2, (hi - lo) / 4
    best_theta, best_speed = None, -math.inf
    history, spent = [], 0
    for it in range(search.iterations):
        theta = mean + std * rng.standard_normal((search.population, len(mean)))
        off = slice(1 + dim, 1 + 2 * dim)
        theta[:, off] = np.mod(theta[:, off] + math.pi, 2 * math.pi) - math.pi
        theta = np.clip(theta, lo, hi)
        speeds = gait_speeds(task, _from_vector(theta, dim), search.eval_steps, search.warmup,
                             seed=seed + it, same_start=True)
        spent += search.steps_per_iteration
        order = np.argsort(speeds)[::-1]
        if speeds[order[0]] > best_speed:
            best_theta, best_speed = theta[order[0]].copy(), float(speeds[order[0]])
        elite = theta[order[: search.elite]]
        mean = 0.5 * mean + 0.5 * elite.mean(axis=0)
        std = 0.5 * std + 0.5 * (elite.std(axis=0) + 0.02 * (hi - lo))
        history.append((spent, _from_vector(best_theta[None], dim), best_speed))
        if log is not None:
            log(f"iteration {it + 1}/{search.iterations}: best {best_speed:.3f} m/s, "
                f"iteration's best {speeds[order[0]]:.3f}, median {np.median(speeds):.3f}")
    return history, spent


def speed_table(task, base: Gaits, scale: str, search: GaitSearch, seed: int = 0
                ) -> tuple[np.ndarray, Gaits]:
    """Rows of `base` with its amplitude or frequency scaled 0..1, measured, and thinned to
    strictly increasing speeds (a row slower than one before it is dropped)."""
    if scale not in ("amplitude", "frequency"):
        raise ConfigError(f"gait table scale must be 'amplitude' or 'frequency', got {scale!r}")
    c = np.linspace(0.0, 1.0, search.table_rows)
    k = len(c)
    rows = Gaits(np.repeat(base.frequency, k), np.repeat(base.amplitude, k, axis=0),
                 np.repeat(base.offset, k, axis=0), np.repeat(base.bias, k, axis=0))
    if scale == "amplitude":
        rows = Gaits(rows.frequency, rows.amplitude * c[:, None], rows.offset, rows.bias)
    else:
        rows = Gaits(rows.frequency * c, rows.amplitude, rows.offset, rows.bias)
    speeds = gait_speeds(task, rows, search.eval_steps, search.warmup, seed=seed, same_start=True)
    keep, top = [], -math.inf
    for i, s in enumerate(speeds):
        if s > top + 1e-6:
            keep.append(i)
            top = s
    keep = np.array(keep)
    return speeds[keep], Gaits(rows.frequency[keep], rows.amplitude[keep], rows.offset[keep],
                               rows.bias[keep])


def search_gaits(task, search: GaitSearch, seed: int = 0, log=None) -> tuple[list[dict], dict]:
    """Search a task's gaits: the weights file's `policies` records and its `training` block."""
    from aegis.envs.tasks import observation_action_dims

    start = time.perf_counter()
    _, dim, _, _ = observation_action_dims(task)
    history, spent = cross_entropy_search(task, search, dim, seed, log)
    early = history[max(0, math.ceil(search.early_fraction * len(history)) - 1)]
    final = history[-1]
    records = []
    for (steps, base, _), scale, name in ((early, "amplitude", f"iter{history.index(early) + 1}"),
                                          (final, "frequency", "final"),
                                          (final, "amplitude", "final")):
        speeds, rows = speed_table(task, base, scale, search, seed)
        if len(speeds) < 2:
            raise ConfigError(f"gait search for {task.name}: the {name} gait's {scale} table "
                              f"has fewer than 2 rows of increasing speed")
        records.append(gait_record(f"{name}-{scale}", steps, speeds, rows))
    training = {"seed": seed, "steps": spent, "seconds": round(time.perf_counter() - start, 1),
                "method": "cross-entropy search of open-loop oscillator gaits, then amplitude "
                          "and frequency scaled 0..1 and each row's mean speed measured",
                "best_speed": round(final[2], 4),
                "search": {"frequency": list(search.frequency), "bias": search.bias,
                           "iterations": search.iterations, "population": search.population,
                           "elite": search.elite, "eval_steps": search.eval_steps,
                           "warmup": search.warmup, "table_rows": search.table_rows}}
    return records, training
