"""The shipped behavior policies: load a weights file and act for a batch of environments.

A weights file is a plain dict (so `torch.load(..., weights_only=True)` reads it) holding
fp16 tensors for a few policies of one task: the actor weights of a speed-conditioned SAC
agent's training checkpoints, or (with `kind` "gait") the speed tables of searched gaits.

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


@dataclass(frozen=True)
class BehaviorPolicy:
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
        return self.action_low + (a + 1.0) * 0.5 * (self.action_high - self.action_low)

    def initial_state(self, rng: np.random.Generator) -> float:
        return 0.0

    def step(self, obs: np.ndarray, target_speed: np.ndarray, state: np.ndarray
             ) -> tuple[np.ndarray, np.ndarray]:
        return self.act(obs, target_speed), state


Policy = BehaviorPolicy | GaitPolicy


def actor_record(name: str, steps: int, actor: Actor) -> dict:
    """The fp16 form of one checkpoint, as stored in the weights file."""
    state = {k: v.detach().to(torch.float16).clone() for k, v in actor.state_dict().items()}
    return {"name": name, "steps": int(steps), "state": state}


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
    policies = []
    for record in weights["policies"]:
        actor = Actor(weights["in_dim"], weights["act_dim"], tuple(weights["actor_hidden"]))
        actor.load_state_dict({k: v.float() for k, v in record["state"].items()})
        actor.eval()
        policies.append(BehaviorPolicy(
            record["name"], record["steps"], actor, float(weights["goal_scale"]),
            np.asarray(weights["action_low"], dtype=np.float32),
            np.asarray(weights["action_high"], dtype=np.float32)))
    return policies
