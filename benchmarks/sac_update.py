"""What one SAC update of a behavior policy costs at a task's observation size.

For the humanoid energy task: Humanoid-v5's default 348-dim observation against the 45 joint
positions and velocities the task observes (aegis/envs/tasks.py). Updates of the two sizes
alternate, so both see the same load; medians over rounds and their ratio, with the load
average. Estimates a training's length as steps x (update + one env step).

    python benchmarks/sac_update.py [--dims 348 45] [--act 17] [--rounds 15] [--updates 40]
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from aegis.behavior.sac import SAC, SACConfig

from machine import load_average


def _batch(in_dim: int, act_dim: int, n: int) -> tuple[torch.Tensor, ...]:
    g = torch.Generator().manual_seed(0)
    x, x2 = torch.randn(n, in_dim, generator=g), torch.randn(n, in_dim, generator=g)
    a = torch.rand(n, act_dim, generator=g) * 2 - 1
    return x, a, torch.randn(n, generator=g), x2, torch.zeros(n)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dims", type=int, nargs="+", default=[348, 45])
    parser.add_argument("--act", type=int, default=17)
    parser.add_argument("--rounds", type=int, default=15)
    parser.add_argument("--updates", type=int, default=40, help="updates per round and size")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--steps", type=int, default=400_000, help="for the training estimate")
    parser.add_argument("--env-ms", type=float, default=0.65,
                        help="one Humanoid-v5 step, measured separately (ms)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    cfg = SACConfig()
    agents = {d: SAC(d, args.act, cfg) for d in args.dims}
    batches = {d: _batch(d, args.act, cfg.batch_size) for d in args.dims}
    for d in args.dims:  # warm-up
        for _ in range(5):
            agents[d].update(*batches[d])
    times: dict[int, list[float]] = {d: [] for d in args.dims}
    for _ in range(args.rounds):
        for d in args.dims:
            start = time.perf_counter()
            for _ in range(args.updates):
                agents[d].update(*batches[d])
            times[d].append((time.perf_counter() - start) / args.updates * 1e3)
    print(f"SAC update, batch {cfg.batch_size}, actor {cfg.actor_hidden}, critics "
          f"{cfg.critic_hidden}, {args.threads} thread(s), {args.rounds} rounds of "
          f"{args.updates}; load average " + load_average())
    base = statistics.median(times[args.dims[0]])
    for d in args.dims:
        ms = statistics.median(times[d])
        hours = args.steps * (ms + args.env_ms) / 1e3 / 3600
        print(f"  obs {d:4d}: median {ms:6.2f} ms/update (min {min(times[d]):6.2f}), "
              f"x{ms / base:.2f} of obs {args.dims[0]}; {args.steps:,} steps ~ {hours:.1f} h")


if __name__ == "__main__":
    main()
