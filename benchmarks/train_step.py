"""Training iterations per second: fp32 eager against bf16 and the compiled step, in one run.

Two settings, each with every path measured side by side (interleaved repeats, medians):
  paper shapes (obs 17, action 6, critic batch 256, actor batch 2048, T = 5) on --threads;
  the `cpu` preset's shapes (actor batch 512, five critic members) on 1 thread, as a sweep job
  runs. Every timed step is a full one: the preset's critic_warmup is set to 0 here.
Paths: fp32 eager, bf16 eager, fp32 compiled, bf16 compiled (the default for a long run: the
`cpu` preset is bf16, and `compile = "auto"` compiles any run where it pays). Then, for the
default path, where one step's time goes (torch.profiler, grouped by block and by kind of
kernel), the matmul GFLOP/s of the machine for the step's shapes and the fraction of it the
step reaches, and the time the first compiled call took. The load average is printed with it.

    python benchmarks/train_step.py [--threads N] [--repeats R] [--steps K] [--skip-cpu-shapes]
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from collections import defaultdict

import numpy as np
import torch
from torch.profiler import ProfilerActivity, profile, record_function
from torch.utils.flop_counter import FlopCounterMode

from aegis.config import make_config
from aegis.data.dataset import OfflineDataset
from aegis.learner.trainer import Trainer, make_spec

from machine import load_average

OBS, ACT, N = 17, 6, 20_000
PATHS = {"fp32 eager": ("fp32", False), "bf16 eager": ("bf16", False),
         "fp32 compiled": ("fp32", True), "bf16 compiled": ("bf16", True)}
DEFAULT = "bf16 compiled"


def synthetic_dataset(seed: int = 0) -> OfflineDataset:
    rng = np.random.default_rng(seed)
    timeouts = np.zeros(N)
    timeouts[999::1000] = 1
    return OfflineDataset.from_arrays({
        "observations": rng.normal(size=(N, OBS)), "next_observations": rng.normal(size=(N, OBS)),
        "actions": rng.uniform(-1, 1, (N, ACT)), "rewards": rng.normal(size=N),
        "costs": (rng.random(N) < 0.3).astype(float), "terminals": np.zeros(N), "timeouts": timeouts})


def make_trainer(preset: str, precision: str, compiled: bool, data: OfflineDataset) -> tuple[Trainer, float]:
    """A trainer whose step is warm; returns it and the seconds the first (compiling) step took."""
    cfg = make_config(preset, precision=precision, steps=10**9, log_every=10**9, critic_warmup=0,
                      compile="on" if compiled else "off")
    trainer = Trainer(cfg, data, make_spec(cfg, data, -1.0, 1.0))
    if compiled:
        trainer.agent.compile_step()
    start = time.perf_counter()
    one_step(trainer)
    first = time.perf_counter() - start
    one_step(trainer)
    return trainer, first


def one_step(trainer: Trainer) -> None:
    cfg = trainer.cfg
    trainer.agent.update(trainer.data.sample(cfg.critic_batch_size), trainer.data.sample(cfg.actor_batch_size))


def timed_steps(trainer: Trainer, steps: int) -> float:
    start = time.perf_counter()
    for _ in range(steps):
        one_step(trainer)
    return steps / (time.perf_counter() - start)


def step_flops(trainer: Trainer) -> int:
    with FlopCounterMode(display=False) as counter:  # counted on the eager step's ops
        one_step(trainer)
    return counter.get_total_flops()


def matmul_gflops(dtype: torch.dtype, rows: int, repeats: int) -> float:
    """Dense matmul throughput on the step's largest shapes (the noise model's 4x expansion)."""
    shapes = [(rows, 256, 1024), (rows, 1024, 256), (256, 256, 256)]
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


def _kind(name: str) -> str:
    low = name.lower()
    if any(k in low for k in ("aten::mm", "aten::addmm", "aten::bmm", "aten::baddbmm", "mkldnn", "onednn", "linear")):
        return "matmul"
    if "adam" in low or "_foreach" in low:
        return "optimizer"
    if "compiledfxgraph" in low or "cpp_fused" in low or "triton" in low:
        return "inductor kernels (fused pointwise)"
    if any(k in low for k in ("mish", "dropout", "bernoulli", "layer_norm", "native_layer_norm", "_to_copy", "copy_", "exp", "mul", "add", "sub", "div", "where", "clamp", "relu", "tanh", "softplus", "rand")):
        return "pointwise (eager)"
    return "other"


def breakdown(trainer: Trainer, steps: int) -> tuple[dict[str, float], dict[str, float]]:
    """ms per step by block (record_function labels) and by kind of leaf kernel."""
    agent = trainer.agent
    blocks = dict(agent.loss_blocks)
    try:
        for name, fn in blocks.items():
            agent.loss_blocks[name] = _labelled(f"block: {name} losses", fn)
        with profile(activities=[ProfilerActivity.CPU]) as prof:
            for _ in range(steps):
                with record_function("block: batches"):
                    cfg = trainer.cfg
                    critic, actor = trainer.data.sample(cfg.critic_batch_size), trainer.data.sample(cfg.actor_batch_size)
                with record_function("block: update"):
                    agent.update(critic, actor)
    finally:
        agent.loss_blocks.update(blocks)
    by_block: dict[str, float] = {}
    by_kind: dict[str, float] = defaultdict(float)
    for ev in prof.key_averages():
        if ev.key.startswith("block: "):
            by_block[ev.key[len("block: "):]] = ev.cpu_time_total / 1e3 / steps
        elif ev.key.startswith(("aten::", "cpp_", "## Call CompiledFxGraph", "mkldnn", "Optimizer")) or "Adam" in ev.key:
            by_kind[_kind(ev.key)] += ev.self_cpu_time_total / 1e3 / steps
    if "update" in by_block:  # the update's own time outside the three loss blocks: backward and steps
        by_block["backward + optimizer steps + targets"] = by_block.pop("update") - sum(
            v for k, v in by_block.items() if k.endswith("losses"))
    return by_block, dict(by_kind)


def _labelled(label: str, fn):
    def run(*args):
        with record_function(label):
            return fn(*args)
    return run


def measure(preset: str, threads: int, repeats: int, steps: int, data: OfflineDataset, label: str) -> None:
    torch.set_num_threads(threads)
    cfg = make_config(preset)
    print(f"\n== {label}: `{preset}` shapes (critic batch {cfg.critic_batch_size}, actor batch "
          f"{cfg.actor_batch_size}, {cfg.critic_ensemble} critic members, T {cfg.diffusion_steps}), "
          f"{threads} thread(s), median of "
          f"{repeats} x {steps} steps; load average {load_average()}")
    trainers, first = {}, {}
    for name, (precision, compiled) in PATHS.items():
        trainers[name], first[name] = make_trainer(preset, precision, compiled, data)
    rates: dict[str, list[float]] = {p: [] for p in trainers}
    for _ in range(repeats):  # interleaved, so machine noise hits every path alike
        for p, t in trainers.items():
            rates[p].append(timed_steps(t, steps))
    flops = step_flops(trainers["fp32 eager"])
    peak = {"fp32": matmul_gflops(torch.float32, cfg.actor_batch_size, repeats),
            "bf16": matmul_gflops(torch.bfloat16, cfg.actor_batch_size, repeats)}
    base = statistics.median(rates["fp32 eager"])
    print(f"{'path':14} {'it/s':>8} {'vs fp32 eager':>14} {'spread':>13} {'first step s':>13} "
          f"{'GFLOP/s':>8} {'of matmul peak':>15}")
    for p, (precision, _) in PATHS.items():
        med = statistics.median(rates[p])
        spread = f"{min(rates[p]):.1f}-{max(rates[p]):.1f}"
        achieved = med * flops / 1e9
        print(f"{p:14} {med:8.2f} {med / base:13.2f}x {spread:>13} {first[p]:13.1f} {achieved:8.1f} "
              f"{achieved / peak[precision]:14.0%}")
    print(f"matmul peak on these shapes: fp32 {peak['fp32']:.0f}, bf16 {peak['bf16']:.0f} GFLOP/s; "
          f"{flops / 1e9:.2f} GFLOP per step")
    blocks, kinds = breakdown(trainers[DEFAULT], steps)
    total = 1e3 / statistics.median(rates[DEFAULT])
    print(f"where the {DEFAULT} step's {total:.1f} ms go (profiled, so a little slower):")
    print("  by block:  " + ", ".join(f"{k} {v:.1f} ms" for k, v in blocks.items()))
    print("  by kernel: " + ", ".join(f"{k} {v:.1f} ms" for k, v in sorted(kinds.items(), key=lambda kv: -kv[1])))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=2, help="torch threads at paper shapes")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--steps", type=int, default=10, help="updates per timed repeat")
    parser.add_argument("--skip-cpu-shapes", action="store_true", help="only the paper shapes")
    args = parser.parse_args()
    torch.manual_seed(0)
    data = synthetic_dataset()
    print(f"torch {torch.__version__}; {os.cpu_count()} CPUs; load average {load_average()}")
    measure("paper", args.threads, args.repeats, args.steps, data, "paper")
    if not args.skip_cpu_shapes:
        measure("cpu", 1, args.repeats, args.steps * 2, data, "cpu preset")
    print(f"\nload average at the end {load_average()}")


if __name__ == "__main__":
    main()
