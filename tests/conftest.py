"""Shared fixtures: small synthetic DSRL datasets and a scripted environment with known costs."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch

from aegis.data.dataset import OfflineDataset

# The tests' networks are tiny: one thread is faster than two and keeps results independent of
# whatever else runs on the machine.
torch.set_num_threads(1)

# `make test` spreads the suite over pytest-xdist workers with --dist loadgroup. A file is one
# group, so its module fixtures and cached trainings are built once; the files that drive the
# real Slurm cluster share one group, because one of them kills slurmd and marks the node down.
SHARED_GROUPS = {name: "slurm" for name in ("test_slurm_cluster.py", "test_backend_contract.py",
                                            "test_postgres.py")}


@pytest.hookimpl(tryfirst=True)
def pytest_collection_modifyitems(config, items):
    for item in items:
        if item.get_closest_marker("xdist_group") is None:
            name = item.path.name
            item.add_marker(pytest.mark.xdist_group(SHARED_GROUPS.get(name, name)))


def synthetic_arrays(lengths=(3, 2), obs_dim=17, act_dim=6, seed=0, last_timeout=True):
    """DSRL arrays for episodes of the given lengths: reward 1 per step of episode k is k + 1,
    cost is 1 on the first step of each episode only."""
    rng = np.random.default_rng(seed)
    n = sum(lengths)
    rewards, costs, terminals, timeouts = (np.zeros(n) for _ in range(4))
    start = 0
    for k, length in enumerate(lengths):
        rewards[start:start + length] = k + 1
        costs[start] = 1.0
        if k == len(lengths) - 1 and not last_timeout:
            terminals[start + length - 1] = 1
        else:
            timeouts[start + length - 1] = 1
        start += length
    return {
        "observations": rng.normal(size=(n, obs_dim)),
        "next_observations": rng.normal(size=(n, obs_dim)),
        "actions": rng.uniform(-1, 1, size=(n, act_dim)),
        "rewards": rewards, "costs": costs, "terminals": terminals, "timeouts": timeouts,
    }


@pytest.fixture
def small_dataset() -> OfflineDataset:
    return OfflineDataset.from_arrays(synthetic_arrays())


class ScriptedEnv(gym.Env):
    """A deterministic env whose costs arrive at known steps.

    reset(seed=s): the episode terminates after `terminate_after[s]` steps if s is in that map,
    else runs until the TimeLimit. Step t (0-based) costs 1 if t is in `cost_steps`, and pays
    reward 1. The observation is (t, s)."""

    def __init__(self, cost_steps=(), terminate_after=None, act_dim=1):
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (2,), np.float64)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (act_dim,), np.float32)
        self.cost_steps = set(cost_steps)
        self.terminate_after = dict(terminate_after or {})
        self.t, self.s = 0, 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t, self.s = 0, int(seed or 0)
        return np.array([0.0, self.s]), {}

    def step(self, action):
        cost = float(self.t in self.cost_steps)
        self.t += 1
        terminated = self.t >= self.terminate_after.get(self.s, np.inf)
        return np.array([self.t, self.s], dtype=np.float64), 1.0, terminated, False, {"cost": cost}
