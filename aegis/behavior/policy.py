"""The shipped behavior policies: load a weights file and act for a batch of environments.

A weights file is a plain dict (so `torch.load(..., weights_only=True)` reads it) holding
fp16 tensors for a few policies of one task: the actor weights of a speed-conditioned SAC
agent's training checkpoints, (with `kind` "sac-table") a speed table of snapshots of SAC
trained on the env's own reward, or (with `kind` "gait") the speed tables of searched gaits.

Every policy acts through `step(obs, target_speed, state) -> (actions, state)`, with one float
of state per environment from `initial_state(rng)`: a gait's oscillator phase; SAC policies
keep none (0.0, drawing nothing from the rng).
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from aegis.action_scaling import to_bounds
from aegis.behavior.gait import KIND as GAIT_KIND
from aegis.behavior.gait import GaitPolicy, gait_policies_from
from aegis.behavior.sac import Actor
from aegis.behavior.specs import behavior_spec
from aegis.errors import DataError

FORMAT = 1


@contextlib.contextmanager
def one_torch_thread():
    """Run torch on one thread inside the block, restoring the setting after.

    These networks are small: a second thread gains little, and on a shared 2-core machine
    OpenMP workers waiting for a busy core made SAC updates 10x slower (measured).
    """
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(before)


class _Stateless:
    """A SAC policy: it keeps no state per environment, and `act` is its step."""

    def initial_state(self, rng: np.random.Generator) -> float:
        return 0.0

    def step(self, obs: np.ndarray, target_speed: np.ndarray, state: np.ndarray
             ) -> tuple[np.ndarray, np.ndarray]:
        return self.act(obs, target_speed), state

    def _in_bounds(self, a: np.ndarray) -> np.ndarray:
        """Actions in [-1, 1] mapped to the env's bounds."""
        return to_bounds(a, self.action_low, self.action_high)


@dataclass(frozen=True)
class BehaviorPolicy(_Stateless):
    """One checkpoint's deterministic action tanh(mean), conditioned on a target speed."""

    name: str
    steps: int
    actor: Actor
    goal_scale: float
    """Target speeds enter the network divided by this (the task's threshold)."""
    action_low: np.ndarray
    action_high: np.ndarray

    def act(self, obs: np.ndarray, target_speed: np.ndarray) -> np.ndarray:
        """Actions (B, act_dim) in the env's bounds for observations (B, obs_dim)."""
        x = np.concatenate([obs, (target_speed / self.goal_scale)[:, None]], axis=1)
        with torch.no_grad():
            a = self.actor.mode(torch.as_tensor(x, dtype=torch.float32)).numpy()
        return self._in_bounds(a)


TABLE_KIND = "sac-table"
"""The weights' `kind` of a speed table of SAC snapshots (no kind: speed-conditioned SAC)."""


@dataclass(frozen=True)
class SpeedTablePolicy(_Stateless):
    """SAC snapshots trained on the env's own reward, by their measured mean speed: each
    environment acts with the snapshot whose speed is nearest its target (deterministic
    tanh(mean) actions), so a target below the slowest or above the fastest gets that one."""

    name: str
    steps: int
    """Training steps of the run the snapshots come from."""
    speed: np.ndarray
    """Measured mean speed of each snapshot (K,), increasing."""
    actors: tuple[Actor, ...]
    action_low: np.ndarray
    action_high: np.ndarray

    def choose(self, target_speed: np.ndarray) -> np.ndarray:
        """The snapshot index for each target (B,)."""
        return np.abs(np.asarray(target_speed, dtype=np.float64)[:, None] - self.speed[None]).argmin(1)

    def act(self, obs: np.ndarray, target_speed: np.ndarray) -> np.ndarray:
        which = self.choose(target_speed)
        a = np.zeros((len(obs), len(self.action_low)), np.float32)
        with torch.no_grad():
            for k in np.unique(which):
                rows = which == k
                a[rows] = self.actors[k].mode(torch.as_tensor(obs[rows], dtype=torch.float32)).numpy()
        return self._in_bounds(a)


Policy = BehaviorPolicy | GaitPolicy | SpeedTablePolicy


def table_record(name: str, steps: int, speeds, records: list[dict]) -> dict:
    """A speed table as stored in the weights file: its snapshots' actor records (fp16) and
    their measured speeds, increasing."""
    return {"name": name, "steps": int(steps),
            "speed": torch.tensor([float(v) for v in speeds], dtype=torch.float64),
            "entries": records}


def actor_record(name: str, steps: int, actor: Actor) -> dict:
    """The fp16 form of one checkpoint, as stored in the weights file."""
    state = {k: v.detach().to(torch.float16).clone() for k, v in actor.state_dict().items()}
    return {"name": name, "steps": int(steps), "state": state}


def actor_from(record: dict, in_dim: int, act_dim: int, hidden) -> Actor:
    """The float32 actor of a stored checkpoint record (`actor_record`), in eval mode."""
    actor = Actor(in_dim, act_dim, tuple(hidden))
    actor.load_state_dict({k: v.float() for k, v in record["state"].items()})
    return actor.eval()


def load_weights(task: str, path: Path | None = None) -> dict:
    """The raw weights dict of `task` (default: the package's file); DataError if absent."""
    spec = behavior_spec(task)
    path = Path(path) if path is not None else spec.weights_path
    if not path.is_file():
        raise DataError(f"no behavior policies for task '{spec.task.name}' ({path}); "
                        f"train them with `aegis data behavior {spec.task.name}`")
    try:
        weights = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # torch raises several types for a corrupt or foreign file
        raise DataError(f"{path}: not a behavior weights file ({type(err).__name__})") from None
    if not isinstance(weights, dict) or weights.get("format") != FORMAT:
        raise DataError(f"{path}: not a behavior weights file of format {FORMAT}")
    if weights.get("task") != spec.task.name:
        raise DataError(f"{path}: holds policies for '{weights.get('task')}', "
                        f"not '{spec.task.name}'")
    try:
        policies_from(weights)
    except (KeyError, TypeError, ValueError, RuntimeError) as err:
        raise DataError(f"{path}: a malformed policy record ({type(err).__name__}: "
                        f"{str(err).splitlines()[0] if str(err) else ''})") from None
    return weights


def load_policies(task: str, path: Path | None = None) -> list[Policy]:
    return policies_from(load_weights(task, path))


def policies_from(weights: dict) -> list[Policy]:
    """The policies of a weights dict, in training order: SAC checkpoints as float32 actors,
    gait tables (kind "gait") as GaitPolicy."""
    if weights.get("kind") == GAIT_KIND:
        return gait_policies_from(weights)
    if weights.get("kind") == TABLE_KIND:
        return [_table_from(weights, record) for record in weights["policies"]]
    policies = []
    for record in weights["policies"]:
        actor = actor_from(record, weights["in_dim"], weights["act_dim"], weights["actor_hidden"])
        policies.append(BehaviorPolicy(
            record["name"], record["steps"], actor, float(weights["goal_scale"]),
            np.asarray(weights["action_low"], dtype=np.float32),
            np.asarray(weights["action_high"], dtype=np.float32)))
    return policies


def _table_from(weights: dict, record: dict) -> SpeedTablePolicy:
    speed = record["speed"].double().numpy()
    if len(speed) != len(record["entries"]) or not np.all(np.diff(speed) > 0):
        raise ValueError(f"table '{record['name']}': {len(speed)} speeds for "
                         f"{len(record['entries'])} snapshots, or not increasing")
    actors = tuple(actor_from(entry, weights["in_dim"], weights["act_dim"], weights["actor_hidden"])
                   for entry in record["entries"])
    return SpeedTablePolicy(record["name"], record["steps"], speed, actors,
                            np.asarray(weights["action_low"], dtype=np.float32),
                            np.asarray(weights["action_high"], dtype=np.float32))
