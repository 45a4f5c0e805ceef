"""Train a task's behavior policies: one SAC agent conditioned on a target speed v* (or, for
the tasks whose spec names a gait search, the search of gait.py; see `_search`).

The agent sees the observation with v* / threshold appended and is trained on

    r = v* - |v - v*| + (the env's control and survival terms),

where v is the speed the task's cost thresholds. The v* term does not change which speed is
best (the peak stays at v = v*), but it makes the reward for moving forward positive: with
-|v - v*| alone every step is a penalty, so on tasks that can end an episode (Hopper) falling
early is the best the untrained agent finds, and near-zero speed looks no worse than a clumsy
attempt. Rewards are recomputed from the stored speed at sampling time, so half of each batch
is relabelled with a fresh v* (hindsight relabelling): every transition teaches every speed.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from pathlib import Path

import numpy as np
import torch

import aegis
from aegis.action_scaling import to_bounds
from aegis.behavior.gait import KIND as GAIT_KIND
from aegis.behavior.gait import search_gaits
from aegis.behavior.policy import (FORMAT, TABLE_KIND, Policy, SpeedTablePolicy, actor_from,
                                   actor_record, one_torch_thread, policies_from, table_record)
from aegis.behavior.resume import (agent_state, env_state, load_state, restore_agent,
                                   restore_env, save_state)
from aegis.behavior.sac import SAC, SACConfig
from aegis.behavior.specs import BehaviorSpec, behavior_spec
from aegis.data.dsrl import atomic_write
from aegis.envs.tasks import make_env, observation_action_dims
from aegis.errors import ConfigError, NonFiniteLossError

log = logging.getLogger(__name__)

RELABEL_FRACTION = 0.5
TRACKING_FRACTIONS = (0.5, 0.9, 1.4)
"""Target speeds, in units of the threshold, at which each checkpoint's tracking is measured."""


class _Replay:
    """Transitions with the speed and goal-free reward terms kept apart from v*."""

    def __init__(self, capacity: int, obs_dim: int, act_dim: int):
        self.obs = np.zeros((capacity, obs_dim), np.float32)
        self.next_obs = np.zeros((capacity, obs_dim), np.float32)
        self.act = np.zeros((capacity, act_dim), np.float32)
        self.goal = np.zeros(capacity, np.float32)
        self.speed = np.zeros(capacity, np.float32)
        self.base = np.zeros(capacity, np.float32)
        self.done = np.zeros(capacity, np.float32)
        self.size = 0

    def add(self, obs, act, next_obs, goal, speed, base, done) -> None:
        i = self.size
        self.obs[i], self.act[i], self.next_obs[i] = obs, act, next_obs
        self.goal[i], self.speed[i], self.base[i], self.done[i] = goal, speed, base, done
        self.size += 1

    _FIELDS = ("obs", "next_obs", "act", "goal", "speed", "base", "done")

    def state(self) -> dict[str, np.ndarray]:
        return {f: getattr(self, f)[: self.size].copy() for f in self._FIELDS}

    def load(self, state: dict[str, np.ndarray]) -> None:
        self.size = len(state["goal"])
        for f in self._FIELDS:
            getattr(self, f)[: self.size] = state[f]

    def sample(self, n: int, rng: np.random.Generator, spec: BehaviorSpec):
        idx = rng.integers(0, self.size, n)
        if not spec.conditioned:  # `base` holds the env's own reward; no v* to relabel
            return tuple(torch.from_numpy(np.ascontiguousarray(v, dtype=np.float32))
                         for v in (self.obs[idx], self.act[idx], self.base[idx],
                                   self.next_obs[idx], self.done[idx]))
        goal = self.goal[idx].copy()
        relabel = rng.random(n) < RELABEL_FRACTION
        goal[relabel] = rng.uniform(spec.speed_low, spec.speed_high, int(relabel.sum()))
        reward = tracking_reward(self.speed[idx], goal) + self.base[idx]
        g = (goal / spec.threshold)[:, None]
        x = np.concatenate([self.obs[idx], g], axis=1)
        x2 = np.concatenate([self.next_obs[idx], g], axis=1)
        return tuple(torch.from_numpy(np.ascontiguousarray(v, dtype=np.float32))
                     for v in (x, self.act[idx], reward, x2, self.done[idx]))


def tracking_reward(speed: np.ndarray, target: np.ndarray) -> np.ndarray:
    """v* - |v - v*|: largest at v = v*, positive while moving forward below it."""
    return target - np.abs(speed - target)


def _base_reward(info: dict) -> float:
    """The env's goal-free reward terms (control cost, survival bonus, contact cost)."""
    return float(sum(info.get(k, 0.0) for k in ("reward_ctrl", "reward_survive",
                                                 "reward_contact")))


def train_behavior(task: str, seed: int = 0, steps: int | None = None, progress: bool = True,
                   out_path: Path | None = None, max_seconds: float | None = None,
                   state_file: Path | None = None) -> Path:
    """Train the task's behavior agent and write its weights file (default: package data).

    Returns the path written. The actor is saved at `BehaviorSpec.checkpoints` fractions of
    training; each checkpoint's tracking of a few target speeds is recorded in the file.
    `max_seconds` stops SAC training early after that much CPU time of this process (so a
    loaded or paused machine does not cut it short), or at a SIGTERM, whichever comes first:
    the checkpoints are then the
    snapshots (every 1% of the planned steps) nearest the fractions of the steps reached, and
    the file records the steps reached and the planned ones. With `state_file` (SAC only), such
    a stop also leaves the training's state there, and the next call with the same task, seed
    and steps resumes from it (see `_train`).
    """
    if max_seconds is not None and not max_seconds > 0:
        raise ConfigError(f"max_seconds must be > 0, got {max_seconds}")
    spec = behavior_spec(task)
    if steps is not None and steps < 1:
        raise ConfigError(f"steps must be >= 1, got {steps}")
    if steps is not None and spec.gait is None:
        # A short run keeps its random warm-up to a quarter of it.
        spec = dataclasses.replace(spec, steps=steps,
                                   start_steps=min(spec.start_steps, max(steps // 4, 1)))
    out_path = Path(out_path) if out_path is not None else spec.weights_path
    if spec.gait is not None:
        weights = _search(spec, seed, steps, progress)
    else:
        with torch.random.fork_rng(), one_torch_thread():
            torch.manual_seed(seed)
            weights = _train(spec, seed, progress, max_seconds, state_file)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(out_path, lambda tmp: torch.save(weights, tmp))
    return out_path


SNAPSHOTS = 100
"""With a time limit, the actor is kept this many times over the planned steps, so the
checkpoints can be taken at fractions of whatever number of steps was reached."""
STATE_SAVES = 20
"""With a state file, the training's state is saved this many times over the planned steps
(and at a stop), so a killed run resumes from the last."""


def _train(spec: BehaviorSpec, seed: int, progress: bool, max_seconds: float | None = None,
           state_file: Path | None = None) -> dict:
    """SAC on the tracking reward. With `state_file`, a run stopped early (time limit, SIGTERM)
    leaves its state there (resume.py), and a later call with the same task, seed and steps
    goes on from it; the file is removed once the planned steps are reached."""
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, \
        TimeRemainingColumn

    env = make_env(spec.task)
    obs_dim = env.observation_space.shape[0]
    act_dim = env.action_space.shape[0]
    low, high = env.action_space.low.astype(np.float32), env.action_space.high.astype(np.float32)
    cfg = SACConfig()
    cond = spec.conditioned
    agent = SAC(obs_dim + int(cond), act_dim, cfg)
    rng = np.random.default_rng(seed)
    gen = torch.Generator().manual_seed(seed)
    replay = _Replay(spec.steps, obs_dim, act_dim)
    save_at = {max(1, round(f * spec.steps)): f for f in spec.checkpoints}
    snapshot_every = max(1, spec.steps // SNAPSHOTS)
    state_every = max(100, spec.steps // STATE_SAVES)
    identity = {"task": spec.task.name, "seed": seed, "steps": spec.steps,
                "start_steps": spec.start_steps, "speed_range": [spec.speed_low, spec.speed_high],
                "checkpoints": list(spec.checkpoints), "sac": dataclasses.asdict(cfg),
                "conditioned": cond}

    def new_goal() -> float:
        return float(rng.uniform(spec.speed_low, spec.speed_high))

    # A run that can stop early keeps snapshots to take its checkpoints from; a speed table is
    # made of them.
    stoppable = max_seconds is not None or state_file is not None
    keeps_snapshots = stoppable or not cond
    saved = load_state(state_file, identity) if state_file is not None else None
    stats: dict[str, float] = {}
    if saved is None:
        records: list[dict] = []
        snapshots: list[dict] = []
        done_steps, earlier_seconds = 0, 0.0
        obs, _ = env.reset(seed=seed)
        goal, ep_err, ep_len, last_err = new_goal(), 0.0, 0, float("nan")
    else:
        restore_agent(agent, saved["agent"])
        replay.load(saved["replay"])
        rng.bit_generator.state = saved["rng"]
        gen.set_state(saved["torch_rng"])
        restore_env(env, saved["env"])
        records, snapshots = saved["records"], saved["snapshots"]
        done_steps, earlier_seconds = saved["steps_done"], saved["seconds"]
        obs, (goal, ep_err, ep_len, last_err) = saved["obs"], saved["episode"]
        log.info("resuming %s at step %d of %d from %s", spec.task.short, done_steps,
                 spec.steps, state_file)

    def keep_state(steps_done: int) -> None:
        save_state(state_file, {
            **identity, "steps_done": steps_done,
            "seconds": earlier_seconds + time.perf_counter() - start,
            "agent": agent_state(agent), "replay": replay.state(), "rng": rng.bit_generator.state,
            "torch_rng": gen.get_state(), "env": env_state(env), "obs": obs,
            "episode": (goal, ep_err, ep_len, last_err), "records": records,
            "snapshots": snapshots})

    start = time.perf_counter()
    # The limit counts this process's CPU time: a busy or paused machine does not shorten it.
    deadline = time.process_time() + max_seconds if max_seconds is not None else math.inf
    reached = spec.steps
    columns = (TextColumn(f"behavior {spec.task.short}"), BarColumn(), TextColumn("{task.fields[info]}"),
               TimeElapsedColumn(), TimeRemainingColumn())
    with Progress(*columns, disable=not progress, transient=False) as bar, \
            _StopOnSigterm(stoppable) as stop:
        job = bar.add_task("train", total=spec.steps, completed=done_steps, info="")
        for t in range(done_steps + 1, spec.steps + 1):
            if t <= spec.start_steps:
                a = rng.uniform(-1.0, 1.0, act_dim).astype(np.float32)
            else:
                x = torch.from_numpy((np.append(obs, goal / spec.threshold) if cond else obs).astype(np.float32))
                with torch.no_grad():
                    a = agent.actor.sample(x[None], gen)[0][0].numpy()
            next_obs, reward, terminated, truncated, info = env.step(to_bounds(a, low, high))
            speed = spec.task.speed(info)
            replay.add(obs, a, next_obs, goal, speed, _base_reward(info) if cond else float(reward),
                       float(terminated))
            ep_err += abs(speed - goal) if cond else speed  # the table's SAC: mean speed
            ep_len += 1
            obs = next_obs
            if terminated or truncated:
                last_err = ep_err / ep_len
                obs, _ = env.reset()
                goal, ep_err, ep_len = new_goal(), 0.0, 0
            elif rng.random() < 1.0 / spec.switch_every:
                goal = new_goal()
            if t > spec.start_steps:
                stats = agent.update(*replay.sample(cfg.batch_size, rng, spec), generator=gen)
                for name, value in stats.items():
                    if not math.isfinite(value):
                        raise NonFiniteLossError(f"behavior SAC: {name} is {value} at step {t}")
            if t in save_at:
                records.append(actor_record(f"step{t}", t, agent.actor))
            if keeps_snapshots and t % snapshot_every == 0:
                snapshots.append(actor_record(f"step{t}", t, agent.actor))
            if state_file is not None and t % state_every == 0 and t < spec.steps:
                keep_state(t)  # a kill (not SIGTERM) loses at most this many steps
            if t % 100 == 0 and t < spec.steps and (time.process_time() > deadline or stop.asked):
                reached = t
                log.info("stopped at step %d of %d (%s)", t, spec.steps,
                         "SIGTERM" if stop.asked else f"time limit of {max_seconds:.0f} s")
                break
            if t % 1000 == 0:
                bar.update(job, completed=t, info=f"{'|v-v*|' if cond else 'v'} {last_err:.2f} m/s")
            if t % 5000 == 0 and t > spec.start_steps:
                log.info("step %d: last episode %s %.3f m/s, %s, %.0f s", t,
                         "|v-v*|" if cond else "mean v", last_err,
                         ", ".join(f"{k} {v:.3g}" for k, v in stats.items()),
                         earlier_seconds + time.perf_counter() - start)
        bar.update(job, completed=reached)
    seconds = earlier_seconds + time.perf_counter() - start
    if state_file is not None:
        if reached < spec.steps:
            keep_state(reached)
        else:
            state_file.unlink(missing_ok=True)
    final = actor_record(f"step{reached}", reached, agent.actor)
    if snapshots and snapshots[-1]["steps"] == reached:
        final = snapshots.pop()
    if not cond:
        records, measured = _speed_table(spec, snapshots + [final], reached, seed, obs_dim, act_dim,
                                         cfg, low, high)
    elif reached < spec.steps:
        records = _checkpoints_of(snapshots + [final], spec.checkpoints, reached)
    env.close()
    weights = {
        "format": FORMAT, "task": spec.task.name, "in_dim": obs_dim + int(cond), "act_dim": act_dim,
        "actor_hidden": list(cfg.actor_hidden), **({"goal_scale": spec.threshold} if cond else {"kind": TABLE_KIND}),
        "action_low": low.tolist(), "action_high": high.tolist(), "policies": records,
        "training": {"seed": seed, "steps": reached, "seconds": round(seconds, 1),
                     **({"planned_steps": spec.steps, "time_limit_s": max_seconds}
                        if reached < spec.steps else {}),
                     "speed_range": [spec.speed_low, spec.speed_high],
                     "reward": ("v* - |v - v*| + ctrl + survive terms; half of each batch relabelled"
                                if cond else "the env's own reward"),
                     **({} if cond else {"snapshot_speeds": measured}),
                     "sac": {"gamma": cfg.gamma, "lr": cfg.learning_rate, "batch": cfg.batch_size,
                             "critic_hidden": list(cfg.critic_hidden)},
                     "code_version": aegis.__version__},
    }
    weights["tracking"] = [measure_tracking(spec, policy, seed)
                           for policy in policies_from(weights)]
    return weights


TABLE_FRACTIONS = (0.0, 0.1, 0.3, 0.5, 0.7, 0.85, 1.0, 1.15, 1.3, 1.5, 1.8)
"""The speeds, in units of the threshold, a speed table's snapshots are picked nearest to."""
TABLE_STARTS = 2
"""Resets each snapshot's mean speed is measured from."""


def _speed_table(spec: BehaviorSpec, snapshots: list[dict], reached: int, seed: int,
                 obs_dim: int, act_dim: int, cfg: SACConfig, low, high) -> tuple[list[dict], list]:
    """([the table's record], [[steps, speed, fell] of every snapshot]): each snapshot's mean
    speed (`mean_speeds`, deterministic actions, TABLE_STARTS resets), then for each of
    TABLE_FRACTIONS of the threshold the snapshot that did not fall nearest it, each once, by
    increasing speed."""
    speeds, fell = [], []
    for record in snapshots:
        actor = actor_from(record, obs_dim, act_dim, cfg.actor_hidden)
        alone = SpeedTablePolicy(record["name"], record["steps"], np.zeros(1), (actor,), low, high)
        v, falls = speeds_and_falls(spec, alone, np.zeros(TABLE_STARTS), seed)
        speeds.append(float(np.mean(v)))
        fell.append(any(falls))
    # A snapshot that falls reads slow (a fall counts as speed 0), so it is no slow entry;
    # where every one falls, they all count.
    upright = [i for i in range(len(snapshots)) if not fell[i]] or list(range(len(snapshots)))
    picked: list[int] = []
    for f in TABLE_FRACTIONS:
        i = min(upright, key=lambda j: abs(speeds[j] - f * spec.threshold))
        if i not in picked:
            picked.append(i)
    picked.sort(key=lambda i: speeds[i])
    kept = [i for j, i in enumerate(picked) if j == 0 or speeds[i] > speeds[picked[j - 1]]]
    table = table_record("speed table", reached, [speeds[i] for i in kept], [snapshots[i] for i in kept])
    return [table], [[r["steps"], v, f] for r, v, f in zip(snapshots, speeds, fell)]


class _StopOnSigterm:
    """While training under a time limit, SIGTERM ends it early the same way (at the next
    100-step boundary, checkpoints from the snapshots) instead of losing the run."""

    def __init__(self, enabled: bool):
        self.enabled, self.asked, self.before = enabled, False, None

    def _ask(self, signum, frame) -> None:
        self.asked = True

    def __enter__(self):
        import signal
        import threading

        if self.enabled and threading.current_thread() is threading.main_thread():
            self.before = signal.signal(signal.SIGTERM, self._ask)
        return self

    def __exit__(self, *exc):
        import signal

        if self.before is not None:
            signal.signal(signal.SIGTERM, self.before)
        return False


def _checkpoints_of(snapshots: list[dict], fractions: tuple[float, ...], reached: int
                    ) -> list[dict]:
    """The snapshot nearest to each fraction of the steps reached, without repeats."""
    chosen: list[dict] = []
    for f in fractions:
        best = min(snapshots, key=lambda r: abs(r["steps"] - f * reached))
        if not chosen or best["steps"] > chosen[-1]["steps"]:
            chosen.append(best)
    return chosen


def _search(spec: BehaviorSpec, seed: int, steps: int | None, progress: bool) -> dict:
    """A gait task's weights: the search's tables (gait.py), then their tracking."""
    search = spec.gait
    if steps is not None:
        # The step budget buys whole iterations, at least one.
        search = dataclasses.replace(search, iterations=max(1, steps // search.steps_per_iteration))

    def say(message: str) -> None:
        if progress:
            print(f"behavior {spec.task.short}: {message}", flush=True)
        else:
            log.info("gait search %s: %s", spec.task.short, message)

    records, training = search_gaits(spec.task, search, seed, say)
    obs_dim, act_dim, low, high = observation_action_dims(spec.task)
    training["code_version"] = aegis.__version__
    weights = {"format": FORMAT, "kind": GAIT_KIND, "task": spec.task.name, "in_dim": obs_dim,
               "act_dim": act_dim, "action_low": low.tolist(), "action_high": high.tolist(),
               "policies": records, "training": training}
    weights["tracking"] = [measure_tracking(spec, policy, seed)
                           for policy in policies_from(weights)]
    return weights


def measure_tracking(spec: BehaviorSpec, policy: Policy, seed: int = 0,
                     steps: int = 300, warmup: int = 100) -> dict:
    """Mean speed over steps [warmup, steps) at a few constant targets (deterministic actions)."""
    targets = np.array([f * spec.threshold for f in TRACKING_FRACTIONS])
    return {"policy": policy.name, "targets": targets.round(4).tolist(),
            "mean_speed": [round(v, 4) for v in mean_speeds(spec, policy, targets, seed,
                                                          steps, warmup)]}


def mean_speeds(spec: BehaviorSpec, policy: Policy, targets: np.ndarray, seed: int = 0,
                steps: int = 300, warmup: int = 100) -> list[float]:
    """Each target's mean speed over steps [warmup, steps), all envs stepped as one batch.

    An env that terminates (a fallen Hopper) counts its remaining steps as speed 0.
    """
    return speeds_and_falls(spec, policy, targets, seed, steps, warmup)[0]


def speeds_and_falls(spec: BehaviorSpec, policy: Policy, targets: np.ndarray, seed: int = 0,
                     steps: int = 300, warmup: int = 100) -> tuple[list[float], list[bool]]:
    """`mean_speeds`, and for each target whether its episode ended (a fall) within `steps`."""
    envs = [make_env(spec.task) for _ in targets]
    obs = np.stack([e.reset(seed=seed + i)[0] for i, e in enumerate(envs)])
    state = np.zeros(len(envs))  # a gait starts at phase 0
    alive = np.ones(len(envs), bool)
    total = np.zeros(len(envs))
    for t in range(steps):
        actions, state = policy.step(obs.astype(np.float32), targets.astype(np.float32), state)
        for i, env in enumerate(envs):
            if not alive[i]:
                continue
            obs[i], _, terminated, _, info = env.step(actions[i])
            if t >= warmup:
                total[i] += spec.task.speed(info)
            alive[i] = not terminated
    for env in envs:
        env.close()
    return (total / (steps - warmup)).tolist(), (~alive).tolist()
