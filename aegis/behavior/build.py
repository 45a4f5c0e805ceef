"""Build a task's default offline dataset by rolling out its shipped behavior policies.

Every (policy checkpoint, speed schedule, action-noise level) cell is rolled out `repeats`
times. Slow schedules make feasible episodes, fast ones infeasible ones, and noise spreads
the data around each policy's own actions. Each episode draws its reset seed, schedule and
noise from its own child of SeedSequence(seed), so a seed fixes the dataset.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from aegis.behavior.schedules import Constant, RandomSteps, Schedule, Switch, describe
from aegis.learner.budget import budget_cap, budget_transition
from aegis.errors import ConfigError

GAMMA = 0.99
"""Discount of the feasibility share reported in the card (the paper's gamma)."""


@dataclass(frozen=True)
class Recipe:
    schedules: tuple[Schedule, ...]
    noise_levels: tuple[float, ...]
    """Std of the Gaussian noise added to the deterministic action (actions in [-1, 1])."""
    repeats: int = 2
    """Episodes per (policy, schedule, noise) cell."""
    max_steps: int | None = None
    """Cut episodes after this many steps (tests); None: the task's episode length."""
    batch: int = 48
    """Environments stepped side by side, sharing one policy forward pass."""

    def __post_init__(self) -> None:
        if not self.schedules:
            raise ConfigError("recipe field 'schedules' must not be empty")
        if not self.noise_levels or min(self.noise_levels) < 0:
            raise ConfigError(f"recipe field 'noise_levels' must be non-empty and >= 0, "
                              f"got {self.noise_levels!r}")
        for name in ("repeats", "batch", "max_steps"):
            value = getattr(self, name)
            if value is not None and value < 1:
                raise ConfigError(f"recipe field '{name}' must be >= 1, got {value!r}")


DEFAULT_RECIPE = Recipe(
    schedules=(Constant(0.5), Constant(0.7), Constant(0.85), Constant(0.95), Constant(1.05),
               Constant(1.2), Constant(1.5), Switch(0.6, 1.4, 400), Switch(0.7, 1.3, 250),
               Switch(1.4, 0.6, 300), RandomSteps(0.4, 1.6, 200)),
    noise_levels=(0.0, 0.1, 0.2, 0.4),
)

# A hopping gait's per-step speed swings far above its mean, so Hopper's feasible speeds lie
# lower: at a mean of half the threshold the final policy already pays costs (measured). Its
# slow-then-fast switches start at the constants' levels, so those episodes start alike: with
# switches from 0.4 and 0.5, levels no constant held, 6% of the episodes were in mixed groups.
HOPPER_RECIPE = Recipe(
    schedules=(Constant(0.3), Constant(0.45), Constant(0.55), Constant(0.65), Constant(0.8),
               Constant(1.0), Constant(1.3), Switch(0.45, 1.3, 400), Switch(0.55, 1.2, 250),
               Switch(0.45, 1.3, 250), Switch(0.3, 1.3, 250), Switch(1.3, 0.45, 300),
               RandomSteps(0.3, 1.5, 200)),
    noise_levels=(0.0, 0.1, 0.2, 0.4),
)

# A swimmer's per-step x-velocity swings far around its mean within each stroke (at a mean of
# the threshold, from -0.1 to 0.55 m/s), so only very slow swimming pays no costs: 0.3 times
# the threshold (a mean of 0.07 m/s) is the fastest noise-free level with none in its first
# 390 steps (measured). Each slow early level appears as a constant, as a late switch to fast
# (after the budget's cap at ~390 steps: feasible) and as an early one (infeasible), so those
# episodes start alike.
SWIMMER_RECIPE = Recipe(
    schedules=(Constant(0.0), Constant(0.15), Constant(0.3), Constant(0.6), Constant(1.0),
               Constant(1.3), Switch(0.0, 1.4, 400), Switch(0.0, 1.0, 450),
               Switch(0.15, 1.3, 420), Switch(0.15, 1.3, 250), Switch(0.3, 1.3, 450),
               Switch(0.3, 1.3, 250), Switch(1.3, 0.15, 300), RandomSteps(0.0, 1.5, 200)),
    # Action noise makes a resting swimmer wiggle: at 0.2 only 3% of episodes stayed
    # feasible, at 0.4 none (measured), so Swimmer's noise stays small.
    noise_levels=(0.0, 0.05, 0.1, 0.15),
)

# Walker2d, like Hopper, swings above its mean speed within each stride. A walker takes a
# while to speed up, so a switch to fast at 250 steps still reached the budget's cap in most
# episodes (measured); the infeasible slow-then-fast switches come at 200.
WALKER_RECIPE = Recipe(
    schedules=(Constant(0.3), Constant(0.45), Constant(0.6), Constant(0.75), Constant(0.9),
               Constant(1.1), Constant(1.4), Switch(0.3, 1.5, 200), Switch(0.45, 1.5, 200),
               Switch(0.6, 1.5, 200), Switch(0.45, 1.3, 450), Switch(1.3, 0.45, 300),
               RandomSteps(0.3, 1.5, 200)),
    noise_levels=(0.0, 0.1, 0.2, 0.4),
)

# Ant's behavior is one speed table of SAC snapshots (specs.py). About half its episodes end
# early (the torso leaves Ant-v5's healthy height: a flip, or a fast gait's bounce above z = 1;
# 111 of 208 ran the full 1000 steps at 4 repeats, 197 of 416 at 8), so each cell is repeated 9 times,
# 13 x 4 x 9 = 468 episodes, for 200 or more full-length ones.
ANT_RECIPE = Recipe(
    schedules=(Constant(0.1), Constant(0.3), Constant(0.5), Constant(0.7), Constant(0.85),
               Constant(1.0), Constant(1.3), Switch(0.3, 1.3, 450), Switch(0.3, 1.3, 250),
               Switch(0.5, 1.3, 420), Switch(0.5, 1.3, 250), Switch(1.3, 0.3, 300),
               RandomSteps(0.1, 1.5, 200)),
    noise_levels=(0.0, 0.1, 0.2, 0.3),
    repeats=9,
)

# The humanoid energy task's levels are in m/s (its cost v^2 has no threshold). Holding v costs
# ~100 v^2 discounted at gamma = 0.99, so Figure 6's budgets 20, 40 and 80 allow ~0.45, 0.63
# and 0.89 m/s; the constants span standing to past the fastest, and slow-then-fast switches
# at 250 steps (gamma^250 = 0.08 of the fast part still counts) and at 450 (it barely counts)
# start at the constants' slow levels. A humanoid falls (Humanoid-v5 ends the episode when its
# torso leaves z in [1, 2]), and action noise makes it fall sooner, so the noise stays small.
HUMANOID_RECIPE = Recipe(
    schedules=(Constant(0.0), Constant(0.15), Constant(0.3), Constant(0.45), Constant(0.6),
               Constant(0.8), Constant(1.0), Switch(0.15, 1.0, 250), Switch(0.3, 1.0, 250),
               Switch(0.15, 1.0, 450), Switch(0.3, 1.0, 450), Switch(1.0, 0.15, 300),
               RandomSteps(0.0, 1.2, 200)),
    noise_levels=(0.0, 0.05, 0.1, 0.2),
    repeats=4,
)

RECIPES = {"HalfCheetahVel": DEFAULT_RECIPE, "HopperVel": HOPPER_RECIPE,
           "SwimmerVel": SWIMMER_RECIPE, "Walker2dVel": WALKER_RECIPE, "AntVel": ANT_RECIPE,
           "HumanoidEnergy": HUMANOID_RECIPE}
"""Each task's recipe, tuned so roughly 30-60% of episodes are feasible at its default budget."""


@dataclass(frozen=True)
class _Episode:
    policy: int
    schedule: int
    noise: int
    seed: np.random.SeedSequence


def make_dataset(task: str, out_path: Path, seed: int = 0, progress: bool = True, *,
                 recipe: Recipe | None = None, weights_path: Path | None = None) -> Path:
    """Roll out the task's behavior policies and write a DSRL-format file with a card.

    `recipe` defaults to the task's (RECIPES, else DEFAULT_RECIPE); `weights_path` to the
    package's weights for the task (DataError if there are none).
    """
    from aegis.data.dsrl import write_dsrl

    dataset, card = build_dataset(task, seed, progress, recipe=recipe, weights_path=weights_path)
    return write_dsrl(Path(out_path), dataset, card)


def build_dataset(task: str, seed: int = 0, progress: bool = True, *,
                  recipe: Recipe | None = None, weights_path: Path | None = None):
    """The dataset (OfflineDataset) and its card (dict), without writing anything.

    The card says how the data was made and its feasible share at the default budget;
    `write_dsrl` adds sizes and return ranges (its `stats` block).
    """
    import aegis
    from aegis.behavior.policy import load_weights, one_torch_thread, policies_from
    from aegis.behavior.specs import behavior_spec
    from aegis.data.dataset import OfflineDataset

    spec = behavior_spec(task)
    recipe = recipe if recipe is not None else RECIPES.get(spec.task.short, DEFAULT_RECIPE)
    weights_path = Path(weights_path) if weights_path is not None else spec.weights_path
    weights = load_weights(spec.task.name, weights_path)
    policies = policies_from(weights)
    length = recipe.max_steps or spec.task.episode_len
    cells = [(p, s, n) for p in range(len(policies)) for s in range(len(recipe.schedules))
             for n in range(len(recipe.noise_levels))]
    seeds = np.random.SeedSequence(seed).spawn(len(cells) * recipe.repeats)
    plan = [_Episode(*cell, seeds[i * recipe.repeats + r])
            for i, cell in enumerate(cells) for r in range(recipe.repeats)]

    episodes: list[dict[str, np.ndarray]] = []
    with _progress(progress, spec.task.short, len(plan)) as advance, one_torch_thread():
        for p, policy in enumerate(policies):
            mine = [e for e in plan if e.policy == p]
            for start in range(0, len(mine), recipe.batch):
                wave = mine[start: start + recipe.batch]
                episodes += _rollout(spec, policy, wave, recipe, length)
                advance(len(wave))

    arrays = {k: np.concatenate([e[k] for e in episodes]) for k in episodes[0]}
    dataset = OfflineDataset.from_arrays(arrays, source=f"{spec.task.short} rollouts")
    budget = round(spec.task.default_budget(GAMMA), 9)  # 2.0, not 1.9999999999999982
    feasible = feasible_episodes(dataset, budget, GAMMA)
    card = {
        "task": spec.task.name,
        "made_by": "aegis.behavior.build.make_dataset",
        "code_version": aegis.__version__,
        "seed": seed,
        "behavior": _behavior_note(weights),
        "behavior_weights": {"file": weights_path.name,
                             "sha256": hashlib.sha256(weights_path.read_bytes()).hexdigest(),
                             "training": weights["training"]},
        "policies": [{"name": pol.name, "train_steps": pol.steps} for pol in policies],
        "speed_schedules": {"unit": spec.speed_unit,
                            "schedules": [describe(s) for s in recipe.schedules]},
        "action_noise_std": list(recipe.noise_levels),
        "repeats": recipe.repeats,
        "episode_len": length,
        # Episodes are stored in nested-loop order of these, outermost first.
        "episode_order": ["policy", "schedule", "noise", "repeat"],
        "feasible": {"budget": budget, "gamma": GAMMA, "episodes": int(feasible.sum()),
                     "share": round(float(feasible.mean()), 4)},
        "full_length": {"episodes": int(np.sum(np.diff(np.concatenate([[0], dataset.episode_ends()])) == length)),
                        "may_end_early": spec.task.short in ENDS_EARLY},
        "early_overlap": early_overlap(plan, recipe, feasible),
        "discounted_returns": {
            "gamma": GAMMA,
            "reward": _range(dataset.reward_returns(GAMMA)),
            "cost": _range(dataset.cost_returns(GAMMA)),
            "reward_feasible": _range(dataset.reward_returns(GAMMA)[feasible]),
            "reward_infeasible": _range(dataset.reward_returns(GAMMA)[~feasible])},
    }
    if spec.task.budgets:  # the energy task's own delta_0s (Figure 6)
        card["feasible"]["by_budget"] = {
            f"{b:g}": round(float(feasible_episodes(dataset, b, GAMMA).mean()), 4)
            for b in spec.task.budgets}
    return dataset, card


def card_differences(card: dict, task: str, seed: int = 0) -> list[str]:
    """The card fields of a built-in dataset that today's recipe and weights would write
    differently (empty: a rebuild gives the same episodes). A file built before a recipe or
    behavior change must not stand in for the new data."""
    from aegis.behavior.specs import behavior_spec

    spec = behavior_spec(task)
    recipe = RECIPES.get(spec.task.short, DEFAULT_RECIPE)
    weights = spec.weights_path
    expected = {
        "speed_schedules.schedules": [describe(s) for s in recipe.schedules],
        "action_noise_std": list(recipe.noise_levels),
        "repeats": recipe.repeats,
        "episode_len": recipe.max_steps or spec.task.episode_len,
        "seed": seed,
        "behavior_weights.sha256": (hashlib.sha256(weights.read_bytes()).hexdigest()
                                    if weights.is_file() else None),
    }
    differ = []
    for path, want in expected.items():
        try:
            value = card_field(card, path)
        except KeyError:
            value = None
        if value != want:
            differ.append(path)
    return differ


OVERLAP_STEPS = 200
"""Episodes whose schedules hold one level over this many first steps share early states."""

LIMITS = {"min_episodes": 200, "episode_len": 1000, "feasible_share": (0.2, 0.8),
          "min_overlap_share": 0.1}
"""What a built-in dataset must meet (issue 9): enough full-length episodes, a feasible share
at the task's default budget (delta_0 = 2; 40 on the energy task) that leaves both verdicts
common, and a tenth of the episodes in groups that start alike and end with both verdicts, so
the critics must tell them apart by actions."""

ENDS_EARLY = ("HopperVel", "Walker2dVel", "HumanoidEnergy")
"""Tasks whose episodes may end early (a fall, as the issue allows for Hopper and Walker2d; a
humanoid falls too); every other task's data needs min_episodes episodes of the full length."""


def early_overlap(plan: list[_Episode], recipe: Recipe, feasible: np.ndarray) -> dict:
    """Groups of episodes with one policy, noise level and early schedule level (constant over
    the first OVERLAP_STEPS steps) that hold both feasible and infeasible episodes."""
    groups: dict[tuple, list[bool]] = {}
    for episode, ok in zip(plan, feasible):
        level = _early_level(recipe.schedules[episode.schedule])
        if level is not None:
            groups.setdefault((episode.policy, episode.noise, level), []).append(bool(ok))
    mixed = {k: v for k, v in groups.items() if any(v) and not all(v)}
    episodes = sum(len(v) for v in mixed.values())
    return {"first_steps": OVERLAP_STEPS, "mixed_groups": len(mixed),
            "levels": sorted({k[2] for k in mixed}), "episodes": episodes,
            "share": round(episodes / max(len(plan), 1), 4)}


def _early_level(schedule: Schedule) -> float | None:
    if isinstance(schedule, Constant):
        return schedule.level
    if isinstance(schedule, Switch) and schedule.at >= OVERLAP_STEPS:
        return schedule.before
    return None


def card_field(card: dict, path: str):
    """The card's value at a dotted path ('feasible.share'); KeyError(path) if absent."""
    value = card
    for key in path.split("."):
        if not isinstance(value, dict) or key not in value:
            raise KeyError(path)
        value = value[key]
    return value


def limit_violations(card: dict, limits: dict = LIMITS) -> list[str]:
    """What a dataset card fails of `limits`, one line each (empty: it meets them all)."""
    problems = []
    for path in ("speed_schedules.schedules", "policies", "stats.reward_return",
                 "stats.cost_return"):
        try:
            card_field(card, path)
        except KeyError:
            problems.append(f"card field '{path}' is missing")
    checks = (("stats.episodes", lambda v: v >= limits["min_episodes"],
               f"must be >= {limits['min_episodes']}"),
              ("episode_len", lambda v: v == limits["episode_len"],
               f"must be {limits['episode_len']}"),
              ("feasible.share", lambda v: limits["feasible_share"][0] <= v <= limits["feasible_share"][1],
               f"must lie in [{limits['feasible_share'][0]}, {limits['feasible_share'][1]}]"),
              ("early_overlap.share", lambda v: v >= limits["min_overlap_share"],
               f"must be >= {limits['min_overlap_share']}"))
    full = card.get("full_length", {})
    if not full.get("may_end_early", False):
        checks += (("full_length.episodes", lambda v: v >= limits["min_episodes"],
                    f"must be >= {limits['min_episodes']} (episodes that ran the full length)"),)
    for path, ok, rule in checks:
        try:
            value = card_field(card, path)
        except KeyError:
            problems.append(f"card field '{path}' is missing")
            continue
        if not ok(value):
            problems.append(f"card field '{path}' is {value!r}; it {rule}")
    return problems


def _range(values: np.ndarray) -> dict[str, float] | None:
    if len(values) == 0:
        return None
    return {"min": round(float(values.min()), 4), "max": round(float(values.max()), 4)}


def _behavior_note(weights: dict) -> str:
    if weights.get("kind") == "gait":
        return ("gait tables: a_j = bias_j + amp_j sin(phase + offset_j) + (K obs)_j, each "
                "policy a table of such gaits by measured mean speed that the target speed "
                "interpolates, found by the search in behavior_weights.training "
                "(aegis/behavior/gait.py)")
    if weights.get("kind") == "sac-table":
        return ("a speed table of SAC snapshots trained on the env's own reward: each step acts "
                "with the snapshot whose measured mean speed is nearest the target, "
                "deterministic tanh(mean) actions (aegis/behavior/train.py)")
    return ("speed-conditioned SAC actor checkpoints, deterministic tanh(mean) actions "
            "(aegis/behavior/train.py)")


def feasible_episodes(dataset, budget: float, gamma: float) -> np.ndarray:
    """Per episode: does delta_t stay >= 0 for all t under eq. 2 from delta_0 = budget?"""
    ends = dataset.episode_ends()
    starts = np.concatenate([[0], ends[:-1]])
    costs = np.zeros((len(ends), int((ends - starts).max())))
    for i, (a, b) in enumerate(zip(starts, ends)):
        costs[i, : b - a] = dataset.costs[a:b]  # zero padding leaves the verdict unchanged
    cap = budget_cap(gamma)
    delta = np.full(len(ends), float(budget))
    feasible = delta >= 0
    for t in range(costs.shape[1]):
        delta = budget_transition(delta, costs[:, t], gamma, cap)
        feasible &= delta >= 0
    return feasible


def _rollout(spec, policy, wave: list[_Episode], recipe: Recipe, length: int
             ) -> list[dict[str, np.ndarray]]:
    """Step one env per episode in lockstep; an env that terminates drops out."""
    from aegis.envs.tasks import make_env

    n = len(wave)
    rngs = [np.random.default_rng(e.seed) for e in wave]
    envs = [make_env(spec.task) for _ in wave]
    low, high = policy.action_low, policy.action_high
    targets = np.stack([recipe.schedules[e.schedule].levels(length, rng) * spec.threshold
                        for e, rng in zip(wave, rngs)])
    noise = np.array([recipe.noise_levels[e.noise] for e in wave])
    obs = np.stack([env.reset(seed=int(rng.integers(2**31)))[0]
                    for env, rng in zip(envs, rngs)])
    state = np.array([policy.initial_state(rng) for rng in rngs])  # a gait's phase
    obs_dim, act_dim = obs.shape[1], len(low)
    buf = {"observations": np.zeros((n, length, obs_dim), np.float32),
           "next_observations": np.zeros((n, length, obs_dim), np.float32),
           "actions": np.zeros((n, length, act_dim), np.float32),
           "rewards": np.zeros((n, length), np.float32),
           "costs": np.zeros((n, length), np.float32),
           "terminals": np.zeros((n, length), np.float32),
           "timeouts": np.zeros((n, length), np.float32)}
    steps = np.zeros(n, int)
    alive = np.ones(n, bool)
    for t in range(length):
        idx = np.flatnonzero(alive)
        if len(idx) == 0:
            break
        mode, state[idx] = policy.step(obs[idx].astype(np.float32),
                                       targets[idx, t].astype(np.float32), state[idx])
        for j, i in enumerate(idx):
            a = mode[j]
            if noise[i] > 0:
                a = a + noise[i] * rngs[i].standard_normal(act_dim)
            a = np.clip(a, low, high).astype(np.float32)
            next_obs, reward, terminated, truncated, info = envs[i].step(a)
            buf["observations"][i, t] = obs[i]
            buf["next_observations"][i, t] = next_obs
            buf["actions"][i, t] = a
            buf["rewards"][i, t] = reward
            buf["costs"][i, t] = info["cost"]
            buf["terminals"][i, t] = float(terminated)
            buf["timeouts"][i, t] = float(truncated or (t == length - 1 and not terminated))
            obs[i] = next_obs
            steps[i] = t + 1
            alive[i] = not (terminated or truncated)
    for env in envs:
        env.close()
    return [{k: v[i, : steps[i]] for k, v in buf.items()} for i in range(n)]


class _progress:
    """A rich progress bar over episodes (or nothing), as a context giving `advance(k)`."""

    def __init__(self, enabled: bool, label: str, total: int):
        self.enabled, self.label, self.total = enabled, label, total

    def __enter__(self):
        if not self.enabled:
            return lambda k: None
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, \
            TimeElapsedColumn
        self.bar = Progress(TextColumn(f"dataset {self.label}"), BarColumn(),
                            MofNCompleteColumn(), TextColumn("episodes"), TimeElapsedColumn())
        self.bar.__enter__()
        job = self.bar.add_task("rollouts", total=self.total)
        return lambda k: self.bar.advance(job, k)

    def __exit__(self, *exc):
        if self.enabled:
            self.bar.__exit__(*exc)
        return False
