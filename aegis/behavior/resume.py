"""The saved state of a behavior agent's SAC training, so a run that a time limit or SIGTERM
stopped goes on from where it stopped when the same command runs again.

It holds all that the next update depends on: the agent with its optimizers, the replay, both
random generators and the environment mid-episode (MuJoCo's state, including the solver's warm
start, the time limit's step count and the env's own generator). A resumed run therefore makes
the same updates as one that never stopped (tests/test_behavior.py checks it on HalfCheetah).
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np
import torch

from aegis.atomic import atomic_write
from aegis.behavior.sac import SAC
from aegis.data.lookup import aegis_data_dir
from aegis.errors import ConfigError, DataError

log = logging.getLogger(__name__)

_MJ_FIELDS = ("qpos", "qvel", "act", "ctrl", "qacc_warmstart", "time")


def state_path(task_short: str, seed: int) -> Path:
    """Where `aegis data behavior` keeps a stopped training: under $AEGIS_DATA_DIR, not beside
    the weights, which may be the installed package's."""
    return aegis_data_dir() / ".behavior" / f"{task_short}-seed{seed}.state.pt"


def load_state(path: Path, identity: dict[str, Any]) -> dict[str, Any] | None:
    """The saved state at `path` if there is one; one for another run is an error."""
    if not path.exists():
        return None
    try:
        saved = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as err:  # a torn or foreign file: say which, do not train over it
        raise DataError(f"{path}: not a behavior training state ({err}); delete it to start over")
    for key, value in identity.items():
        if saved.get(key) != value:
            raise ConfigError(f"{path}: a stopped training with {key} = {saved.get(key)!r}, "
                              f"not {value!r}; rerun with its settings or delete it to start over")
    return saved


def save_state(path: Path, state: dict[str, Any]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(path, lambda tmp: torch.save(state, tmp))
    log.info("training state saved to %s; the same command resumes from step %d",
             path, state["steps_done"])


def _time_limit(env: gym.Env) -> gym.wrappers.TimeLimit:
    while not isinstance(env, gym.wrappers.TimeLimit):
        env = env.env
    return env


def env_state(env: gym.Env) -> dict[str, Any]:
    data = env.unwrapped.data
    return {"mujoco": {f: np.array(getattr(data, f), copy=True) for f in _MJ_FIELDS},
            "elapsed_steps": _time_limit(env)._elapsed_steps,
            "np_random": env.unwrapped.np_random.bit_generator.state}


def restore_env(env: gym.Env, state: dict[str, Any]) -> None:
    """Put a reset env back where `env_state` found it (the wrappers want a reset first)."""
    env.reset()
    model, data = env.unwrapped.model, env.unwrapped.data
    for field, value in state["mujoco"].items():
        if np.ndim(value):
            getattr(data, field)[:] = value
        else:
            setattr(data, field, value)
    mujoco.mj_forward(model, data)
    _time_limit(env)._elapsed_steps = state["elapsed_steps"]
    env.unwrapped.np_random.bit_generator.state = state["np_random"]


def agent_state(agent: SAC) -> dict[str, Any]:
    return {"actor": agent.actor.state_dict(), "critic": agent.critic.state_dict(),
            "target": agent.target.state_dict(), "log_alpha": agent.log_alpha.detach().clone(),
            "actor_opt": agent.actor_opt.state_dict(), "critic_opt": agent.critic_opt.state_dict(),
            "alpha_opt": agent.alpha_opt.state_dict()}


def restore_agent(agent: SAC, state: dict[str, Any]) -> None:
    agent.actor.load_state_dict(state["actor"])
    agent.critic.load_state_dict(state["critic"])
    agent.target.load_state_dict(state["target"])
    with torch.no_grad():
        agent.log_alpha.copy_(state["log_alpha"])
    for name in ("actor_opt", "critic_opt", "alpha_opt"):
        getattr(agent, name).load_state_dict(state[name])
