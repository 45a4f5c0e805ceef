"""How many of the actor's weight decisions flip if its critic forwards ran in bf16.

On real batches: a trained checkpoint, its own dataset, actor-batch rows with hindsight budgets
delta ~ U(0, cap) as training draws them (`aegis.learner.precision_check.denoising_weight_flips`).
Also the time of those forwards in fp32 and bf16 (median of the batches), with the load average.

    python benchmarks/critic_precision.py CKPT [CKPT ...] [--batches 20] [--rows 2048] [--threads 1]
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from aegis.data.dsrl import read_dsrl
from aegis.data.lookup import resolve_dataset
from aegis.envs.tasks import get_task
from aegis.learner.precision_check import denoising_weight_flips
from aegis.learner.replay import TransitionTensors
from aegis.run import load_agent

from machine import load_average


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoints", nargs="+")
    parser.add_argument("--batches", type=int, default=20)
    parser.add_argument("--rows", type=int, default=2048)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    print(f"{args.batches} batches of {args.rows} rows, {args.threads} thread(s); load average "
          + load_average())
    keys = ("mask_flip", "sign_flip", "clip_flip", "weight_moved", "weight_rel_p50", "weight_rel_p99")
    paths = {"fp32": {}, "bf16 mask": {"bf16_mask": True}, "bf16 adv.": {"bf16_advantage": True}}
    print(f"{'checkpoint':50} " + " ".join(f"{k:>14}" for k in keys) + "  ms: "
          + " ".join(f"{p:>9}" for p in paths))
    for ckpt in args.checkpoints:
        cfg, agent = load_agent(ckpt, "cpu")
        spec = get_task(cfg.task)
        data = TransitionTensors(read_dsrl(resolve_dataset(spec, cfg.dataset), spec), agent.spec)
        rows, times = [], {p: [] for p in paths}
        for _ in range(args.batches):
            b = data.sample(args.rows)
            delta = agent.sample_budgets(args.rows)
            rows.append(denoising_weight_flips(agent, b.obs, b.act, delta))
            for p, kw in paths.items():
                start = time.perf_counter()
                agent.denoising_weights(b.obs, b.act, delta, **kw)
                times[p].append((time.perf_counter() - start) * 1e3)
        med = {k: statistics.median(r[k] for r in rows) for k in keys}
        worst = {k: max(r[k] for r in rows) for k in keys}
        print(f"{ckpt[-50:]:50} " + " ".join(f"{med[k]:14.4f}" for k in keys) + "      "
              + " ".join(f"{statistics.median(times[p]):9.1f}" for p in paths))
        print(f"{'  (worst batch)':50} " + " ".join(f"{worst[k]:14.4f}" for k in keys))


if __name__ == "__main__":
    main()
