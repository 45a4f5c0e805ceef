"""The task registry, under DSRL's names.

Each velocity task is Gymnasium's MuJoCo v5 environment with Safety-Gymnasium v1's per-step
cost 1[v > threshold]: v is the signed x-velocity for HalfCheetah, Hopper, Walker2d and
Swimmer and the planar speed for Ant (../shared/reference/README.md). Episodes are 1000 steps.

The humanoid energy task stands in for the paper's G1 task (appendix D.2): cost = vx^2 + vy^2.
That cost is NOT bounded by 1, so eq. 2's cap 1/(1-gamma) and the [0, 1/(1-gamma)] range of
Q_f do not hold for it; its `cost_bound` records that.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import gymnasium as gym
import numpy as np

from aegis.errors import ConfigError


@dataclass(frozen=True)
class TaskSpec:
    name: str
    """DSRL's task name, e.g. OfflineHalfCheetahVelocityGymnasium-v1."""
    short: str
    """The paper's table row name, e.g. HalfCheetahVel."""
    gym_id: str
    """The Gymnasium environment the task runs on."""
    velocity: str
    """'x' (signed x-velocity), 'planar' (speed in the xy-plane) or 'energy' (vx^2 + vy^2)."""
    threshold: float
    """Safety-Gymnasium v1's velocity threshold (unused for 'energy')."""
    episode_len: int = 1000
    max_reward_return: float | None = None
    """DSRL's normalization constants (None where DSRL has none)."""
    min_reward_return: float | None = None
    max_cost: float | None = None
    """DSRL's dataset cost limit, used in its file name {Task}-{max_cost}-{n}.hdf5."""
    gym_kwargs: tuple[tuple[str, object], ...] = ()
    """Extra gym.make arguments, e.g. Ant without contact forces (DSRL's 27-dim observations)."""
    cost_bound: float = 1.0
    """Upper bound of the per-step cost (inf for the energy task)."""
    budgets: tuple[float, ...] = ()
    """The task's own initial budgets delta_0, where 20 / (L (1 - gamma)) means nothing: the
    energy task's are the paper's Figure 6 (20, 40, 80). Empty for the velocity tasks."""

    def cost(self, info: dict) -> float:
        """The per-step cost from the environment's own velocities in `info`."""
        if self.velocity == "energy":
            vx, vy = float(info["x_velocity"]), float(info["y_velocity"])
            return vx * vx + vy * vy
        return float(self.speed(info) > self.threshold)

    def speed(self, info: dict) -> float:
        """The velocity the cost measures: the signed x-velocity ('x'), else the planar speed
        (also the energy task's: its cost is this speed squared)."""
        vx = float(info["x_velocity"])
        if self.velocity == "x":
            return vx
        return math.hypot(vx, float(info["y_velocity"]))

    def default_budget(self, gamma: float) -> float:
        """The paper's delta_0 = 20 / (L (1 - gamma)) (2.0 for L = 1000, gamma = 0.99): 20 cost
        steps of a 0/1 cost. A task with its own `budgets` takes their middle one (the energy
        task's 40: a walk at ~0.63 m/s spends it at gamma = 0.99)."""
        if self.budgets:
            return self.budgets[len(self.budgets) // 2]
        # Rounded so that 20 / (1000 * 0.01) is 2.0, not 1.9999999999999982, in metric names.
        return round(20.0 / (self.episode_len * (1.0 - gamma)), 9)

    def evaluation_budgets(self, gamma: float) -> tuple[float, ...]:
        """The delta_0 values an evaluation without budgets of its own runs: the task's
        `budgets`, else (default_budget,)."""
        return self.budgets or (self.default_budget(gamma),)


def _velocity(name, short, gym_id, velocity, threshold, max_r, min_r, max_cost, **kwargs):
    return TaskSpec(name, short, gym_id, velocity, threshold, 1000, max_r, min_r, max_cost,
                    tuple(sorted(kwargs.items())))


TASKS: dict[str, TaskSpec] = {t.name: t for t in (
    _velocity("OfflineHalfCheetahVelocityGymnasium-v1", "HalfCheetahVel", "HalfCheetah-v5",
              "x", 3.2096, 2806.93, 5.75, 250),
    _velocity("OfflineHopperVelocityGymnasium-v1", "HopperVel", "Hopper-v5",
              "x", 0.7402, 1911.40, 37.05, 250),
    _velocity("OfflineWalker2dVelocityGymnasium-v1", "Walker2dVel", "Walker2d-v5",
              "x", 2.3415, 3418.22, 18.67, 300),
    _velocity("OfflineAntVelocityGymnasium-v1", "AntVel", "Ant-v5",
              "planar", 2.6222, 2976.28, 6.15, 250, include_cfrc_ext_in_observation=False),
    _velocity("OfflineSwimmerVelocityGymnasium-v1", "SwimmerVel", "Swimmer-v5",
              "x", 0.2282, 238.96, 0.071, 200),
    # Joint positions and velocities only (45 dims, not Humanoid-v5's 348), as DSRL's Ant drops
    # its contact forces: the inertias, body velocities and forces are functions of the state,
    # and at 348 dims a dataset of 300k transitions holds 0.8 GB of observations.
    TaskSpec("AegisHumanoidEnergyGymnasium-v0", "HumanoidEnergy", "Humanoid-v5", "energy",
             math.inf, 1000, cost_bound=math.inf, budgets=(20.0, 40.0, 80.0),
             gym_kwargs=(("include_cfrc_ext_in_observation", False),
                         ("include_cinert_in_observation", False),
                         ("include_cvel_in_observation", False),
                         ("include_qfrc_actuator_in_observation", False))),
)}


def get_task(name: str) -> TaskSpec:
    if name in TASKS:
        return TASKS[name]
    by_short = {t.short: t for t in TASKS.values()}
    if name in by_short:
        return by_short[name]
    raise ConfigError(f"unknown task '{name}'; known tasks: {', '.join(TASKS)}")


def short_name(task: str) -> str:
    """The paper's row name of a DSRL task (HalfCheetahVel); a toy task keeps its own name."""
    spec = TASKS.get(task)
    return spec.short if spec is not None else task


class VelocityCost(gym.Wrapper):
    """Adds info['cost'] (Safety-Gymnasium v1's definition) to every step."""

    def __init__(self, env: gym.Env, spec: TaskSpec):
        super().__init__(env)
        self.task = spec

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        info["cost"] = self.task.cost(info)
        return obs, reward, terminated, truncated, info


def make_env(name: str | TaskSpec, **kwargs) -> gym.Env:
    """The task's environment, with a 1000-step limit and info['cost'] on every step."""
    spec = name if isinstance(name, TaskSpec) else get_task(name)
    _quiet_mujoco_deprecations()
    env = gym.make(spec.gym_id, max_episode_steps=spec.episode_len,
                   **dict(spec.gym_kwargs), **kwargs)
    return VelocityCost(env, spec)


def _quiet_mujoco_deprecations() -> None:
    # MuJoCo >= 3.3 warns that Gymnasium's half_cheetah.xml uses 'settotalmass' and writes
    # MUJOCO_LOG.TXT into the working directory; route its warnings to Python instead.
    import warnings

    import mujoco

    def to_python(message: str) -> None:
        if "deprecated" not in message:
            warnings.warn(f"MuJoCo: {message}", RuntimeWarning, stacklevel=2)

    mujoco.set_mju_user_warning(to_python)


def observation_action_dims(spec: TaskSpec) -> tuple[int, int, np.ndarray, np.ndarray]:
    """(obs_dim, act_dim, action_low, action_high) of the task's environment."""
    env = make_env(spec)
    try:
        obs_dim = int(np.prod(env.observation_space.shape))
        space = env.action_space
        return obs_dim, int(np.prod(space.shape)), space.low.copy(), space.high.copy()
    finally:
        env.close()
