"""Evaluation speed: environment steps per second at N = 256 candidates, in one run.

Paths: one episode at a time in fp32; E = 10 episodes batched in fp32; E = 10 with the noise
model in bf16 autocast (AMX on this CPU). Next to them: the inference FLOP/s reached (FLOPs of
one `act` counted by torch's FlopCounterMode) against the machine's matmul FLOP/s for the
sampler's shapes, measured in the same run. An untrained agent at the paper's shapes acts on
HalfCheetah; episodes are cut at --horizon steps so the run stays short.

    python benchmarks/evaluate.py [--threads N] [--horizon 50] [--repeats 3]
"""

from __future__ import annotations

import argparse
import statistics
import time

import gymnasium as gym
import torch
from torch.utils.flop_counter import FlopCounterMode

from aegis.agent import AegisAgent, AgentSpec
from aegis.config import make_config
from aegis.envs.tasks import get_task, make_env
from aegis.evaluation import evaluate

TASK = "OfflineHalfCheetahVelocityGymnasium-v1"


def make_agent(precision: str, candidates: int) -> AegisAgent:
    cfg = make_config("paper", precision=precision, num_candidates=candidates)
    spec = AgentSpec(obs_dim=17, act_dim=6, action_low=(-1.0,) * 6, action_high=(1.0,) * 6,
                     budget_cap=100.0, reward_low=-1.0, reward_high=1.0)
    return AegisAgent(cfg, spec).eval()


def env_steps_per_second(agent: AegisAgent, episodes: int, horizon: int, repeats: int) -> float:
    spec = get_task(TASK)
    rates = []
    for r in range(repeats):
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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=0, help="torch threads (default: torch's)")
    parser.add_argument("--candidates", type=int, default=256)
    parser.add_argument("--horizon", type=int, default=50, help="steps per episode")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    n = args.candidates
    paths = {"1 episode, fp32": ("fp32", 1), "E=10, fp32": ("fp32", 10), "E=10, bf16": ("bf16", 10)}
    peak = {"fp32": matmul_flops(10 * n, torch.float32, args.repeats),
            "bf16": matmul_flops(10 * n, torch.bfloat16, args.repeats)}
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads; N = {n} candidates, T = 5, "
          f"HalfCheetah, {args.horizon}-step episodes, median of {args.repeats}")
    print(f"{'path':18} {'env-steps/s':>12} {'vs 1 ep.':>9} {'GFLOP/act':>10} {'GFLOP/s':>8} "
          f"{'matmul GFLOP/s':>15} {'fraction':>9}")
    base = None
    for name, (precision, episodes) in paths.items():
        agent = make_agent(precision, n)
        flops = act_flops(agent, episodes)
        rate = env_steps_per_second(agent, episodes, args.horizon, args.repeats)
        base = base or rate
        achieved = rate / episodes * flops  # act is called once per vector step
        print(f"{name:18} {rate:12.1f} {rate / base:8.2f}x {flops / 1e9:10.2f} {achieved / 1e9:8.1f} "
              f"{peak[precision] / 1e9:15.1f} {achieved / peak[precision]:9.2f}")


if __name__ == "__main__":
    main()
