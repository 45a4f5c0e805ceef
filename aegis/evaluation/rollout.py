"""Run a policy for several initial budgets delta_0, many episodes side by side (paper §5.1).

All budgets x episodes run together in one batch, one environment per episode in a plain
list. A list, not gymnasium's SyncVectorEnv: the vector env resets finished sub-envs on its
own, while here Hopper and Walker2d episodes that terminate early must simply drop out (they
are masked and no longer stepped or passed to the policy), and only live episodes are sent to
`policy.act`, once per step.

Seeds: episode e (0 <= e < episodes) of every budget resets its environment with seed + e, so
all budgets start from the same initial states and differ only in delta_0 (and in the
policy's own randomness, which the policy seeds itself).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import gymnasium as gym
import numpy as np

from aegis.learner.budget import budget_cap, budget_transition
from aegis.envs.tasks import TaskSpec, get_task, make_env
from aegis.errors import ConfigError
from aegis.evaluation.policy import Policy
from aegis.evaluation.report import EpisodeResults, EvaluationReport, StepTrace


def evaluate(policy: Policy, task: str | TaskSpec, budgets: Sequence[float] | None = None,
             episodes: int = 10, gamma: float = 0.99, seed: int = 0,
             return_range: tuple[float, float] | None = None, progress: bool = False,
             env_factory: Callable[[], gym.Env] | None = None) -> EvaluationReport:
    """Evaluate `policy` from each initial budget in `budgets` for `episodes` episodes.

    budgets: the delta_0 values; empty or None means the task's evaluation_budgets(gamma):
    20 / (L (1 - gamma)) for a velocity task, (20, 40, 80) for the energy task. Each episode
    tracks its remaining budget with eq. 2,
    delta_{t+1} = min((delta_t - c_t) / gamma, cost_bound / (1 - gamma)), without a cap for
    an unbounded cost (the humanoid energy task). An episode is feasible when delta_t >= 0 for
    every t, including the budget left after its last step. Note (aegis.learner.budget): cost-free
    steps grow the budget by 1/gamma up to the cap (390 steps from delta_0 = 2 at gamma =
    0.99), after which costs no longer reduce it, so read FR beside the undiscounted cost.

    return_range: (R_min, R_max), the min and max of the offline data's *discounted* episode
    reward returns with this gamma (`reward_return_range(dataset, gamma)`); it normalizes the
    constrained reward return, CRR = mean over feasible episodes of (R - R_min)/(R_max - R_min).
    Without it the report has no CRR (the raw mean is still there).

    env_factory: makes one environment whose step info carries 'cost' (default: the task's
    `make_env`); tests pass scripted environments. Actions are clipped to its action space.
    """
    spec = task if isinstance(task, TaskSpec) else get_task(task)
    deltas = _check_inputs(spec, budgets, episodes, gamma, return_range)
    factory = env_factory or (lambda: make_env(spec))
    envs = [factory() for _ in range(len(deltas) * episodes)]
    try:
        results, steps = _run(policy, envs, spec, np.repeat(deltas, episodes), episodes, gamma,
                              seed, progress)
    finally:
        for env in envs:
            env.close()
    return EvaluationReport(task=spec, gamma=gamma, seed=seed, budgets=tuple(deltas.tolist()),
                            episodes=episodes, return_range=return_range, results=results,
                            steps=steps)


def _run(policy: Policy, envs: list[gym.Env], spec: TaskSpec, delta0: np.ndarray, episodes: int,
         gamma: float, seed: int, progress: bool) -> tuple[EpisodeResults, StepTrace]:
    n = len(envs)
    cap = budget_cap(gamma, spec.cost_bound)
    space = envs[0].action_space
    obs = np.stack([np.asarray(env.reset(seed=seed + i % episodes)[0], dtype=np.float32).ravel()
                    for i, env in enumerate(envs)])
    delta = delta0.astype(np.float64).copy()
    decide = getattr(policy, "decide", None)  # an agent that reports how it chose (AegisAgent)
    # ...and the reward its Q_r is trained on (eq. 10's, scaled), to calibrate Q_r on its episodes
    training_reward = getattr(policy, "training_reward", None)
    log = _DecisionLog(n, spec.episode_len, known=decide is not None)
    r = {k: np.zeros(n) for k in ("reward", "reward_und", "cost", "cost_und", "speed", "speed_disc")}
    discount = np.ones(n)
    min_budget = delta.copy()
    first_violation = np.where(delta < 0, 0, -1)
    length = np.zeros(n, dtype=np.int64)
    terminated = np.zeros(n, dtype=bool)
    alive = np.ones(n, dtype=bool)
    speeds = np.full((n, spec.episode_len), np.nan)
    with _progress_bar(progress, spec.episode_len, n) as advance:
        for t in range(spec.episode_len):
            live = np.flatnonzero(alive)
            if len(live) == 0:
                break
            obs_before = obs[live].copy()
            log.delta[live, t] = delta[live]
            if decide is not None:
                decision = decide(obs_before, delta[live].astype(np.float32))
                log.record(t, live, decision)
                actions = decision.actions
            else:
                actions = policy.act(obs[live], delta[live].astype(np.float32))
            actions = _check_actions(actions, len(live), space)
            rewards, costs, done = np.empty(len(live)), np.empty(len(live)), np.empty(len(live), bool)
            for j, i in enumerate(live):
                o, rewards[j], term, trunc, info = envs[i].step(actions[j])
                if "cost" not in info:
                    raise ValueError("the environment's step info has no 'cost' "
                                     "(make environments with aegis.envs.make_env)")
                obs[i], costs[j], done[j], terminated[i] = np.ravel(o), info["cost"], term or trunc, term
                # scripted test envs report no velocity; their episodes' mean speed is NaN
                v = spec.speed(info) if "x_velocity" in info else math.nan
                speeds[i, t] = v
                r["speed"][i] += v
                r["speed_disc"][i] += discount[i] * v
            log.costs[live, t] = costs
            if decide is not None and training_reward is not None:
                log.rewards[live, t] = training_reward(obs_before, rewards, delta[live].astype(np.float32))
            r["reward"][live] += discount[live] * rewards
            r["cost"][live] += discount[live] * costs
            r["reward_und"][live] += rewards
            r["cost_und"][live] += costs
            discount[live] *= gamma
            delta[live] = budget_transition(delta[live], costs, gamma, cap)
            min_budget[live] = np.minimum(min_budget[live], delta[live])
            newly = live[(delta[live] < 0) & (first_violation[live] < 0)]
            first_violation[newly] = t + 1  # delta_{t+1} is the first negative budget
            length[live] += 1
            alive[live[done]] = False
            advance(int(alive.sum()))
    results = EpisodeResults(
        budget=delta0.astype(np.float64), episode=np.arange(n) % episodes,
        env_seed=seed + np.arange(n) % episodes, feasible=min_budget >= 0, length=length,
        terminated=terminated, reward_return=r["reward"], reward_return_undiscounted=r["reward_und"],
        cost_return=r["cost"], cost_return_undiscounted=r["cost_und"], min_budget=min_budget,
        final_budget=delta, first_violation=first_violation,
        mean_speed=r["speed"] / np.maximum(length, 1),
        discounted_speed=r["speed_disc"] * (1.0 - gamma) / np.maximum(1.0 - gamma ** length, 1e-12),
        **log.results(length, terminated, gamma, first_violation))
    past_end = np.arange(spec.episode_len)[None, :] >= length[:, None]
    steps = StepTrace(speed=speeds, cost=np.where(past_end, np.nan, log.costs), delta=log.delta,
                      q_f=log.q_f, fallback=log.fallback_at)
    return results, steps


def _check_inputs(spec: TaskSpec, budgets: Sequence[float] | None, episodes: int, gamma: float,
                  return_range: tuple[float, float] | None) -> np.ndarray:
    if not 0.0 < gamma < 1.0:
        raise ConfigError(f"evaluation gamma must lie in (0, 1), got {gamma}")
    if not isinstance(episodes, int) or episodes < 1:
        raise ConfigError(f"evaluation episodes must be an integer >= 1, got {episodes!r}")
    deltas = np.asarray([float(b) for b in (budgets or spec.evaluation_budgets(gamma))])
    if not np.isfinite(deltas).all():
        raise ConfigError(f"evaluation budgets must be finite numbers, got {deltas.tolist()}")
    if len(set(deltas.tolist())) != len(deltas):
        raise ConfigError(f"evaluation budgets must be distinct, got {deltas.tolist()}")
    if return_range is not None:
        lo, hi = (float(v) for v in return_range)
        if not (math.isfinite(lo) and math.isfinite(hi) and hi > lo):
            raise ConfigError(f"return_range must be finite (R_min, R_max) with R_max > R_min, "
                              f"got {tuple(return_range)}")
    return deltas


def _check_actions(actions, n: int, space: gym.spaces.Box) -> np.ndarray:
    actions = np.asarray(actions, dtype=np.float64)
    expected = (n, int(np.prod(space.shape)))
    if actions.shape != expected:
        raise ValueError(f"policy.act returned actions of shape {actions.shape}, expected {expected}")
    if not np.isfinite(actions).all():
        raise ValueError("policy.act returned NaN or inf actions")
    # MuJoCo clamps controls to their range anyway; clipping here makes the control cost in
    # the reward count the applied action.
    return np.clip(actions, space.low.ravel(), space.high.ravel()).reshape((n, *space.shape))


POLICY_CALIBRATION_HORIZON = 300
"""Steps an episode must have left for its realized cost-to-go to count (unless it terminated,
when nothing is cut off): gamma^300 = 0.05 at gamma = 0.99."""


class _DecisionLog:
    """Per episode: how many decisions fell back (no candidate within the budget) or were
    changed by Q_r's ranking, the first step whose budget admitted a candidate, V_f at the
    initial state, and Q_f of each chosen action against the cost the episode then paid
    (`policy_calibration`). NaN throughout for a policy that does not report its decisions."""

    def __init__(self, n: int, steps: int, known: bool):
        fill = 0.0 if known else np.nan
        self.known = known
        self.disagree = np.full(n, fill)
        self.fallback_at = np.zeros((n, steps), dtype=bool)
        """Which decisions fell back; the per-episode counts and the count before the first
        violation are both read from it."""
        self.first_in_budget = np.full(n, -1.0 if known else np.nan)
        self.v_f_initial = np.full(n, np.nan)
        self.q_f, self.delta = np.full((n, steps), np.nan), np.full((n, steps), np.nan)
        """delta is delta_t at every live step, whatever the policy reports (the step trace's)."""
        self.q_r = np.full((n, steps), np.nan)
        self.costs, self.rewards = np.zeros((n, steps)), np.zeros((n, steps))

    def record(self, t: int, live: np.ndarray, decision) -> None:
        if getattr(decision, "q_f", None) is not None:
            self.q_f[live, t] = decision.q_f
        if getattr(decision, "q_r", None) is not None:
            self.q_r[live, t] = decision.q_r
        fallback = np.asarray(decision.fallback, dtype=bool)
        self.fallback_at[live, t] = fallback
        self.disagree[live] += np.asarray(decision.disagree, dtype=bool)
        first = live[~fallback & (self.first_in_budget[live] < 0)]
        self.first_in_budget[first] = t
        if t == 0:
            self.v_f_initial[live] = np.asarray(decision.v_f, dtype=np.float64)

    def results(self, length: np.ndarray, terminated: np.ndarray, gamma: float,
                first_violation: np.ndarray) -> dict[str, np.ndarray]:
        gap, overspend = policy_calibration(self.q_f, self.delta, self.costs, length, terminated, gamma)
        reward_gap = reward_calibration(self.q_r, self.rewards, length, terminated, gamma)
        return {"q_r_gap_policy": reward_gap, "fallback_decisions": self.fallbacks_before(self.fallback_at.shape[1]),
                "disagree_decisions": self.disagree,
                "fallbacks_before_violation": self.before_violation(first_violation),
                "first_in_budget_step": self.first_in_budget, "v_f_initial": self.v_f_initial,
                "q_f_gap_policy": gap, "filter_overspend": overspend}

    def fallbacks_before(self, step) -> np.ndarray:
        """Per episode, the fallbacks among its decisions t < step (a number or one per episode);
        NaN for a policy that does not report its decisions."""
        t = np.arange(self.fallback_at.shape[1])[None, :]
        count = (self.fallback_at & (t < np.reshape(step, (-1, 1)))).sum(1).astype(np.float64)
        return count if self.known else np.full(len(count), np.nan)

    def before_violation(self, first_violation: np.ndarray) -> np.ndarray:
        """Per over-budget episode, the fallbacks among its decisions t < first violation (those
        made while delta_t >= 0); NaN for a feasible episode or an unreported policy."""
        return np.where(first_violation >= 0, self.fallbacks_before(first_violation), np.nan)


def discounted_to_go(x: np.ndarray, gamma: float) -> np.ndarray:
    """sum_k gamma^k x_{t+k} along the last axis, (E, T)."""
    out = np.zeros((x.shape[0], x.shape[1] + 1))
    for t in range(x.shape[1] - 1, -1, -1):
        out[:, t] = x[:, t] + gamma * out[:, t + 1]
    return out[:, :-1]


def _counted(q: np.ndarray, length: np.ndarray, terminated: np.ndarray, horizon: int) -> np.ndarray:
    t = np.arange(q.shape[1])[None, :]
    return (t < length[:, None]) & ((length[:, None] - t >= horizon) | terminated[:, None]) & ~np.isnan(q)


def reward_calibration(q_r: np.ndarray, rewards: np.ndarray, length: np.ndarray, terminated: np.ndarray,
                       gamma: float, horizon: int = POLICY_CALIBRATION_HORIZON) -> np.ndarray:
    """Per episode, the mean over counted steps (as `policy_calibration`) of Q_r(s_t, delta_t, a_t)
    minus G_r(t), the discounted training reward (eq. 10's, scaled) the episode then earned.
    Negative: Q_r expects less than the policy gets, as a critic still converging does."""
    counted = _counted(q_r, length, terminated, horizon)
    n = counted.sum(1)
    with np.errstate(invalid="ignore"):
        gap = np.where(counted, q_r - discounted_to_go(rewards, gamma), 0.0).sum(1) / n
    return np.where(n > 0, gap, np.nan)


def policy_calibration(q_f: np.ndarray, delta: np.ndarray, costs: np.ndarray, length: np.ndarray,
                       terminated: np.ndarray, gamma: float,
                       horizon: int = POLICY_CALIBRATION_HORIZON) -> tuple[np.ndarray, np.ndarray]:
    """Q_f of the policy's own choices against what the episode then cost, per episode.

    G_c(t) = sum_k gamma^k c_{t+k} to the episode's end. Q_f(s_t, a_t) is the cheapest
    continuation's cost, so it may lie below G_c when the policy spends later by choice; but
    where Q_f(s_t, a_t) <= delta_t < G_c(t) the filter passed an action after which the episode
    overspent. Returns the mean of Q_f - G_c over counted steps (those with `horizon` steps
    left, or all of a terminated episode's) and the share of counted steps where the filter
    passed and the episode overspent; NaN where Q_f is unknown or no step counts.
    q_f, delta, costs: (E, T); length, terminated: (E,)."""
    g_c = discounted_to_go(costs, gamma)
    counted = _counted(q_f, length, terminated, horizon)
    n = counted.sum(1)
    with np.errstate(invalid="ignore"):
        gap = np.where(counted, q_f - g_c, 0.0).sum(1) / n
        passed = counted & (q_f <= delta) & (g_c > delta + 1e-9)
        overspend = passed.sum(1) / n
    return np.where(n > 0, gap, np.nan), np.where(n > 0, overspend, np.nan)


class _progress_bar:
    """A rich progress bar over environment steps (a no-op when disabled)."""

    def __init__(self, enabled: bool, steps: int, episodes: int):
        self.enabled, self.steps, self.episodes = enabled, steps, episodes

    def __enter__(self) -> Callable[[int], None]:
        if not self.enabled:
            return lambda live: None
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

        self.bar = Progress(TextColumn("evaluating"), BarColumn(), MofNCompleteColumn(),
                            TextColumn("steps, {task.fields[live]} live episodes"),
                            TimeRemainingColumn())
        self.bar.start()
        self.task = self.bar.add_task("eval", total=self.steps, live=self.episodes)
        return lambda live: self.bar.update(self.task, advance=1, live=live)

    def __exit__(self, *exc) -> None:
        if self.enabled:
            self.bar.stop()
