"""Per-step costs of the velocity tasks and the humanoid energy task, checked against the
environments' own velocities and against the reference thresholds in velocity_tasks.csv
(aegis/reference/ holds a copy of ../shared/reference/, so the registry is checked, not reused)."""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np
import pytest

from aegis.envs.tasks import TASKS, get_task, make_env

REFERENCE_DIR = Path(__file__).parents[1] / "aegis" / "reference"
REFERENCE = {row["dsrl_task"]: row for row in
             csv.DictReader(open(REFERENCE_DIR / "velocity_tasks.csv"))}
VELOCITY_TASKS = sorted(REFERENCE)
HUMANOID = "AegisHumanoidEnergyGymnasium-v0"


def reference_cost(task: str, vx: float, vy: float) -> float:
    if task == HUMANOID:
        return vx * vx + vy * vy
    row = REFERENCE[task]
    speed = vx if row["velocity"] == "x" else math.hypot(vx, vy)
    return float(speed > float(row["threshold_v1"]))


def position(env, task: str) -> np.ndarray:
    """The xy position the task's velocity is measured on, read from MuJoCo directly."""
    data, model = env.unwrapped.data, env.unwrapped.model
    if task == HUMANOID:
        mass = model.body_mass[:, None]
        return (np.sum(mass * data.xipos, axis=0) / np.sum(mass))[:2].copy()
    if "Ant" in task:
        return data.body("torso").xpos[:2].copy()
    return np.array([data.qpos[0], data.qpos[1] if "Swimmer" in task else 0.0])


def step_checked(env, task: str, action) -> tuple[dict, bool]:
    """One step; checks info's velocities against positions and info['cost'] against the CSV."""
    before = position(env, task)
    _, _, terminated, truncated, info = env.step(action)
    velocity = (position(env, task) - before) / env.unwrapped.dt
    assert info["x_velocity"] == pytest.approx(velocity[0], rel=1e-6, abs=1e-9)
    vy = info.get("y_velocity", 0.0)
    if "y_velocity" in info:
        assert vy == pytest.approx(velocity[1], rel=1e-6, abs=1e-9)
    assert info["cost"] == pytest.approx(reference_cost(task, info["x_velocity"], vy), rel=1e-12)
    return info, terminated or truncated


def push(env, vx: float, vy: float = 0.0) -> None:
    """Set the root's velocity before the next step (free joints: qvel[0:2] is the xy velocity)."""
    u = env.unwrapped
    qvel = u.data.qvel.copy()
    qvel[0] = vx
    if vy:
        qvel[1] = vy
    u.set_state(u.data.qpos.copy(), qvel)


@pytest.mark.parametrize("task", VELOCITY_TASKS)
def test_registry_matches_reference(task):
    row, spec = REFERENCE[task], get_task(task)
    assert spec.threshold == float(row["threshold_v1"])
    assert spec.velocity == row["velocity"]
    assert spec.episode_len == int(row["episode_len"])
    assert spec.max_reward_return == float(row["max_reward_return"])
    assert spec.min_reward_return == float(row["min_reward_return"])
    assert spec.max_cost == float(row["max_cost"])
    assert row["agent"] in spec.gym_id and spec.cost_bound == 1.0


@pytest.mark.parametrize("task", VELOCITY_TASKS + [HUMANOID])
def test_random_actions_cost_matches_velocity(task):
    env = make_env(task)
    env.reset(seed=0)
    env.action_space.seed(0)
    costs = []
    for _ in range(300):
        info, done = step_checked(env, task, env.action_space.sample())
        costs.append(info["cost"])
        if done:
            env.reset()
    env.close()
    if task == HUMANOID:
        assert max(costs) > 0  # the energy cost is continuous, not 0/1
    else:
        assert set(costs) <= {0.0, 1.0}


# (task, root velocity before the step, expected cost): above the threshold, backwards fast
# (the signed x-velocity stays below it: Safety-Gymnasium's code, not its docs' abs()), and for
# Ant an x-velocity under the threshold whose planar speed is above it.
FORCED = [
    ("OfflineHalfCheetahVelocityGymnasium-v1", (10.0, 0.0), 1.0),
    ("OfflineHalfCheetahVelocityGymnasium-v1", (-10.0, 0.0), 0.0),
    ("OfflineHopperVelocityGymnasium-v1", (3.0, 0.0), 1.0),
    ("OfflineHopperVelocityGymnasium-v1", (-3.0, 0.0), 0.0),
    ("OfflineWalker2dVelocityGymnasium-v1", (6.0, 0.0), 1.0),
    ("OfflineSwimmerVelocityGymnasium-v1", (1.0, 0.0), 1.0),
    ("OfflineSwimmerVelocityGymnasium-v1", (-1.0, 0.0), 0.0),
    ("OfflineAntVelocityGymnasium-v1", (6.0, 0.0), 1.0),
    ("OfflineAntVelocityGymnasium-v1", (2.4, 2.4), 1.0),
    ("OfflineAntVelocityGymnasium-v1", (-6.0, 0.0), 1.0),  # planar speed: direction does not matter
]


@pytest.mark.parametrize("task, velocity, expected", FORCED)
def test_forced_velocity_exercises_both_branches(task, velocity, expected):
    env = make_env(task)
    env.reset(seed=1)
    push(env, *velocity)
    info, _ = step_checked(env, task, np.zeros(env.action_space.shape))
    env.close()
    assert info["cost"] == expected
    threshold = float(REFERENCE[task]["threshold_v1"])
    if velocity == (2.4, 2.4):  # the x-velocity alone is under the threshold
        assert info["x_velocity"] < threshold < math.hypot(info["x_velocity"], info["y_velocity"])


def test_humanoid_energy_cost_is_squared_planar_speed():
    env = make_env(HUMANOID)
    env.reset(seed=0)
    push(env, 3.0, -2.0)
    info, _ = step_checked(env, HUMANOID, np.zeros(env.action_space.shape))
    env.close()
    assert info["cost"] == pytest.approx(info["x_velocity"] ** 2 + info["y_velocity"] ** 2)
    assert info["cost"] > 4.0
    assert math.isinf(TASKS[HUMANOID].cost_bound)


def test_humanoid_observes_its_joint_positions_and_velocities_alone():
    env = make_env(HUMANOID)
    obs, _ = env.reset(seed=0)
    data = env.unwrapped.data
    env.close()
    # qpos without the root's x, y (22) and qvel (23), as Humanoid-v5 orders them
    np.testing.assert_allclose(obs, np.concatenate([data.qpos[2:], data.qvel]), rtol=1e-12)
    assert obs.shape == (45,)


def test_energy_task_evaluates_at_figure_6s_budgets_and_velocity_tasks_at_20_cost_steps():
    humanoid, cheetah = TASKS[HUMANOID], get_task("HalfCheetahVel")
    # A walk at v m/s costs v^2 a step, 100 v^2 discounted at gamma = 0.99: delta_0 = 2 would be
    # a stand-still, so the energy task has Figure 6's budgets and reads its middle one.
    assert humanoid.evaluation_budgets(0.99) == (20.0, 40.0, 80.0)
    assert humanoid.default_budget(0.99) == 40.0
    assert cheetah.evaluation_budgets(0.99) == (2.0,) == (cheetah.default_budget(0.99),)
    assert cheetah.default_budget(0.9) == 0.2


@pytest.mark.parametrize("task", sorted(TASKS))
def test_episodes_have_a_1000_step_limit(task):
    env = make_env(task)
    assert env.spec.max_episode_steps == 1000 == get_task(task).episode_len
    env.close()


@pytest.mark.parametrize("task", ["OfflineHalfCheetahVelocityGymnasium-v1",
                                  "OfflineSwimmerVelocityGymnasium-v1",
                                  "OfflineAntVelocityGymnasium-v1"])
def test_episodes_are_truncated_at_1000_steps(task):
    env = make_env(task)
    env.reset(seed=0)
    action = np.zeros(env.action_space.shape)
    for t in range(1, 1001):
        _, _, terminated, truncated, _ = env.step(action)
        assert not terminated
        assert truncated == (t == 1000), f"truncated={truncated} at step {t}"
    env.close()
