"""What the sweep launcher costs and gains, measured in one run.

1. Parallel speed: 4 identical short jobs (a toy-MDP job, compute-bound, ~10-20 s each) run
   - serially: the launcher with 1 worker, 1 torch thread (the baseline of the ratios), and with
     torch's default threads (all cores);
   - with 2 workers, 1 torch thread each (the launcher's way);
   - naively: 2 workers without any thread limit (each job's torch uses every core).
   Printed: wall times, their ratios to serial, each job's CPU time, the cores the workers got
   (their CPU seconds per wall second: other users of the machine show here), and the launcher's
   overhead per job
   (its wall time for the job, submit to end, minus the job's own run_job time), split into the
   worker's start (python + torch import) and the launcher's share (runs, relay, artifacts, polling).
2. Logging cost: the same short job in this process with the NullTracker, with the MLflow tracker
   (buffered log_batch) and with the events file the workers use, alternated, medians.

Every launch gets its own fresh MLflow store and job directories (identical jobs would otherwise
be skipped as FINISHED). Other processes on the machine make the numbers noisy: the load average
is printed, and --repeats gives medians.

    python benchmarks/sweep.py                 # ~5 minutes on 2 idle cores, far more if loaded:
                                               # the naive variant alone once took 17 minutes
                                               # (26x serial), which is the point it makes
    python benchmarks/sweep.py --repeats 3     # medians; the unlimited-thread variants run once
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import textwrap
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def sweep_file(directory: Path, steps: int, jobs: int) -> Path:
    path = directory / "bench.toml"
    # Identical jobs: the axis only renames them (dataset sampling and training use seed 0).
    path.write_text(textwrap.dedent(f"""
        name = "bench"
        [base]
        preset = "toy"
        task = "toy-random-mdp"
        steps = {steps}
        log_every = 100
        [axes]
        eval_episodes = {list(range(1, jobs + 1))}
    """))
    return path


def launch(path: Path, directory: Path, workers: int, threads: int) -> dict:
    from aegis.sweep.launcher import LaunchOptions, Outcome, run_sweep
    from aegis.sweep.sweepfile import load_sweep
    from aegis.tracking.store import open_store

    uri = f"sqlite:///{directory / 'mlflow.db'}"
    open_store(uri)  # schema creation is a one-off per store, not part of a launch
    sweep = load_sweep(path)
    opts = LaunchOptions.from_sweep(sweep, workers=workers, threads=threads, out=directory / "runs")
    start = time.perf_counter()
    report = run_sweep(sweep, opts, live=False, uri=uri)
    wall = time.perf_counter() - start
    bad = [o for o in report.outcomes if o.outcome != Outcome.FINISHED]
    if bad:
        raise SystemExit(f"benchmark job failed: {bad[0].job.key}: {bad[0].error} ({bad[0].log_path})")
    per_job = [{"launcher_seconds": o.seconds, "job_seconds": o.result["job_seconds"],
                "worker_seconds": o.result["worker_seconds"],
                "train_seconds": o.result["train_seconds"],
                "job_cpu_seconds": o.result["job_cpu_seconds"],
                "worker_cpu_seconds": o.result["worker_cpu_seconds"],
                "torch_threads": o.result["torch_threads"]} for o in report.outcomes]
    return {"wall": wall, "jobs": per_job}


class Timed:
    """Wraps a tracker and adds up the time spent inside each of its methods."""

    def __init__(self, tracker):
        self.tracker = tracker
        self.seconds = {"log_params": 0.0, "log_metrics": 0.0, "log_artifact": 0.0}
        self.calls = dict.fromkeys(self.seconds, 0)

    def _timed(self, name, *args):
        start = time.perf_counter()
        getattr(self.tracker, name)(*args)
        self.seconds[name] += time.perf_counter() - start
        self.calls[name] += 1

    def log_params(self, params):
        self._timed("log_params", params)

    def log_metrics(self, metrics, step):
        self._timed("log_metrics", metrics, step)

    def log_artifact(self, path, artifact_path=None):
        self._timed("log_artifact", path, artifact_path)


def tracker_cost(directory: Path, steps: int, repeats: int) -> dict[str, list[float]]:
    """run_job wall time with each tracker, alternated so drifting load hits all alike, and the
    time spent inside the tracker's calls (the final flush counted with log_metrics)."""
    import torch

    torch.set_num_threads(1)
    from aegis.config import make_config
    from aegis.learner.hooks import NullTracker
    from aegis.jobs.events import EventWriter
    from aegis.run import run_job
    from aegis.tracking.store import ensure_experiment, open_store
    from aegis.tracking.tracker import MlflowTracker

    client = open_store(f"sqlite:///{directory / 'tracker.db'}")
    experiment = ensure_experiment(client, "tracker-cost")
    cfg = make_config("toy", task="toy-random-mdp", steps=steps, log_every=10)
    run_job(cfg, directory / "warm", resume=False)  # first-use imports out of the way
    kinds = ("null", "mlflow", "events")
    times: dict[str, list] = {k: [] for k in kinds} | {f"{k}_inside": [] for k in kinds}
    for r in range(repeats):
        for kind in kinds:
            out = directory / f"tracker-{kind}-{r}"
            if kind == "null":
                tracker = NullTracker()
            elif kind == "mlflow":
                tracker = MlflowTracker(client, client.create_run(experiment).info.run_id)
            else:
                tracker = EventWriter(out.with_suffix(".jsonl"))
            timed = Timed(tracker)
            start = time.perf_counter()
            run_job(cfg, out, tracker=timed, resume=False)
            if kind != "null":  # the final flush belongs to the metrics' cost
                flush_start = time.perf_counter()
                tracker.close()
                timed.seconds["log_metrics"] += time.perf_counter() - flush_start
            times[kind].append(time.perf_counter() - start)
            times[f"{kind}_inside"].append({"seconds": timed.seconds, "calls": timed.calls})
    return times


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=2000, help="training steps per job (default 2000)")
    parser.add_argument("--jobs", type=int, default=4)
    parser.add_argument("--repeats", type=int, default=1, help="launches per variant (medians)")
    parser.add_argument("--repeat-unlimited", action="store_true",
                        help="repeat the variants without thread limits too (default: once)")
    parser.add_argument("--tracker-steps", type=int, default=500)
    parser.add_argument("--tracker-repeats", type=int, default=3)
    parser.add_argument("--json", type=Path, default=None, help="also write the raw figures here")
    args = parser.parse_args()

    os.environ.pop("AEGIS_TEST_FAULT", None)
    variants = {"serial (1 worker x 1 thread)": (1, 1),
                "serial (1 worker, default threads)": (1, 0),
                "2 workers x 1 thread": (2, 1),
                "naive (2 workers, no thread limit)": (2, 0)}
    load_before = os.getloadavg()
    raw: dict = {"load_before": load_before, "steps": args.steps, "jobs": args.jobs, "cpus": os.cpu_count()}
    with tempfile.TemporaryDirectory(prefix="aegis-bench-") as tmp:
        tmp = Path(tmp)
        path = sweep_file(tmp, args.steps, args.jobs)
        runs: dict[str, list[dict]] = {name: [] for name in variants}
        for r in range(args.repeats):
            for name, (workers, threads) in variants.items():
                if threads == 0 and r > 0 and not args.repeat_unlimited:
                    continue  # far slower on a loaded machine; once makes the point
                directory = tmp / f"{r}-{workers}-{threads}"
                directory.mkdir()
                runs[name].append(launch(path, directory, workers, threads))
                runs[name][-1]["load"] = os.getloadavg()[0]
                print(f"  {name}: {runs[name][-1]['wall']:.1f} s "
                      f"(load average {runs[name][-1]['load']:.2f})", flush=True)
        raw["launches"] = runs
        raw["tracker"] = tracker_cost(tmp, args.tracker_steps, args.tracker_repeats)
    raw["load_after"] = os.getloadavg()

    print(f"\n{args.jobs} identical jobs (toy-random-mdp, {args.steps} steps), {os.cpu_count()} CPUs, "
          f"load average before {load_before[0]:.2f}, after {raw['load_after'][0]:.2f}; "
          f"medians of {args.repeats} launches (unlimited-thread variants: "
          f"{len(runs[list(variants)[1]])})")
    serial = statistics.median(l["wall"] for l in runs[next(iter(variants))])
    print(f"{'variant':<38}{'wall s':>9}{'/ serial':>10}{'job s':>8}{'job CPU s':>10}"
          f"{'cores used':>11}{'overhead s/job':>16}{'(start':>8}{'launcher)':>11}")
    for name in variants:
        wall = statistics.median(l["wall"] for l in runs[name])
        jobs = [j for l in runs[name] for j in l["jobs"]]
        job_s = statistics.median(j["job_seconds"] for j in jobs)
        over = statistics.median(j["launcher_seconds"] - j["job_seconds"] for j in jobs)
        start = statistics.median(j["worker_seconds"] - j["job_seconds"] for j in jobs)
        cpu = statistics.median(j["job_cpu_seconds"] for j in jobs)
        # CPU seconds the workers got per wall second: what the machine (and its other users) let us have.
        cores = statistics.median(sum(j["worker_cpu_seconds"] for j in l["jobs"]) / l["wall"]
                                  for l in runs[name])
        print(f"{name:<38}{wall:>9.1f}{wall / serial:>10.2f}{job_s:>8.1f}{cpu:>10.1f}{cores:>11.2f}"
              f"{over:>16.2f}{start:>8.2f}{over - start:>11.2f}")
    names = list(variants)
    pairs = [p["wall"] / s["wall"] for s, p in zip(runs[names[0]], runs[names[2]])]
    print("2 workers / serial, paired by repeat (launched one after the other): "
          + ", ".join(f"{x:.2f}" for x in pairs) + f"; median {statistics.median(pairs):.2f}")
    t = raw["tracker"]
    null = statistics.median(t["null"])
    calls = t["null_inside"][0]["calls"]
    print(f"\nlogging cost: run_job of a toy job, {args.tracker_steps} steps, "
          f"{calls['log_metrics']} log_metrics calls (every 10 steps), {calls['log_artifact']} "
          f"artifacts; medians of {args.tracker_repeats}")
    print(f"  {'tracker':<9}{'run_job s':>10}{'vs null':>9}{'in log_metrics':>16}{'per call':>10}"
          f"{'in log_artifact':>17}")
    for kind in ("null", "mlflow", "events"):
        m = statistics.median(t[kind])
        inside = t[f"{kind}_inside"]
        metrics_s = statistics.median(i["seconds"]["log_metrics"] for i in inside)
        artifact_s = statistics.median(i["seconds"]["log_artifact"] for i in inside)
        print(f"  {kind:<9}{m:>10.2f}{100 * (m - null) / null:>+8.1f}%{metrics_s:>15.3f}s"
              f"{1000 * metrics_s / calls['log_metrics']:>8.2f}ms{artifact_s:>16.3f}s")
    if args.json:
        args.json.write_text(json.dumps(raw, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
