"""The training loop: minibatches in, Algorithm 1's update, hooks out, checkpoints.

The loop knows nothing of evaluation, tracking or tuning; those attach as hooks
(`aegis.learner.hooks`). A NaN or inf loss stops the run with an error naming the loss and the step.
"""

from __future__ import annotations

import logging
import math
import os
import shutil
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from aegis.atomic import atomic_write
from aegis.learner.agent import AegisAgent, AgentSpec
from aegis.learner.checkpoint import load_checkpoint, save_checkpoint
from aegis.learner.compilation import PROBE_STEPS, should_compile
from aegis.config import AegisConfig, config_from_dict
from aegis.data.dataset import OfflineDataset
from aegis.errors import ConfigError, NonFiniteLossError
from aegis.learner.hooks import Hook
from aegis.learner.replay import TransitionTensors

log = logging.getLogger(__name__)


def make_spec(cfg: AegisConfig, data: OfflineDataset, action_low, action_high,
              cost_bound: float = 1.0, reward_range: tuple[float, float] | None = None) -> AgentSpec:
    """Fix the normalization and bounds training uses, from the data and the task.

    Reward normalization multiplies rewards by L / (R_max - R_min), L the longest episode:
    'returns' takes R from the data's undiscounted episode returns (IQL's choice), 'dsrl' from
    the task's DSRL constants `reward_range` = (max, min) reward return (FISOR's code, which
    the paper's implementation builds on), so the penalty n means the same against the reward
    whatever range the data happens to span. With an unbounded cost (the humanoid energy
    task) the budget cap is the data's largest cost over 1 - gamma.
    """
    scale = 1.0
    if cfg.reward_normalization in ("returns", "dsrl"):
        ends = data.episode_ends()
        longest = int(np.diff(np.concatenate([[0], ends])).max())
        if cfg.reward_normalization == "dsrl":
            if reward_range is None or None in reward_range:
                raise ConfigError(f"config field 'reward_normalization' is 'dsrl', but task "
                                  f"'{cfg.task}' has no DSRL reward-return range")
            spread = float(reward_range[0] - reward_range[1])
        else:
            returns = data.reward_returns()
            spread = float(returns.max() - returns.min())
        scale = longest / spread if spread > 1e-8 else 1.0
    bound = cost_bound if math.isfinite(cost_bound) else max(float(data.costs.max()), 1e-6)
    rewards = data.rewards.astype(np.float64) * scale
    mean = std = ()
    if cfg.normalize_observations:
        obs = data.observations.astype(np.float64)
        mean = tuple(float(x) for x in obs.mean(0))
        std = tuple(float(x) for x in np.maximum(obs.std(0), 1e-3))  # constant coordinates stay put
    return AgentSpec(obs_dim=data.obs_dim, act_dim=data.act_dim,
                     action_low=tuple(float(x) for x in np.broadcast_to(action_low, (data.act_dim,))),
                     action_high=tuple(float(x) for x in np.broadcast_to(action_high, (data.act_dim,))),
                     budget_cap=bound / (1.0 - cfg.gamma), reward_low=float(rewards.min()),
                     reward_high=float(rewards.max()), reward_scale=scale, obs_mean=mean, obs_std=std)


@dataclass
class TrainResult:
    step: int
    seconds: float
    steps_per_second: float
    metrics: dict[str, float] = field(default_factory=dict)
    """The last value of every metric published during the run."""


def continues(saved: AegisConfig, cfg: AegisConfig, step: int) -> bool:
    """A checkpoint of `saved` at `step` can start `cfg` when the two differ in `steps` alone
    and it has trained no further than cfg.steps: nothing in a step depends on the total, so
    training on from it is the longer run itself (`test_resume_reproduces_the_uninterrupted_run`)."""
    return saved.replace(steps=cfg.steps).digest() == cfg.digest() and step <= cfg.steps


class Trainer:
    def __init__(self, cfg: AegisConfig, data: OfflineDataset, spec: AgentSpec,
                 hooks: Sequence[Hook] = (), device: str = "cpu", progress: bool = False,
                 checkpoint_path: str | Path | None = None):
        torch.manual_seed(cfg.seed)
        self.cfg, self.spec, self.hooks = cfg, spec, list(hooks)
        self.device, self.progress = torch.device(device), progress
        self.checkpoint_path = Path(checkpoint_path) if checkpoint_path else None
        self.data = TransitionTensors(data, spec, self.device)
        self.agent = AegisAgent(cfg, spec, self.device)
        self.step = 0
        self.latest: dict[str, float] = {}
        self.elapsed = 0.0
        """Wall seconds this run trained before this process took it up (saved in checkpoints)."""
        self._running_since: float | None = None
        self.compile_reason = ""
        """Why the step runs compiled or eager (`aegis.learner.compilation`), once decided."""

    @classmethod
    def resume(cls, checkpoint_path: str | Path, data: OfflineDataset, hooks: Sequence[Hook] = (),
               device: str = "cpu", progress: bool = False, cfg: AegisConfig | None = None) -> Trainer:
        """Continue a run from its checkpoint; the rest of the run is as if never interrupted.
        `cfg`: train on to cfg.steps instead of the checkpoint's own (`continues`)."""
        state = load_checkpoint(checkpoint_path, device)
        saved = config_from_dict(state["config"])
        if cfg is not None and not continues(saved, cfg, int(state["step"])):
            raise ValueError(f"'{checkpoint_path}' cannot start {cfg.digest()}: it is another config")
        trainer = cls(cfg or saved, data, AgentSpec.from_dict(state["spec"]),
                      hooks, device, progress, checkpoint_path)
        trainer.agent.load_full_state(state["agent"])
        trainer.step = int(state["step"])
        trainer.latest = dict(state.get("latest", {}))
        # Training on from another run's checkpoint starts this run's clock at 0: that run
        # counts its own time, so summing runs counts each second once.
        if cfg is None or cfg.digest() == saved.digest():
            trainer.elapsed = float(state.get("elapsed", 0.0))
        torch.set_rng_state(state["rng"]["torch"])
        return trainer

    def state(self) -> dict:
        return {"config": self.cfg.to_dict(), "spec": self.spec.to_dict(), "step": self.step,
                "agent": self.agent.full_state(), "rng": {"torch": torch.get_rng_state()},
                "latest": dict(self.latest), "elapsed": self.wall_seconds()}

    def wall_seconds(self) -> float:
        """This run's training wall time so far, evaluations included, summed over the
        processes that resumed it (logged as train/wall_seconds): unlike MLflow's start and end
        times, it leaves out the time a run waited between an interruption and its resume."""
        now = time.perf_counter()
        return self.elapsed + (now - self._running_since if self._running_since is not None else 0.0)

    def save(self, path: str | Path | None = None) -> Path:
        target = Path(path) if path else self.checkpoint_path
        if target is None:
            raise ValueError("no checkpoint path given")
        return save_checkpoint(target, self.state())

    def keep(self) -> Path | None:
        """With cfg.keep_checkpoints, checkpoint.pt as it is now under checkpoints/step-N.pt: a
        hard link where the file system has them (the next save replaces checkpoint.pt by a new
        file, so the link keeps this one), else a copy. A step already kept is left as it is."""
        if not (self.cfg.keep_checkpoints and self.checkpoint_path):
            return None
        kept = self.checkpoint_path.parent / "checkpoints" / f"step-{self.step:07d}.pt"
        if not kept.exists():
            atomic_write(kept, lambda tmp: _link_or_copy(self.checkpoint_path, tmp))
        return kept

    def publish(self, step: int, metrics: dict[str, float]) -> None:
        self.latest.update(metrics)
        for hook in self.hooks:
            hook.on_metrics(self, step, metrics)

    def run(self) -> TrainResult:
        cfg = self.cfg
        for hook in self.hooks:
            hook.on_train_start(self)
        start, first = time.perf_counter(), self.step
        self._running_since = start
        plan = _CompilePlan(self, first)
        with _progress(self.progress, cfg.steps, self.step, cfg.task) as advance:
            while self.step < cfg.steps:
                plan.before_step()
                self.step += 1
                trains_critics = not cfg.critic_steps or self.step <= cfg.critic_steps
                critic = self.data.sample(cfg.critic_batch_size) if trains_critics else None
                trains_actor = cfg.train_actor and self.step > cfg.critic_warmup
                actor = self.data.sample(cfg.actor_batch_size) if trains_actor else None
                metrics = self.agent.update(critic, actor)
                _check_finite(metrics, self.step)
                if self.step % cfg.log_every == 0 or self.step == cfg.steps:
                    rate = (self.step - first) / max(time.perf_counter() - start, 1e-9)
                    checks = self.agent.precision_figures(actor) if actor is not None else {}
                    self.publish(self.step, {**{k: float(v) for k, v in metrics.items()}, **checks,
                                             "train/steps_per_second": rate,
                                             "train/compiled": float(self.agent.step_compiled),
                                             "train/bf16": float(self.agent.bf16),
                                             "train/wall_seconds": self.wall_seconds()})
                for hook in self.hooks:
                    hook.after_step(self, self.step)
                if self.checkpoint_path and cfg.checkpoint_every and self.step % cfg.checkpoint_every == 0:
                    self.save()
                    self.keep()
                advance()
        seconds = time.perf_counter() - start
        if self.checkpoint_path:
            self.save()
            self.keep()
        for hook in self.hooks:
            hook.on_train_end(self)
        # The clock stops with the final evaluation in it, and its reading is published alone.
        self.elapsed, self._running_since = self.wall_seconds(), None
        self.publish(self.step, {"train/wall_seconds": self.elapsed})
        done = self.step - first
        return TrainResult(self.step, seconds, done / seconds if seconds > 0 else 0.0, dict(self.latest))


def _link_or_copy(source: Path, target: Path) -> None:
    target.unlink(missing_ok=True)
    try:
        os.link(source, target)
    except OSError:  # no hard links on this file system
        shutil.copyfile(source, target)


class _CompilePlan:
    """When the step gets compiled: at once for 'on', never for 'off'; for 'auto', after timing
    PROBE_STEPS eager steps (two warm-up steps first), by `should_compile`'s rule. A critic
    warmup's steps cost about a third of a full one, so 'auto' times full steps only: the
    warmup runs eager."""

    def __init__(self, trainer: Trainer, first: int):
        self.trainer, self.first = trainer, max(first, trainer.cfg.critic_warmup)
        self.decided = False
        self.timer = 0.0
        if trainer.cfg.compile != "auto":
            self._apply(*should_compile(trainer.cfg.compile, None, trainer.device.type))

    def before_step(self) -> None:
        if self.decided:
            return
        done = self.trainer.step - self.first
        if done < 0:
            return
        if done == 2:
            self.timer = time.perf_counter()
        elif done == 2 + PROBE_STEPS or self.trainer.step >= self.trainer.cfg.steps - 1:
            timed = done - 2  # fewer than PROBE_STEPS where the run ends first
            per_step = (time.perf_counter() - self.timer) / timed if timed > 0 else None
            left = per_step * (self.trainer.cfg.steps - self.trainer.step) if per_step else None
            self._apply(*should_compile("auto", left, self.trainer.device.type))

    def _apply(self, compile_now: bool, why: str) -> None:
        self.decided = True
        if compile_now:
            self.trainer.agent.compile_step()
            self.trainer.agent.compile_acting()  # the in-run evaluations
        log.info("training step: %s", why)
        self.trainer.compile_reason = why


def _check_finite(metrics: dict[str, torch.Tensor], step: int) -> None:
    names = [k for k in metrics if k.startswith("loss/")]
    values = torch.stack([metrics[k] for k in names])
    if not bool(torch.isfinite(values).all()):
        bad = next(k for k, v in zip(names, values) if not torch.isfinite(v))
        raise NonFiniteLossError(f"loss '{bad}' became {float(metrics[bad])} at step {step}")


class _progress:
    """A rich progress bar over training steps (a no-op when disabled)."""

    def __init__(self, enabled: bool, total: int, done: int, label: str):
        self.enabled, self.total, self.done, self.label = enabled, total, done, label

    def __enter__(self):
        if not self.enabled:
            return lambda: None
        from rich.progress import (BarColumn, MofNCompleteColumn, Progress, TextColumn,
                                   TimeElapsedColumn, TimeRemainingColumn)

        self._bar = Progress(TextColumn("train {task.description}"), BarColumn(), MofNCompleteColumn(),
                             TimeElapsedColumn(), TimeRemainingColumn())
        self._bar.start()
        task = self._bar.add_task(self.label, total=self.total, completed=self.done)
        return lambda: self._bar.advance(task)

    def __exit__(self, *exc) -> None:
        if self.enabled:
            self._bar.stop()
