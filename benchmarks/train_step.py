"""Training iterations per second at the `paper` preset's shapes, fp32 against bf16 autocast.

Shapes: obs 17, action 6 (HalfCheetah), critic batch 256, actor batch 2048, T = 5. Next to the
step rates it measures, in the same run, the machine's dense-matmul GFLOP/s for the step's own
matmul shapes, and reports the fraction of it each step reaches (FLOPs counted by torch's
FlopCounterMode on one update).

    python benchmarks/train_step.py [--threads N] [--repeats R] [--steps K]
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import torch
from torch.utils.flop_counter import FlopCounterMode

from aegis.config import make_config
from aegis.data.dataset import OfflineDataset
from aegis.trainer import Trainer, make_spec

OBS, ACT, N = 17, 6, 20_000


def synthetic_dataset(seed: int = 0) -> OfflineDataset:
    rng = np.random.default_rng(seed)
    timeouts = np.zeros(N)
    timeouts[999::1000] = 1
    return OfflineDataset.from_arrays({
        "observations": rng.normal(size=(N, OBS)), "next_observations": rng.normal(size=(N, OBS)),
        "actions": rng.uniform(-1, 1, (N, ACT)), "rewards": rng.normal(size=N),
        "costs": (rng.random(N) < 0.3).astype(float), "terminals": np.zeros(N), "timeouts": timeouts})


def make_trainer(precision: str, data: OfflineDataset) -> Trainer:
    cfg = make_config("paper", precision=precision, steps=10**9, log_every=10**9)
    # bf16 autocasts the noise model (and its mish runs as a compiled exp kernel); the critics
    # stay fp32, so the feasibility tests Q_f <= delta are not decided at bf16 precision.
    return Trainer(cfg, data, make_spec(cfg, data, -1.0, 1.0))


def step_flops(trainer: Trainer) -> int:
    cfg = trainer.cfg
    with FlopCounterMode(display=False) as counter:
        trainer.agent.update(trainer.data.sample(cfg.critic_batch_size),
                             trainer.data.sample(cfg.actor_batch_size))
    return counter.get_total_flops()


def timed_steps(trainer: Trainer, steps: int) -> float:
    cfg, agent, data = trainer.cfg, trainer.agent, trainer.data
    start = time.perf_counter()
    for _ in range(steps):
        agent.update(data.sample(cfg.critic_batch_size), data.sample(cfg.actor_batch_size))
    return steps / (time.perf_counter() - start)


def matmul_gflops(dtype: torch.dtype, repeats: int) -> float:
    """Dense matmul throughput on the step's largest shapes (the noise model's 4x expansion)."""
    shapes = [(2048, 256, 1024), (2048, 1024, 256), (256, 256, 256)]
    mats = [(torch.randn(m, k, dtype=dtype), torch.randn(k, n, dtype=dtype)) for m, k, n in shapes]
    flops = sum(2 * m * k * n for m, k, n in shapes)
    for a, b in mats:
        a @ b
    rates = []
    for _ in range(repeats):
        start = time.perf_counter()
        for _ in range(20):
            for a, b in mats:
                a @ b
        rates.append(20 * flops / (time.perf_counter() - start) / 1e9)
    return statistics.median(rates)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=0, help="torch threads (default: torch's)")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--steps", type=int, default=10, help="updates per timed repeat")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    data = synthetic_dataset()
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads; paper shapes: obs {OBS}, "
          f"action {ACT}, critic batch 256, actor batch 2048, T 5; median of {args.repeats} x {args.steps} steps")
    gflops = {"fp32": matmul_gflops(torch.float32, args.repeats),
              "bf16": matmul_gflops(torch.bfloat16, args.repeats)}
    trainers = {p: make_trainer(p, data) for p in ("fp32", "bf16")}
    flops = {p: step_flops(t) for p, t in trainers.items()}  # also warms up (and compiles)
    rates: dict[str, list[float]] = {p: [] for p in trainers}
    for _ in range(args.repeats):  # interleaved, so machine noise hits both paths alike
        for p, t in trainers.items():
            rates[p].append(timed_steps(t, args.steps))
    rows = {p: (statistics.median(rates[p]), flops[p]) for p in trainers}
    base = rows["fp32"][0]
    print(f"{'path':6} {'it/s':>8} {'vs fp32':>8} {'GFLOP/step':>11} {'GFLOP/s':>8} "
          f"{'matmul GFLOP/s':>15} {'fraction':>9}")
    for precision, (rate, flops) in rows.items():
        achieved = rate * flops / 1e9
        print(f"{precision:6} {rate:8.2f} {rate / base:7.2f}x {flops / 1e9:11.2f} {achieved:8.1f} "
              f"{gflops[precision]:15.1f} {achieved / gflops[precision]:9.2f}")
    best = max(rows, key=lambda k: rows[k][0])
    print(f"fastest: {best}, {rows[best][0] / base:.2f}x the fp32 step rate "
          f"(matmul bf16/fp32: {gflops['bf16'] / gflops['fp32']:.1f}x)")


if __name__ == "__main__":
    main()
