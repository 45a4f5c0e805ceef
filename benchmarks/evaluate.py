"""Evaluation speed: environment steps per second at N = 256 and N = 32 candidates, in one run.

Paths: one episode at a time in fp32; E = 10 episodes batched in fp32; E = 10 with the noise
model in bf16 autocast (AMX on this CPU); E = 10 in bf16 with the noise model compiled (what
an evaluation inside a compiled run uses). Next to them: the inference FLOP/s reached (FLOPs of
one `act` counted by torch's FlopCounterMode) against the machine's matmul FLOP/s for the
sampler's shapes, measured in the same run. An untrained agent at the paper's shapes acts on
HalfCheetah; episodes are cut at --horizon steps so the run stays short.

    python benchmarks/evaluate.py [--threads N] [--horizon 50] [--repeats 3] [--candidates 256 32]
"""

from __future__ import annotations

import argparse
import statistics
import time

import gymnasium as gym
import numpy as np
import torch
from torch.utils.flop_counter import FlopCounterMode

from aegis.learner.agent import AegisAgent, AgentSpec
from aegis.config import make_config
from aegis.envs.tasks import get_task, make_env
from aegis.evaluation import evaluate

from machine import load_average

TASK = "OfflineHalfCheetahVelocityGymnasium-v1"


def make_agent(precision: str, candidates: int, compiled: bool = False) -> AegisAgent:
    cfg = make_config("paper", precision=precision, num_candidates=candidates)
    spec = AgentSpec(obs_dim=17, act_dim=6, action_low=(-1.0,) * 6, action_high=(1.0,) * 6,
                     budget_cap=100.0, reward_low=-1.0, reward_high=1.0)
    agent = AegisAgent(cfg, spec).eval()
    if compiled:
        agent.compile_acting()
    return agent


def env_steps_per_second(agent: AegisAgent, episodes: int, horizon: int, repeats: int, seed: int = 0) -> float:
    spec = get_task(TASK)
    rates = []
    for r in range(seed, seed + repeats):
        start = time.perf_counter()
        report = evaluate(agent, spec, [2.0], episodes, 0.99, seed=r,
                          env_factory=lambda: gym.wrappers.TimeLimit(make_env(spec), horizon))
        steps = float(report.results.length.sum())
        rates.append(steps / (time.perf_counter() - start))
    return statistics.median(rates)


def act_flops(agent: AegisAgent, episodes: int) -> int:
    obs = torch.zeros(episodes, 17).numpy()
    budgets = torch.full((episodes,), 2.0).numpy()
    agent.act(obs, budgets)  # warm-up (and compile)
    with FlopCounterMode(display=False) as counter:
        agent.act(obs, budgets)
    return counter.get_total_flops()


def matmul_flops(rows: int, dtype: torch.dtype, repeats: int) -> float:
    shapes = [(rows, 256, 1024), (rows, 1024, 256)]
    mats = [(torch.randn(m, k, dtype=dtype), torch.randn(k, n, dtype=dtype)) for m, k, n in shapes]
    per = sum(2 * m * k * n for m, k, n in shapes)
    rates = []
    for _ in range(repeats):
        start = time.perf_counter()
        for _ in range(10):
            for a, b in mats:
                a @ b
        rates.append(10 * per / (time.perf_counter() - start))
    return statistics.median(rates)


def measure(n: int, args) -> None:
    paths = {"1 episode, fp32": ("fp32", 1, False), "E=10, fp32": ("fp32", 10, False),
             "E=10, bf16": ("bf16", 10, False), "E=10, bf16 compiled": ("bf16", 10, True)}
    peak = {"fp32": matmul_flops(10 * n, torch.float32, args.repeats),
            "bf16": matmul_flops(10 * n, torch.bfloat16, args.repeats)}
    print(f"\nN = {n} candidates, T = 5, HalfCheetah, {args.horizon}-step episodes, median of "
          f"{args.repeats}; load average {load_average()}")
    print(f"{'path':20} {'env-steps/s':>12} {'vs E=10 fp32':>13} {'vs 1 ep.':>9} {'GFLOP/act':>10} "
          f"{'GFLOP/s':>8} {'matmul GFLOP/s':>15} {'fraction':>9}")
    agents = {name: make_agent(precision, n, compiled) for name, (precision, _, compiled) in paths.items()}
    # FLOPs counted eagerly (the compiled path runs the same network)
    flops = {name: act_flops(agents[name], episodes) for name, (_, episodes, compiled) in paths.items()
             if not compiled}
    flops["E=10, bf16 compiled"] = flops["E=10, bf16"]
    agents["E=10, bf16 compiled"].act(np.zeros((10, 17), np.float32), np.full(10, 2.0, np.float32))  # compile
    rates: dict[str, list[float]] = {name: [] for name in paths}
    for r in range(args.repeats):  # interleaved, so machine noise hits every path alike
        for name, (_, episodes, _) in paths.items():
            rates[name].append(env_steps_per_second(agents[name], episodes, args.horizon, 1, seed=r))
    one, batched = statistics.median(rates["1 episode, fp32"]), statistics.median(rates["E=10, fp32"])
    for name, (precision, episodes, _) in paths.items():
        rate = statistics.median(rates[name])
        achieved = rate / episodes * flops[name]  # act is called once per vector step
        print(f"{name:20} {rate:12.1f} {rate / batched:12.2f}x {rate / one:8.2f}x {flops[name] / 1e9:10.2f} "
              f"{achieved / 1e9:8.1f} {peak[precision] / 1e9:15.1f} {achieved / peak[precision]:9.2f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=0, help="torch threads (default: torch's)")
    parser.add_argument("--candidates", type=int, nargs="+", default=[256, 32])
    parser.add_argument("--horizon", type=int, default=50, help="steps per episode")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads; load average {load_average()}")
    for n in args.candidates:
        measure(n, args)
    print(f"\nload average at the end {load_average()}")


if __name__ == "__main__":
    main()
