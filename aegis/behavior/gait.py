"""Gait controllers as behavior policies, for tasks where a searched controller is simpler and
more reliable than a speed-conditioned SAC agent (Swimmer: SAC at gamma 0.99 is reported to
stall at a return of ~40-50, a fifth of its threshold speed).

A gait sets each joint's action as an oscillator plus linear feedback on the observation,

    a_j = bias_j + amp_j sin(phi + offset_j) + sum_i K_ji obs_i,

the phase phi advancing 2 pi freq per environment step (freq in cycles per step). K = 0 is an
open-loop oscillator; amp = 0 a linear policy, whose limit cycle is the gait. A policy is a
table of gaits ordered by their measured mean speed: a target speed v* takes the parameters
interpolated between the two rows around it, so a schedule's speed change moves the parameters
while the phase runs on without a jump. Targets beyond the table clamp to its ends.

The tables come from a search (`search_gaits`), by one of two methods:

- "ars": augmented random search (Mania et al., 2018, V1: no observation normalization) of a
  linear policy K. On Swimmer it reaches ~0.35 m/s in ~50 iterations where open-loop
  oscillators found by the cross-entropy method made 0.10-0.17 m/s over an episode: they turn
  slowly and swim off the x-axis (measured). Tables: K scaled 0..1 for an early iterate (the
  first within 70% of the final speed) and the final one, and the path of the search's
  iterates itself.
- "cem": the cross-entropy method over an oscillator's frequency, amplitudes, offsets and
  biases. Tables: an early iteration's best gait scaled by amplitude, the final gait scaled by
  frequency and by amplitude.

The three tables move differently at the same speed, which widens the data's state
distribution the way the SAC agents' earlier checkpoints do.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from aegis.action_scaling import to_bounds
from aegis.errors import ConfigError

KIND = "gait"
"""The `kind` of a weights file holding gait tables (SAC files have no kind)."""

TABLE_KEYS = ("speed", "frequency", "amplitude", "offset", "bias", "feedback")
METHODS = ("ars", "cem")
_METHOD_NOTES = {"ars": "augmented random search (V1) of a linear feedback policy",
                 "cem": "cross-entropy search of open-loop oscillators"}
EARLY_SPEED = 0.7
"""The early table's gait is the search's first to reach this share of its final speed."""


@dataclass(frozen=True)
class GaitSearch:
    """How a task's gaits are searched for and measured."""

    method: str = "cem"
    """'ars' (a linear feedback policy) or 'cem' (an open-loop oscillator)."""
    frequency: tuple[float, float] = (0.01, 0.1)
    """cem: range of the oscillator frequency, in cycles per environment step."""
    bias: float = 0.3
    """cem: joint biases (actions in [-1, 1]) are searched in [-bias, bias]."""
    iterations: int = 20
    population: int = 24
    """Controllers evaluated per iteration (ars: two per direction, + and -)."""
    elite: int = 6
    """cem: the best of an iteration that the next sampling distribution is fitted to;
    ars: the directions (of population / 2) whose better side is best, used in the step."""
    step_size: float = 0.02
    """ars: the step along the reward-weighted directions, divided by the returns' std."""
    noise: float = 0.03
    """ars: std of the exploration directions."""
    eval_steps: int = 400
    """Steps per evaluation; the mean speed is taken over [warmup, eval_steps)."""
    starts: int = 1
    """cem: resets each candidate is evaluated from (its score is the mean), so the search
    favours gaits that work from any start over one that suits a single reset."""
    warmup: int = 150
    table_rows: int = 11
    """Scales 0 .. 1 (this many) of the scaled parameter in each table."""

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise ConfigError(f"gait field 'method' must be one of {', '.join(METHODS)}, "
                              f"got {self.method!r}")
        low, high = self.frequency
        if not 0 < low < high <= 0.5:
            raise ConfigError(f"gait field 'frequency' must satisfy 0 < low < high <= 0.5 "
                              f"cycles per step, got {self.frequency!r}")
        for name, least in (("iterations", 1), ("population", 2), ("elite", 1),
                            ("eval_steps", 1), ("table_rows", 2), ("starts", 1)):
            if getattr(self, name) < least:
                raise ConfigError(f"gait field '{name}' must be >= {least}, "
                                  f"got {getattr(self, name)!r}")
        most = self.population // 2 if self.method == "ars" else self.population
        if self.elite > most:
            raise ConfigError(f"gait field 'elite' ({self.elite}) must not exceed {most} "
                              f"for method '{self.method}' with population {self.population}")
        if not 0 <= self.warmup < self.eval_steps:
            raise ConfigError(f"gait field 'warmup' must lie in [0, eval_steps), got {self.warmup!r}")
        if not 0 <= self.bias <= 1:
            raise ConfigError(f"gait field 'bias' must lie in [0, 1], got {self.bias!r}")
        for name in ("step_size", "noise"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"gait field '{name}' must be > 0, got {getattr(self, name)!r}")

    @property
    def steps_per_iteration(self) -> int:
        return self.population * self.eval_steps


@dataclass(frozen=True)
class Gaits:
    """Gait parameters, one row per gait: frequency (K,), amplitude, offset, bias (K, D),
    feedback (K, D, obs_dim)."""

    frequency: np.ndarray
    amplitude: np.ndarray
    offset: np.ndarray
    bias: np.ndarray
    feedback: np.ndarray

    @classmethod
    def open_loop(cls, frequency, amplitude, offset, bias, obs_dim: int) -> Gaits:
        frequency = np.asarray(frequency, dtype=np.float64)
        amplitude = np.asarray(amplitude, dtype=np.float64)
        return cls(frequency, amplitude, np.asarray(offset, dtype=np.float64),
                   np.asarray(bias, dtype=np.float64), np.zeros((*amplitude.shape, obs_dim)))

    @classmethod
    def linear(cls, feedback: np.ndarray) -> Gaits:
        k, d, _ = feedback.shape
        return cls(np.zeros(k), np.zeros((k, d)), np.zeros((k, d)), np.zeros((k, d)),
                   np.asarray(feedback, dtype=np.float64))

    def __len__(self) -> int:
        return len(self.frequency)

    def fields(self) -> tuple[np.ndarray, ...]:
        return (self.frequency, self.amplitude, self.offset, self.bias, self.feedback)

    def actions(self, phase: np.ndarray, obs: np.ndarray) -> np.ndarray:
        """Actions in [-1, 1], (K, D), at each row's phase (K,) and observation (K, obs_dim)."""
        a = self.bias + self.amplitude * np.sin(phase[:, None] + self.offset)
        a = a + np.einsum("kdo,ko->kd", self.feedback, np.asarray(obs, dtype=np.float64))
        return np.clip(a, -1.0, 1.0)

    def take(self, rows) -> Gaits:
        return Gaits(*(v[rows] for v in self.fields()))

    def repeat(self, k: int) -> Gaits:
        """Row 0 repeated k times."""
        return Gaits(*(np.repeat(v[:1], k, axis=0) for v in self.fields()))

    def scaled(self, field: str, c: np.ndarray) -> Gaits:
        """Row 0 repeated len(c) times with `field` multiplied by c."""
        rows = self.repeat(len(c))
        value = getattr(rows, field)
        return Gaits(**{**dict(zip(("frequency", "amplitude", "offset", "bias", "feedback"),
                                   rows.fields())),
                        field: value * c.reshape((-1,) + (1,) * (value.ndim - 1))})


@dataclass(frozen=True)
class GaitPolicy:
    """A speed table of gaits, acting for a batch of environments."""

    name: str
    steps: int
    """Environment steps the search had spent when this table's gait was found."""
    speed: np.ndarray
    """Measured mean speed of each row (K,), strictly increasing (one row: a single gait)."""
    gaits: Gaits
    action_low: np.ndarray
    action_high: np.ndarray

    def initial_state(self, rng: np.random.Generator) -> float:
        """A uniformly random starting phase."""
        return float(rng.uniform(0.0, 2.0 * math.pi))

    def at(self, target_speed: np.ndarray) -> Gaits:
        """The gaits interpolated at each target speed (B,)."""
        k = len(self.speed)
        if k == 1:
            return Gaits(*(np.repeat(v, len(target_speed), axis=0) for v in self.gaits.fields()))
        u = np.interp(target_speed, self.speed, np.arange(k, dtype=np.float64))
        i = np.minimum(np.floor(u).astype(int), k - 2)
        w = u - i

        def mix(v: np.ndarray) -> np.ndarray:
            wv = w.reshape((-1,) + (1,) * (v.ndim - 1))
            return (1 - wv) * v[i] + wv * v[i + 1]

        return Gaits(*(mix(v) for v in self.gaits.fields()))

    def step(self, obs: np.ndarray, target_speed: np.ndarray, phase: np.ndarray
             ) -> tuple[np.ndarray, np.ndarray]:
        """Actions (B, act_dim) in the env's bounds and the next phases (B,)."""
        gaits = self.at(np.asarray(target_speed, dtype=np.float64))
        a = gaits.actions(np.asarray(phase, dtype=np.float64), obs)
        next_phase = np.mod(phase + 2.0 * math.pi * gaits.frequency, 2.0 * math.pi)
        return to_bounds(a, self.action_low, self.action_high), next_phase


def gait_record(name: str, steps: int, speed: np.ndarray, gaits: Gaits) -> dict:
    """The fp16 form of one table, as stored in the weights file."""
    import torch

    values = dict(zip(TABLE_KEYS, (speed, *gaits.fields())))
    return {"name": name, "steps": int(steps),
            "state": {k: torch.as_tensor(np.asarray(v), dtype=torch.float16).clone()
                      for k, v in values.items()}}


def gait_policies_from(weights: dict) -> list[GaitPolicy]:
    """The tables of a gait weights dict, in search order, as float64 policies."""
    low = np.asarray(weights["action_low"], dtype=np.float32)
    high = np.asarray(weights["action_high"], dtype=np.float32)
    policies = []
    for record in weights["policies"]:
        v = [record["state"][k].double().numpy() for k in TABLE_KEYS]
        policies.append(GaitPolicy(record["name"], record["steps"], v[0], Gaits(*v[1:]),
                                   low, high))
    return policies


# ---- the search -----------------------------------------------------------------------------

def gait_speeds(task, gaits: Gaits, steps: int, warmup: int, seed: int = 0,
                same_start: bool = False, reset_seeds: np.ndarray | None = None) -> np.ndarray:
    """Mean speed over steps [warmup, steps) of each gait (phase 0 at reset, no noise), all
    rows stepped as one batch. Row i's env is reset with reset_seeds[i] if given, else with
    seed + i, or with `seed` for every row if `same_start` (rows then differ by their gait
    only). An env that terminates counts its remaining steps as speed 0."""
    if reset_seeds is None:
        reset_seeds = np.full(len(gaits), seed) if same_start else seed + np.arange(len(gaits))
    from aegis.envs.tasks import make_env

    envs = [make_env(task) for _ in range(len(gaits))]
    low, high = envs[0].action_space.low, envs[0].action_space.high
    obs = np.stack([env.reset(seed=int(s))[0] for env, s in zip(envs, reset_seeds)])
    phase = np.zeros(len(gaits))
    alive = np.ones(len(gaits), bool)
    total = np.zeros(len(gaits))
    for t in range(steps):
        a = to_bounds(gaits.actions(phase, obs), low, high).astype(np.float32)
        for i, env in enumerate(envs):
            if not alive[i]:
                continue
            obs[i], _, terminated, _, info = env.step(a[i])
            if t >= warmup:
                total[i] += task.speed(info)
            alive[i] = not terminated
        phase = phase + 2.0 * math.pi * gaits.frequency
    for env in envs:
        env.close()
    return total / (steps - warmup)


History = list[tuple[int, Gaits, float]]
"""Per iteration: env steps spent so far, the iteration's gait (one row) and its speed."""


def ars_search(task, search: GaitSearch, obs_dim: int, dim: int, seed: int = 0, log=None
               ) -> tuple[History, int]:
    """Augmented random search (V1) of a linear policy from K = 0. Each iteration's speed is
    the mean over its 2N perturbed policies (an estimate of the iterate's own)."""
    rng = np.random.default_rng(seed)
    n = search.population // 2
    k = np.zeros((dim, obs_dim))
    history, spent = [], 0
    for it in range(search.iterations):
        delta = rng.standard_normal((n, dim, obs_dim))
        trial = np.concatenate([k + search.noise * delta, k - search.noise * delta])
        speeds = gait_speeds(task, Gaits.linear(trial), search.eval_steps, search.warmup,
                             seed=seed + it, same_start=True)
        spent += search.steps_per_iteration
        plus, minus = speeds[:n], speeds[n:]
        top = np.argsort(np.maximum(plus, minus))[::-1][: search.elite]
        sd = np.concatenate([plus[top], minus[top]]).std() + 1e-8
        k = k + search.step_size / (search.elite * sd) * np.einsum(
            "n,ndo->do", plus[top] - minus[top], delta[top])
        history.append((spent, Gaits.linear(k[None].copy()), float(speeds.mean())))
        if log is not None:
            log(f"ars iteration {it + 1}/{search.iterations}: speed {speeds.mean():.3f} m/s "
                f"(best direction {speeds.max():.3f})")
    return history, spent


def cem_search(task, search: GaitSearch, obs_dim: int, dim: int, seed: int = 0, log=None
               ) -> tuple[History, int]:
    """The cross-entropy method over open-loop oscillators; each iteration keeps the best gait
    so far. Samples are clipped to the parameter box (offsets wrap around)."""
    rng = np.random.default_rng(seed)
    lo = np.r_[search.frequency[0], np.zeros(dim), np.full(dim, -math.pi), np.full(dim, -search.bias)]
    hi = np.r_[search.frequency[1], np.ones(dim), np.full(dim, math.pi), np.full(dim, search.bias)]
    mean, std = (lo + hi) / 2, (hi - lo) / 4
    off = slice(1 + dim, 1 + 2 * dim)

    def gaits(theta: np.ndarray) -> Gaits:
        return Gaits.open_loop(theta[:, 0], theta[:, 1: 1 + dim], theta[:, off],
                               theta[:, 1 + 2 * dim:], obs_dim)

    best_theta, best_speed = None, -math.inf
    history, spent = [], 0
    for it in range(search.iterations):
        theta = mean + std * rng.standard_normal((search.population, len(mean)))
        theta[:, off] = np.mod(theta[:, off] + math.pi, 2 * math.pi) - math.pi
        theta = np.clip(theta, lo, hi)
        # Every candidate starts from the same `starts` resets; its score is their mean.
        starts = np.repeat(seed + it * search.starts + np.arange(search.starts), len(theta))
        speeds = gait_speeds(task, gaits(np.tile(theta, (search.starts, 1))), search.eval_steps,
                             search.warmup, reset_seeds=starts)
        speeds = speeds.reshape(search.starts, len(theta)).mean(axis=0)
        spent += search.steps_per_iteration * search.starts
        order = np.argsort(speeds)[::-1]
        if speeds[order[0]] > best_speed:
            best_theta, best_speed = theta[order[0]].copy(), float(speeds[order[0]])
        elite = theta[order[: search.elite]]
        mean = 0.5 * mean + 0.5 * elite.mean(axis=0)
        std = 0.5 * std + 0.5 * (elite.std(axis=0) + 0.02 * (hi - lo))
        history.append((spent, gaits(best_theta[None]), best_speed))
        if log is not None:
            log(f"cem iteration {it + 1}/{search.iterations}: best {best_speed:.3f} m/s, "
                f"iteration's best {speeds[order[0]]:.3f}, median {np.median(speeds):.3f}")
    return history, spent


def increasing(speeds: np.ndarray, rows: Gaits) -> tuple[np.ndarray, Gaits]:
    """The rows, in order, that are faster than every row before them."""
    keep, top = [], -math.inf
    for i, s in enumerate(speeds):
        if s > top + 1e-6:
            keep.append(i)
            top = s
    keep = np.array(keep)
    return speeds[keep], rows.take(keep)


def speed_table(task, base: Gaits, scale: str, search: GaitSearch, seed: int = 0
                ) -> tuple[np.ndarray, Gaits]:
    """Rows of `base` with one parameter (amplitude, frequency or feedback) scaled 0..1,
    measured, and thinned to strictly increasing speeds."""
    if scale not in ("amplitude", "frequency", "feedback"):
        raise ConfigError(f"gait table scale must be 'amplitude', 'frequency' or 'feedback', "
                          f"got {scale!r}")
    rows = base.scaled(scale, np.linspace(0.0, 1.0, search.table_rows))
    speeds = gait_speeds(task, rows, search.eval_steps, search.warmup, seed=seed, same_start=True)
    return increasing(speeds, rows)


def path_table(task, history: History, search: GaitSearch, seed: int = 0
               ) -> tuple[np.ndarray, Gaits]:
    """The search's start (all parameters 0: at rest) and iterates as rows, measured and
    thinned to strictly increasing speeds."""
    start = Gaits(*(np.zeros_like(v) for v in history[0][1].fields()))
    rows = Gaits(*(np.concatenate(v) for v in zip(start.fields(),
                                                  *(g.fields() for _, g, _ in history))))
    speeds = gait_speeds(task, rows, search.eval_steps, search.warmup, seed=seed, same_start=True)
    return increasing(speeds, rows)


def search_gaits(task, search: GaitSearch, seed: int = 0, log=None) -> tuple[list[dict], dict]:
    """Search a task's gaits: the weights file's `policies` records and its `training` block."""
    from aegis.envs.tasks import observation_action_dims

    start = time.perf_counter()
    obs_dim, dim, _, _ = observation_action_dims(task)
    run = ars_search if search.method == "ars" else cem_search
    history, spent = run(task, search, obs_dim, dim, seed, log)
    final = history[-1]
    early_at = next(i for i, h in enumerate(history) if h[2] >= EARLY_SPEED * final[2])
    early = history[early_at]
    if search.method == "ars":
        plan = ((early, "feedback", f"iter{early_at + 1}"), (final, "feedback", "final"),
                (final, "path", "search"))
    else:
        plan = ((early, "amplitude", f"iter{early_at + 1}"), (final, "frequency", "final"),
                (final, "amplitude", "final"))
    records = []
    for (steps, base, _), scale, name in plan:
        if scale == "path":
            speeds, rows = path_table(task, history, search, seed)
        else:
            speeds, rows = speed_table(task, base, scale, search, seed)
        records.append(gait_record(f"{name}-{scale}", steps, speeds, rows))
        if log is not None:
            log(f"table {name}-{scale}: {len(speeds)} rows, speeds {speeds.min():.3f} to "
                f"{speeds.max():.3f} m/s")
    training = {"seed": seed, "steps": spent, "seconds": round(time.perf_counter() - start, 1),
                "method": f"{_METHOD_NOTES[search.method]}, then tables of gaits by measured "
                          f"mean speed (aegis/behavior/gait.py)",
                "final_speed": round(final[2], 4),
                "search": {"method": search.method, "iterations": search.iterations,
                           "population": search.population, "elite": search.elite,
                           "step_size": search.step_size, "noise": search.noise,
                           "frequency": list(search.frequency), "bias": search.bias,
                           "eval_steps": search.eval_steps, "warmup": search.warmup,
                           "starts": search.starts,
                           "table_rows": search.table_rows}}
    return records, training
