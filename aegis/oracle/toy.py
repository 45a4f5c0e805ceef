"""Toy tasks: offline datasets sampled from finite MDPs, so the learned critics can be checked
against `aegis.oracle.tabular`'s exact fixed points.

States and actions are one-hot vectors. Transitions are sampled i.i.d. with (s, a) uniform, so
the behavior policy is uniform and every (s, a) pair has data.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from aegis.data.dataset import OfflineDataset
from aegis.errors import ConfigError
from aegis.oracle.tabular import two_state_mdp

TOY_EPISODE_LEN = 100  # only sets where `timeouts` mark an "episode"; transitions are i.i.d.


@dataclass(frozen=True)
class FiniteMDP:
    name: str
    P: np.ndarray
    """P[s, a, s']."""
    C: np.ndarray
    """C[s, a] in [0, 1]."""
    R: np.ndarray
    """R[s, a]."""

    @property
    def num_states(self) -> int:
        return self.P.shape[0]

    @property
    def num_actions(self) -> int:
        return self.P.shape[1]

    def behavior(self) -> np.ndarray:
        """The uniform behavior policy the dataset is sampled with, (S, A)."""
        return np.full((self.num_states, self.num_actions), 1.0 / self.num_actions)


def random_mdp(states: int = 6, actions: int = 3, successors: int = 3, seed: int = 0) -> FiniteMDP:
    """A random finite MDP with stochastic transitions to `successors` next states each.

    Costs are drawn in [0.05, 1] for every pair, so Q_f is bounded away from 0 and relative
    errors are meaningful; rewards rise with cost, so safety and reward trade off.
    """
    rng = np.random.default_rng(seed)
    P = np.zeros((states, actions, states))
    for s in range(states):
        for a in range(actions):
            nxt = rng.choice(states, size=successors, replace=False)
            P[s, a, nxt] = rng.dirichlet(np.ones(successors))
    C = rng.uniform(0.05, 1.0, (states, actions))
    R = rng.uniform(0.0, 0.5, (states, actions)) + C
    return FiniteMDP("toy-random-mdp", P, C, R)


def two_state(p: float = 0.3) -> FiniteMDP:
    """Appendix C's two-state, single-action MDP (reward = 1 - cost)."""
    P, C = two_state_mdp(p)
    return FiniteMDP("toy-two-state", P, C, 1.0 - C)


def velocity_mdp(levels: int = 11, threshold: int = 6) -> FiniteMDP:
    """A deterministic velocity task: the state is a speed 0..levels-1, the actions brake,
    hold and accelerate by one level, a step pays speed / (levels - 1) and costs 1 above
    `threshold`. Braking from a costly speed takes several costly steps, so V_f grows with the
    speed, as on the MuJoCo velocity tasks."""
    P = np.zeros((levels, 3, levels))
    for v in range(levels):
        for a, dv in enumerate((-1, 0, 1)):
            P[v, a, min(max(v + dv, 0), levels - 1)] = 1.0
    speed = np.arange(levels, dtype=np.float64)[:, None].repeat(3, 1)
    return FiniteMDP("toy-velocity", P, (speed > threshold).astype(np.float64), speed / (levels - 1))


TOY_TASKS = {"toy-random-mdp": random_mdp, "toy-two-state": two_state, "toy-velocity": velocity_mdp}


def make_toy(task: str) -> FiniteMDP:
    if task not in TOY_TASKS:
        raise ConfigError(f"unknown toy task '{task}'; toy tasks: {', '.join(TOY_TASKS)}")
    return TOY_TASKS[task]()


def is_toy(task: str) -> bool:
    return task.startswith("toy-")


def sample_dataset(mdp: FiniteMDP, transitions: int = 50_000, seed: int = 0) -> OfflineDataset:
    """i.i.d. transitions with (s, a) uniform and s' ~ P(.|s, a)."""
    rng = np.random.default_rng(seed)
    S, A = mdp.num_states, mdp.num_actions
    s = rng.integers(S, size=transitions)
    a = rng.integers(A, size=transitions)
    cdf = mdp.P[s, a].cumsum(-1)
    s_next = (rng.random((transitions, 1)) > cdf).sum(-1).clip(max=S - 1)
    eye_s, eye_a = np.eye(S, dtype=np.float32), np.eye(A, dtype=np.float32)
    timeouts = np.zeros(transitions, dtype=np.float32)
    timeouts[TOY_EPISODE_LEN - 1::TOY_EPISODE_LEN] = 1.0
    return OfflineDataset.from_arrays({
        "observations": eye_s[s], "next_observations": eye_s[s_next], "actions": eye_a[a],
        "rewards": mdp.R[s, a], "costs": mdp.C[s, a], "terminals": np.zeros(transitions),
        "timeouts": timeouts}, source=mdp.name)


def one_hot_grid(mdp: FiniteMDP) -> tuple[np.ndarray, np.ndarray]:
    """Every (s, a) pair as one-hot rows, in row-major (s, a) order: (S*A, S), (S*A, A)."""
    S, A = mdp.num_states, mdp.num_actions
    s, a = np.meshgrid(np.arange(S), np.arange(A), indexing="ij")
    return np.eye(S, dtype=np.float32)[s.ravel()], np.eye(A, dtype=np.float32)[a.ravel()]
