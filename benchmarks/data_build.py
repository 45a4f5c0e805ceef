"""Built-in dataset builds: wall and CPU time of `aegis data make` per task, and whether each
full-size dataset meets the limits of issue 9 (aegis.behavior.build.LIMITS).

For every task with shipped behavior weights (or those named), the full default recipe is
rolled out in this process with one torch thread, into a temp file that is then deleted.
Printed per task: episodes, transitions, the share feasible at delta_0 = 2, the early-overlap
share, the reward and cost return ranges (undiscounted, and discounted at gamma = 0.99), wall
and CPU seconds, and the limit violations (none: "ok"). With --behavior, gait tasks
(SwimmerVel) also time their behavior search, written to a temp file; SAC tasks are skipped
there (an hour or more each; their training time is in their weights file's card).

    python benchmarks/data_build.py                          # every shipped task, ~1-4 min each
    python benchmarks/data_build.py --tasks SwimmerVel --behavior
    python benchmarks/data_build.py --json results.json

The limit is 5 minutes per build on 2 cores; the load average is printed because other
processes on the machine slow the builds.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

BUILD_LIMIT_S = 300


def shipped_tasks() -> list[str]:
    from aegis.behavior.specs import WEIGHTS_DIR
    from aegis.envs.tasks import TASKS

    return [t.short for t in TASKS.values() if (WEIGHTS_DIR / f"{t.short}.pt").is_file()]


def time_build(task: str) -> dict:
    from aegis.behavior.build import limit_violations, make_dataset
    from aegis.data.dsrl import read_card

    with tempfile.TemporaryDirectory() as tmp:
        wall, cpu = time.perf_counter(), time.process_time()
        path = make_dataset(task, Path(tmp) / "data.hdf5", seed=0, progress=False)
        wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
        card = read_card(path)
    stats, disc = card["stats"], card["discounted_returns"]
    return {"task": task, "wall_s": round(wall, 1), "cpu_s": round(cpu, 1),
            "episodes": stats["episodes"], "transitions": stats["transitions"],
            "feasible_share": card["feasible"]["share"],
            "early_overlap_share": card["early_overlap"]["share"],
            "reward_return": [round(stats["reward_return"]["min"], 2),
                              round(stats["reward_return"]["max"], 2)],
            "cost_return": [stats["cost_return"]["min"], stats["cost_return"]["max"]],
            "discounted_reward_return": [disc["reward"]["min"], disc["reward"]["max"]],
            "discounted_cost_return": [disc["cost"]["min"], disc["cost"]["max"]],
            "violations": limit_violations(card)
            + ([f"build took {wall:.0f} s > {BUILD_LIMIT_S} s"] if wall > BUILD_LIMIT_S else [])}


def time_behavior(task: str) -> dict | None:
    from aegis.behavior.specs import behavior_spec
    from aegis.behavior.train import train_behavior

    if behavior_spec(task).gait is None:
        return None
    with tempfile.TemporaryDirectory() as tmp:
        wall, cpu = time.perf_counter(), time.process_time()
        train_behavior(task, seed=0, progress=False, out_path=Path(tmp) / "w.pt")
        return {"task": task, "behavior_wall_s": round(time.perf_counter() - wall, 1),
                "behavior_cpu_s": round(time.process_time() - cpu, 1)}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", nargs="*", default=None,
                        help="short or DSRL task names (default: every task with shipped weights)")
    parser.add_argument("--behavior", action="store_true",
                        help="also time the behavior search of gait tasks")
    parser.add_argument("--json", default="", help="also write the results to this file")
    args = parser.parse_args()

    import torch

    torch.set_num_threads(1)
    tasks = args.tasks or shipped_tasks()
    print(f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores, 1 torch thread")
    results = []
    for task in tasks:
        row = time_build(task)
        if args.behavior:
            row |= time_behavior(task) or {}
        results.append(row)
        verdict = "ok" if not row["violations"] else "; ".join(row["violations"])
        print(f"{row['task']:<16} build {row['wall_s']:>6.1f} s wall {row['cpu_s']:>6.1f} s cpu  "
              f"{row['episodes']} episodes  feasible {row['feasible_share']:.3f}  overlap "
              f"{row['early_overlap_share']:.3f}  reward {row['reward_return']}  "
              f"cost {row['cost_return']}  disc. reward {row['discounted_reward_return']}"
              + (f"  behavior {row['behavior_wall_s']} s" if "behavior_wall_s" in row else "")
              + f"  limits: {verdict}", flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2) + "\n")
    return 0 if all(not r["violations"] for r in results) else 1


if __name__ == "__main__":
    raise SystemExit(main())
