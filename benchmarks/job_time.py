"""How long a `cpu`-preset job will take on this machine, measured before you start one.

A long job has three costs: critic-only steps (the preset's warmup), full steps (critics and
actor) and evaluations. This measures each on this machine, in one run, at 1 thread (how a sweep
runs two jobs side by side) and at 2 threads (one job alone), interleaved so that machine noise
hits every setting alike, and prints medians, the 2-thread speedup and what they make of a job:

  S job    the preset's own: its critic warmup, then S full steps, evaluated as often as
           `sweeps/issue8-critics-long-cpu.toml` does (its `eval_every`, read from the file)
  3S job   `sweeps/issue8-critics-long-3s-cpu.toml` from scratch: the warmup, then 3S full steps

Each is measured alone. Two jobs side by side share the memory bus and run slower than that,
and a real job also computes calibration figures every 2,500 steps: on a 2-core AMD EPYC (AVX2),
where this projected 1.20 h for the S job at 1 thread, two side by side took 1.52-1.53 h (1.27x).
An evaluation here is 10 HalfCheetah episodes of an untrained agent at the preset's shapes,
cut at --horizon steps and scaled to 1000. The data is synthetic (obs 17, act 6).
The step and the acting are compiled, as the preset's `compile = "on"` has a job do (`--eager`
for eager), and fp32, as issue 8's record is.

    python benchmarks/job_time.py [--repeats 3] [--critic-steps 60] [--full-steps 15] [--horizon 100] [--eager]
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from pathlib import Path

import gymnasium as gym
import torch

from aegis.config import PRESETS, make_config
from aegis.envs.tasks import get_task, make_env
from aegis.evaluation import evaluate
from aegis.learner.trainer import Trainer, make_spec
from aegis.sweep.sweepfile import load_sweep

from machine import load_average
from train_step import synthetic_dataset

TASK = "OfflineHalfCheetahVelocityGymnasium-v1"
ACCEPTANCE_SWEEP = Path(__file__).resolve().parents[1] / "sweeps" / "issue8-critics-long-cpu.toml"


def acceptance_eval_every() -> int:
    """The evaluation interval of issue 8's acceptance sweep, as its jobs have it."""
    return load_sweep(ACCEPTANCE_SWEEP).jobs[0].config.eval_every


def jobs(preset: str = "cpu", eval_every: int | None = None) -> dict[str, tuple[int, int, int]]:
    """(critic-only steps, full steps, evaluations) of the preset's S job and its 3S check,
    evaluated every `eval_every` steps (the acceptance sweep's where None)."""
    every = eval_every or acceptance_eval_every()
    warmup = PRESETS[preset]["critic_warmup"]
    s = PRESETS[preset]["steps"] - warmup
    return {f"{name} job ({(warmup + k * s) // 1000}k: {warmup // 1000}k critic, {k * s // 1000}k full, "
            f"{k * s // every} evaluations)": (warmup, k * s, k * s // every)
            for name, k in (("S", 1), ("3S", 3))}


def steps_per_second(trainer: Trainer, full: bool, steps: int) -> float:
    cfg, agent, data = trainer.cfg, trainer.agent, trainer.data
    start = time.perf_counter()
    for _ in range(steps):
        agent.update(data.sample(cfg.critic_batch_size), data.sample(cfg.actor_batch_size) if full else None)
    return steps / (time.perf_counter() - start)


def evaluation_seconds(trainer: Trainer, horizon: int, seed: int) -> float:
    """Seconds of one 10-episode evaluation at delta_0 = 2, scaled from `horizon` to 1000 steps."""
    spec, cfg = get_task(TASK), trainer.cfg
    start = time.perf_counter()
    evaluate(trainer.agent, spec, [2.0], cfg.eval_episodes, cfg.gamma, seed=seed,
             env_factory=lambda: gym.wrappers.TimeLimit(make_env(spec), horizon))
    return (time.perf_counter() - start) * 1000 / horizon


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--critic-steps", type=int, default=60, help="critic-only steps per timing")
    parser.add_argument("--full-steps", type=int, default=15, help="full steps per timing")
    parser.add_argument("--horizon", type=int, default=100, help="steps per evaluation episode timed")
    parser.add_argument("--eager", action="store_true", help="time the eager step and acting")
    args = parser.parse_args()
    print(f"torch {torch.__version__}; {os.cpu_count()} CPUs; load average {load_average()}")
    data = synthetic_dataset()
    cfg = make_config("cpu", precision="fp32", steps=10**9, log_every=10**9, critic_warmup=0,
                      compile="off" if args.eager else "on")
    trainer = Trainer(cfg, data, make_spec(cfg, data, -1.0, 1.0, reward_range=(1.0, 0.0)))
    if not args.eager:
        trainer.agent.compile_step()
        trainer.agent.compile_acting()
    kinds = {"critic-only steps/s": lambda r: steps_per_second(trainer, False, args.critic_steps),
             "full steps/s": lambda r: steps_per_second(trainer, True, args.full_steps),
             "evaluation s": lambda r: evaluation_seconds(trainer, args.horizon, r)}
    start = time.perf_counter()
    for threads in (1, 2):  # warm-up: first calls compile, allocate and pick kernels
        torch.set_num_threads(threads)
        steps_per_second(trainer, False, 2)
        steps_per_second(trainer, True, 2)
        evaluation_seconds(trainer, 10, 0)
    print(f"warm-up ({'eager' if args.eager else 'compiling'}): {time.perf_counter() - start:.0f} s")
    found: dict[tuple[str, int], list[float]] = {}
    for r in range(args.repeats):
        for threads in (1, 2):
            torch.set_num_threads(threads)
            for kind, measure in kinds.items():
                found.setdefault((kind, threads), []).append(measure(r))
    med = {key: statistics.median(values) for key, values in found.items()}
    print(f"\n`cpu` preset shapes, fp32 {'eager' if args.eager else 'compiled'}, median of {args.repeats} interleaved repeats")
    print(f"{'':22} {'1 thread':>10} {'2 threads':>10} {'2 / 1':>7}   spread at 1 thread")
    for kind in kinds:
        one, two = med[(kind, 1)], med[(kind, 2)]
        ratio = one / two if kind.endswith(" s") else two / one  # as a speedup either way
        spread = " ".join(f"{x:.2f}" for x in found[(kind, 1)])
        print(f"{kind:22} {one:10.2f} {two:10.2f} {ratio:6.2f}x   {spread}")
    print("\nprojected hours, each job alone (two side by side took 1.27x this on one machine):")
    for name, (critic, full, evals) in jobs().items():
        hours = {t: (critic / med[("critic-only steps/s", t)] + full / med[("full steps/s", t)]
                     + evals * med[("evaluation s", t)]) / 3600 for t in (1, 2)}
        print(f"  {name}: {hours[1]:.2f} h at 1 thread, {hours[2]:.2f} h at 2 threads")
    print(f"\nload average at the end {load_average()}")


if __name__ == "__main__":
    main()
