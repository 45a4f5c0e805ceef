"""One training job end to end: data, trainer, evaluation, checkpoint and artifacts.

`aegis train`, the sweep launcher and Optuna studies all run jobs through `run_job`. It reports
to a `Tracker` (a null one by default) and takes extra hooks, and knows nothing of who called it.
A tracker with `log_dataset` also gets the data the job learned from (`dataset_input`).

The job's directory holds:
  config.json     the resolved config
  checkpoint.pt   the last checkpoint (a rerun with the same config resumes from it)
  checkpoints/    with keep_checkpoints, every checkpoint as step-NNNNNNN.pt
  eval.csv        one row per evaluation episode of the final evaluation (MuJoCo tasks)
  budgets.png     box plots of cost and reward returns against delta_0 (MuJoCo tasks)
  metrics.json    the last value of every metric
"""

from __future__ import annotations

import json
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from aegis.atomic import atomic_write
from aegis.learner.checkpoint import load_checkpoint
from aegis.config import AegisConfig, config_from_dict
from aegis.data.dataset import OfflineDataset
from aegis.errors import ConfigError, DataError
from aegis.learner.hooks import Hook, NullTracker, PeriodicHook, Tracker, TrackingHook
from aegis.oracle.toy import FiniteMDP, is_toy, make_toy, sample_dataset
from aegis.learner.trainer import Trainer, make_spec

TOY_TRANSITIONS = 50_000


@dataclass(frozen=True)
class TaskData:
    """A task's offline data and what the learner must know of its spaces."""

    dataset: OfflineDataset
    action_low: np.ndarray
    action_high: np.ndarray
    cost_bound: float
    source: str
    task: object | None = None
    """The TaskSpec of a MuJoCo task (None for toy tasks)."""
    mdp: FiniteMDP | None = None
    """The finite MDP of a toy task (None for MuJoCo tasks)."""


def load_task_data(cfg: AegisConfig, progress: bool = False) -> TaskData:
    """The toy MDP's sampled dataset, or the DSRL file the lookup order finds (built on first use)."""
    if is_toy(cfg.task):
        if cfg.dataset:
            raise ConfigError("config field 'dataset' must be empty for toy tasks (their data is sampled)")
        mdp = make_toy(cfg.task)
        data = sample_dataset(mdp, TOY_TRANSITIONS, seed=cfg.seed)
        return TaskData(data, np.zeros(mdp.num_actions), np.ones(mdp.num_actions), 1.0,
                        f"{cfg.task} (sampled)", mdp=mdp)
    from aegis.data.dsrl import read_dsrl
    from aegis.data.lookup import resolve_dataset
    from aegis.envs.tasks import get_task, observation_action_dims

    spec = get_task(cfg.task)
    path = resolve_dataset(spec, cfg.dataset, progress=progress)
    _, _, low, high = observation_action_dims(spec)
    return TaskData(read_dsrl(path, spec), low, high, spec.cost_bound, str(path), task=spec)


DIGEST_CHARS = 16
"""Hex digits of a dataset's sha256 kept as its digest (MLflow stores up to 36)."""


def file_digest(path: str | Path) -> str:
    """A dataset file's digest as its runs record it: the first DIGEST_CHARS of its sha256."""
    import hashlib

    sha = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            sha.update(block)
    return sha.hexdigest()[:DIGEST_CHARS]


def dataset_input(cfg: AegisConfig, data: TaskData) -> dict[str, object]:
    """What the job learned from, for the tracker's dataset input: name, digest (of the file's
    bytes, or of how a toy task's data was sampled), source, and the card's summary (its stats
    and provenance; sizes alone for a file without a card)."""
    import hashlib

    if data.mdp is not None:
        recipe = {"task": cfg.task, "transitions": TOY_TRANSITIONS, "seed": cfg.seed}
        digest = hashlib.sha256(json.dumps(recipe, sort_keys=True).encode()).hexdigest()
        return {"name": f"{cfg.task}-sampled", "digest": digest[:DIGEST_CHARS],
                "source_type": "code", "source": "aegis.oracle.toy.sample_dataset", "summary": recipe}
    from aegis.data.dsrl import read_card

    path = Path(data.source)
    card = read_card(path) or {}
    summary = {k: v for k, v in card.items() if isinstance(v, (str, int, float, bool))}
    summary["stats"] = card.get("stats") or {"transitions": len(data.dataset),
                                             "episodes": len(data.dataset.episode_ends())}
    return {"name": path.stem, "digest": file_digest(path), "source_type": "local",
            "source": str(path.resolve()), "summary": summary}


@dataclass
class JobResult:
    config: AegisConfig
    out_dir: Path
    steps: int
    seconds: float
    steps_per_second: float
    metrics: dict[str, float]
    checkpoint: Path
    evaluation: object | None = None
    """The final EvaluationReport (MuJoCo tasks)."""
    oracle: object | None = None
    """The final OracleComparison (toy tasks)."""


def policy_reads(cfg: AegisConfig) -> list[int]:
    """The steps at which a run of `cfg` reads its policy (FR, CRR): its evaluations after the
    critic warmup; the ones before it measure the critics alone."""
    return [s for s in PeriodicHook.schedule(cfg.eval_every, cfg.steps) if s > cfg.critic_warmup]


class _Evaluation:
    """Evaluates the agent the way the task allows; keeps the last report for artifacts."""

    def __init__(self, cfg: AegisConfig, data: TaskData, progress: bool):
        self.cfg, self.data, self.progress = cfg, data, progress
        self.report = None
        if data.task is not None:
            from aegis.evaluation import reward_return_range
            from aegis.evaluation.calibration import calibration_episodes

            self.return_range = reward_return_range(data.dataset, cfg.gamma)
            # The same episodes at every evaluation of every run, so curves compare like with like.
            self.calibration_data = calibration_episodes(data.dataset, seed=0)

    def __call__(self, trainer: Trainer) -> dict[str, float]:
        if self.data.mdp is not None:
            from aegis.oracle.check import compare_to_oracle

            self.report = compare_to_oracle(trainer.agent, self.data.mdp)
            return self.report.metrics()
        if not self.cfg.train_actor:
            return {}
        if trainer.step <= self.cfg.critic_warmup:  # no policy yet: how far the critics are
            return {f"calib/{k}": v for k, v in self.calibrate(trainer.agent).items()}
        from aegis.evaluation import evaluate

        self.report = evaluate(trainer.agent, self.data.task, self.cfg.eval_budgets or None,
                               self.cfg.eval_episodes, self.cfg.gamma, self.cfg.seed,
                               self.return_range, progress=self.progress)
        return {**{f"eval/{k}": v for k, v in self.report.metrics().items()},
                **{f"calib/{k}": v for k, v in self.calibrate(trainer.agent).items()}}

    def first_budget(self) -> float:
        if self.cfg.eval_budgets:
            return self.cfg.eval_budgets[0]
        return self.data.task.default_budget(self.cfg.gamma)

    def calibrate(self, agent) -> dict[str, float]:
        """Q_f - G_c and Q_r - G_r on dataset episodes (aegis.evaluation.calibration)."""
        from aegis.evaluation.calibration import calibrate

        result = calibrate(self.calibration_data, self.cfg.gamma,
                           agent.critic_q_f if agent.feasibility else None, agent.critic_q_r,
                           agent.training_reward, delta0=self.first_budget(),
                           cap=agent.spec.budget_cap if self.data.cost_bound < float("inf") else None)
        return result.metrics()


def run_job(cfg: AegisConfig, out_dir: str | Path, tracker: Tracker | None = None,
            hooks: Sequence[Hook] = (), device: str = "auto", progress: bool = False,
            resume: bool = True) -> JobResult:
    """Train `cfg` into `out_dir`, evaluating every `eval_every` steps and at the end.

    With `resume`, a checkpoint of the same config in `out_dir` is continued (a finished one
    is only re-evaluated); a checkpoint of a different config is an error, never overwritten.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    tracker = tracker or NullTracker()
    device = resolve_device(device)
    data = load_task_data(cfg, progress)
    inputs = dataset_input(cfg, data)
    log_dataset = getattr(tracker, "log_dataset", None)  # optional: NullTracker records nothing
    if log_dataset is not None:
        log_dataset(inputs)
    evaluation = _Evaluation(cfg, data, progress)
    all_hooks = [TrackingHook(tracker), PeriodicHook(cfg.eval_every, evaluation), *hooks]
    ckpt = out / "checkpoint.pt"
    atomic_write(out / "config.json", lambda tmp: tmp.write_text(json.dumps(cfg.to_dict(), indent=2)))
    tracker.log_params(cfg.to_dict())
    found = starting_checkpoint(out, cfg) if resume else None
    start = found[0] if found else None
    if start is not None:
        same_data(start, inputs)
    atomic_write(out / DATASET_FILE, lambda tmp: tmp.write_text(json.dumps(
        {k: inputs[k] for k in ("name", "digest", "source")}, indent=2)))
    if start == ckpt:
        trainer = Trainer.resume(ckpt, data.dataset, all_hooks, device, progress)
    elif start is not None:
        print(f"aegis: training on from {start} (the same config, fewer steps) to step {cfg.steps}",
              file=sys.stderr, flush=True)
        atomic_write(out / "continued_from.txt", lambda tmp: tmp.write_text(f"{start}\n"))
        log_source = getattr(tracker, "log_source", None)  # optional, as log_dataset
        if log_source is not None:  # the store then knows where this run's first steps are
            source = config_from_dict(json.loads((start.parent / "config.json").read_text()))
            log_source(source.digest(), found[1])
        trainer = Trainer.resume(start, data.dataset, all_hooks, device, progress, cfg=cfg)
        trainer.checkpoint_path = ckpt
    else:
        task = data.task
        reward_range = (task.max_reward_return, task.min_reward_return) if task is not None else None
        spec = make_spec(cfg, data.dataset, data.action_low, data.action_high, data.cost_bound,
                         reward_range)
        trainer = Trainer(cfg, data.dataset, spec, all_hooks, device, progress, ckpt)
    result = trainer.run()
    metrics = result.metrics
    atomic_write(out / "metrics.json", lambda tmp: tmp.write_text(json.dumps(metrics, indent=2)))
    _write_artifacts(out, evaluation.report, tracker)
    return JobResult(cfg, out, result.step, result.seconds, result.steps_per_second, metrics, ckpt,
                     evaluation=evaluation.report if data.task is not None else None,
                     oracle=evaluation.report if data.mdp is not None else None)


DATASET_FILE = "dataset.json"
"""Beside a job's checkpoint: the name, digest and source of the data it trains on."""


def same_data(checkpoint: Path, inputs: dict[str, object]) -> None:
    """A ConfigError if `checkpoint` was trained on other data than `inputs` (the config digest
    leaves the data out: a rebuilt built-in dataset keeps the task's name). A directory from
    before DATASET_FILE existed says nothing, and is trusted."""
    record = Path(checkpoint).parent / DATASET_FILE
    try:
        before = json.loads(record.read_text())
    except (OSError, ValueError):
        return
    if before.get("digest") != inputs["digest"]:
        raise ConfigError(f"'{checkpoint}' was trained on {before.get('source')} with digest "
                          f"{before.get('digest')}, and the task's data is now {inputs['source']} "
                          f"with digest {inputs['digest']} (rebuilt or replaced); restore that "
                          f"data to resume it, or train into another output directory")


def starting_checkpoint(out: Path, cfg: AegisConfig) -> tuple[Path, int] | None:
    """The checkpoint a resumed job of `cfg` in `out` starts from, and its step: its own
    checkpoint.pt, else a shorter run's (`shorter_run`), else None (from scratch). A
    checkpoint.pt of another config is a ConfigError: it is never overwritten."""
    ckpt = Path(out) / "checkpoint.pt"
    if not ckpt.exists():
        return shorter_run(Path(out), cfg)
    state = load_checkpoint(ckpt)
    previous = config_from_dict(state["config"])
    if previous.digest() != cfg.digest():
        raise ConfigError(f"'{ckpt}' holds a run of another config (digest {previous.digest()}, "
                          f"this one is {cfg.digest()}); use another output directory")
    return ckpt, int(state["step"])


def shorter_run(out: Path, cfg: AegisConfig) -> tuple[Path, int] | None:
    """The checkpoint, among `out`'s sibling directories, of the same config with fewer steps
    that trained furthest (a sweep keeps each config of a job in its own directory), and its
    step, so that a run with more steps trains on from it instead of from scratch; None if there
    is none."""
    from aegis.learner.trainer import continues

    best, best_step = None, -1
    for sibling in sorted(out.parent.glob("*/config.json")):
        if sibling.parent == out or not (sibling.parent / "checkpoint.pt").exists():
            continue
        try:
            saved = config_from_dict(json.loads(sibling.read_text()))
        except (ValueError, ConfigError, TypeError):
            continue
        if saved.steps >= cfg.steps or saved.replace(steps=cfg.steps).digest() != cfg.digest():
            continue
        try:
            step = int(load_checkpoint(sibling.parent / "checkpoint.pt")["step"])
        except DataError:  # not a checkpoint (a damaged file): start from scratch rather than fail
            continue
        if continues(saved, cfg, step) and step > best_step:
            best, best_step = sibling.parent / "checkpoint.pt", step
    return (best, best_step) if best is not None else None


def _write_artifacts(out: Path, report, tracker: Tracker) -> None:
    tracker.log_artifact(str(out / "config.json"))
    if report is not None and hasattr(report, "write_csv"):
        from aegis.evaluation import plot_budgets

        report.write_csv(out / "eval.csv")
        plot_budgets(report, out / "budgets.png")
        tracker.log_artifact(str(out / "eval.csv"))
        tracker.log_artifact(str(out / "budgets.png"))
    tracker.log_artifact(str(out / "metrics.json"))
    tracker.log_artifact(str(out / "checkpoint.pt"))


def load_agent(checkpoint: str | Path, device: str = "auto"):
    """The config and trained agent in a checkpoint, ready to `act`."""
    from aegis.learner.agent import AegisAgent, AgentSpec

    state = load_checkpoint(checkpoint, resolve_device(device))
    cfg = config_from_dict(state["config"])
    agent = AegisAgent(cfg, AgentSpec.from_dict(state["spec"]), resolve_device(device))
    agent.load_full_state(state["agent"])
    return cfg, agent


def resolve_device(device: str) -> str:
    if device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise ConfigError(f"device '{device}' asked for, but no CUDA device is visible")
    return device
