"""Learning curves of a sweep's job runs from MLflow: per config (its seeds pooled) and per
evaluation step, the mean over seeds with a 95% interval.

Pure steps, testable without MLflow:
    runs (CurveRun) --group_runs--> Group --build_curves--> Curves (points)
        --render_csv / render_md / plot_curves--> CSV, markdown, PNG
and two parts that talk to MLflow: `read_curve_runs` (runs with each metric's full history) and
`log_on_parent` (the files as artifacts of the sweep's parent run).

A group is every run whose params are equal once the seed is dropped; a config digest apart from
the seed. `pool` drops more fields: `eval_every`, say, which sets when a policy is read but not
how it trains, so a seed evaluated every 2,500 steps and one every 1,250 share a curve, each
step's mean over the seeds that evaluated there (its n). The interval at one step is over the seeds' values there: with 3 or more, scipy's
percentile bootstrap of their mean (fixed random_state, so a rerun gives the same numbers); with 2,
their min and max; with 1, none. A NaN value (CRR with no feasible episode) is left out and n
counts the values that entered the mean. RUNNING runs count too, flagged, so a sweep can be watched
while it runs. A job resumed after its launcher stopped has a new run per attempt; its curve joins
the attempts (`stitch`). A seed that a config lacks and a longer config of it has (a 3S check run
only past S) counts at S from that run cut there (`stand_ins`), noted.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import math
import statistics
from collections import Counter, defaultdict
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from aegis.config import fields_added_later, fields_not_in_digest
from aegis.errors import ConfigError, DataError
from aegis.tables.build import GAP, JobRun, canonical_number, number_or_text
from aegis.tables.read import job_run, quoted, search_job_runs
from aegis.tables.render import markdown_table, number_text
from aegis.tracking.names import CONTINUED_FROM, DIGEST, Kind, metric_key, source_of, tag_is
from aegis.tracking.runs import search as search_all_runs
from aegis.tracking.store import read_store, require_experiment
from aegis.tracking.runs import FAILED, FINISHED, KILLED, KIND, PARENT, RUNNING, SWEEP

EVAL_METRICS = ("eval/fr", "eval/crr", "eval/cost_return_undiscounted", "eval/mean_speed",
                "eval/discounted_speed", "eval/fallback_rate",
                "eval/disagree_rate", "eval/v_f_initial", "eval/first_in_budget_step",
                "eval/q_f_gap_policy", "eval/filter_overspend", "eval/overspend_warned",
                "eval/q_r_gap_policy")
"""Logged per initial budget, as `<name>/<delta0>`."""
CALIB_METRICS = ("calib/q_f_gap_mean", "calib/q_f_gap_p90", "calib/q_r_gap_mean",
                 "calib/q_r_gap_p90", "calib/q_f_mean", "calib/g_c_mean", "calib/q_r_mean",
                 "calib/g_r_mean")
"""Logged without a budget."""
METRICS = EVAL_METRICS + CALIB_METRICS
DEFAULT_BUDGET = 2.0
CONFIDENCE = 0.95
BOOTSTRAP_SEED = 0
# The window of the plateau line's window means, in steps: 8 readings at eval_every = 1,250
# (docs/curves/issue8.md, sections 29 and 31).
WINDOW = 10_000
# The plateau band of issue 8's acceptance: 3S within 0.05 of S.
BAND = 0.05
# The letters of the job names (HalfCheetahVel-a0.9-n8-s0), so labels read like the run names.
SHORT_PARAM = {"alpha": "a", "penalty": "n"}
ARTIFACT_DIR = "curves"


@dataclass(frozen=True)
class CurveRun(JobRun):
    """A job run with the history of each metric it logged (`metrics` holds the latest values)."""

    history: Mapping[str, Sequence[tuple[int, float]]] = field(default_factory=dict)
    """Metric key -> (step, value) in the order logged; a step logged twice (a resumed job
    re-evaluating its last step) keeps its later value."""
    read_from: str = ""
    """Set where this run is a longer config's run standing in for its seed up to this config's
    `steps` (`stand_ins`): that config's `steps`. Empty for a config's own run."""


@dataclass(frozen=True)
class Group:
    """The runs of one config, one per seed."""

    label: str
    task: str
    params: tuple[tuple[str, str], ...]
    """The config minus the seed: (param, canonical value), sorted."""
    runs: tuple[CurveRun, ...]

    @property
    def running(self) -> tuple[CurveRun, ...]:
        return tuple(r for r in self.runs if r.status == RUNNING)


@dataclass(frozen=True)
class Point:
    """One CSV row: a group's mean over seeds of one metric at one step."""

    group: str
    metric: str
    """The metric's key as logged: eval/fr/2.0, calib/q_f_gap_mean."""
    step: int
    mean: float | None
    """None when no seed has a finite value at this step (n = 0)."""
    low: float | None
    high: float | None
    """The interval; None with fewer than 2 values."""
    n: int


@dataclass(frozen=True)
class Curves:
    budget: float
    metrics: tuple[str, ...]
    """The keys that have at least one point, in METRICS order."""
    groups: tuple[Group, ...]
    points: tuple[Point, ...]
    notes: tuple[str, ...] = ()
    warnings: tuple[str, ...] = ()
    title: str = ""

    def curve(self, group: str, metric: str) -> list[Point]:
        return [p for p in self.points if p.group == group and p.metric == metric]


# ---- runs -> points -----------------------------------------------------------------------------

def metric_keys(names: Sequence[str], budget: float = DEFAULT_BUDGET) -> dict[str, str]:
    """name -> logged key: `eval/fr` -> `eval/fr/2.0`, a calib/ name unchanged."""
    keys = {}
    for name in names:
        if name in EVAL_METRICS:
            keys[name] = metric_key(name.removeprefix("eval/"), budget)
        elif name in CALIB_METRICS:
            keys[name] = name
        else:
            raise ConfigError(f"unknown metric '{name}'; metrics: {', '.join(METRICS)}")
    return keys


def group_runs(runs: Iterable[CurveRun], pool: Sequence[str] = ()) -> tuple[list[Group], list[str]]:
    """(groups, warnings): runs whose params are equal apart from the seed and the `pool`
    fields, one run per seed (a FINISHED run over a RUNNING one, then the latest; two FINISHED
    ones are a warning).
    A KILLED or FAILED run is an earlier attempt of its seed's job: the launcher gives a resumed
    job a new run, which logs only the steps after its checkpoint, so the chosen run's curve is
    stitched onto the earlier attempts' (`stitch`). Alone, such runs make no curve. A job that
    trained on from a shorter config's checkpoint has that run's curve up to there before its own
    (`source_curve`)."""
    runs = list(runs)
    by_seed: dict[tuple, dict[str, list[CurveRun]]] = defaultdict(lambda: defaultdict(list))
    by_digest: dict[str, list[CurveRun]] = defaultdict(list)
    for r in runs:
        by_seed[_config(r, pool)][r.seed].append(r)
        by_digest[r.tags.get(DIGEST, "")].append(r)
    warnings, grouped = [], {}
    for config, seeds in by_seed.items():
        chosen = []
        for seed, same in seeds.items():
            live = [r for r in same if r.status in (FINISHED, RUNNING)]
            if not live:
                continue
            pick = max(live, key=lambda r: (r.status == FINISHED, r.start_time))
            done = [r for r in same if r.status == FINISHED]
            if len(done) > 1:
                what = "one job" if not pool else f"one config but {', '.join(pool)}"
                warnings.append(f"{len(done)} FINISHED runs of {what} ({pick.task}, seed {seed}): "
                                + ", ".join(r.run_id for r in done)
                                + f"; counted once (latest, {pick.run_id})")
            earlier = [r for r in same if r.status not in (FINISHED, RUNNING)
                       and r.start_time < pick.start_time]
            source = source_curve([pick, *earlier], by_digest)
            chosen.append(stitch(pick, earlier + ([source] if source else [])))
        if chosen:
            grouped[config] = sorted(chosen, key=lambda r: number_or_text(r.seed))
    for config, extra in stand_ins(grouped).items():
        grouped[config] = sorted(grouped[config] + extra, key=lambda r: number_or_text(r.seed))
    varying = _varying(list(grouped))
    groups = [Group(_label(rs[0].task, dict(config), varying), rs[0].task, config, tuple(rs))
              for config, rs in grouped.items()]
    groups.sort(key=lambda g: (g.task, [number_or_text(dict(g.params).get(k, ""))
                                        for k in varying]))
    return groups, warnings


def stand_ins(grouped: Mapping[tuple, Sequence[CurveRun]]) -> dict[tuple, list[CurveRun]]:
    """Per config, the seeds it lacks that a longer config (the same but a larger `steps`) has:
    that run cut at this config's `steps`, from the shortest such config. Nothing in a training
    step depends on the total (`aegis.learner.trainer.continues`), so up to S a longer run is the
    shorter run of its seed, and a 3S check's seed counts in the means at S. A cut run with no
    point up to S is left out; one that has not reached S yet is RUNNING, so partial."""
    by_rest: dict[tuple, list[tuple[int, tuple]]] = defaultdict(list)
    for config in grouped:
        steps, rest = _steps_and_rest(config)
        if steps is not None:
            by_rest[rest].append((steps, config))
    extra: dict[tuple, list[CurveRun]] = defaultdict(list)
    for same in by_rest.values():
        same.sort()
        for i, (steps, config) in enumerate(same):
            seeds = {r.seed for r in grouped[config]}
            for longer_steps, longer in same[i + 1:]:
                for r in grouped[longer]:
                    cut = None if r.seed in seeds or r.read_from else _cut(r, steps, longer_steps)
                    if cut is not None:
                        extra[config].append(cut)
                        seeds.add(r.seed)
    return dict(extra)


def _cut(run: CurveRun, steps: int, longer_steps: int) -> CurveRun | None:
    """`run` (of `steps = longer_steps`) standing in up to `steps` (`stand_ins`); None where it
    logged nothing up to there."""
    history = {k: cut for k, points in run.history.items()
               if (cut := tuple(p for p in points if p[0] <= steps))}
    if not history:
        return None
    reached = max(p[0] for points in history.values() for p in points) >= steps
    return dataclasses.replace(run, history=history, read_from=str(longer_steps),
                               status=FINISHED if reached else RUNNING)


def _steps_and_rest(params: tuple[tuple[str, str], ...]) -> tuple[int | None, tuple]:
    """A config's `steps` (None where it is not a logged number) and its other params: two
    configs with the same rest differ in `steps` alone."""
    rest = dict(params)
    try:
        steps = int(float(rest.pop("steps")))
    except (KeyError, ValueError):
        steps = None
    return steps, tuple(sorted(rest.items()))


def stitch(run: CurveRun, earlier: Sequence[CurveRun]) -> CurveRun:
    """`run` with each metric's history preceded by the earlier attempts', oldest first; where
    two attempts logged one step (a resume evaluates its checkpoint's step again), the later
    value stands (`_by_step`)."""
    if not earlier:
        return run
    attempts = sorted(earlier, key=lambda r: r.start_time) + [run]
    keys = dict.fromkeys(k for r in attempts for k in r.history)
    history = {k: tuple(point for r in attempts for point in r.history.get(k, ())) for k in keys}
    return dataclasses.replace(run, history=history)


def source_curve(attempts: Sequence[CurveRun], by_digest: Mapping[str, Sequence[CurveRun]],
                 depth: int = 0) -> CurveRun | None:
    """The curve of the run a job's `attempts` trained on from (CONTINUED_FROM, `<digest>@<step>`),
    stitched over that run's own attempts and sources, up to the step it left off; None where the
    job trained from scratch or its source is not in `by_digest`. Its start time is the source's
    first, so that `stitch` puts it before the job's own attempts."""
    found = next(filter(None, (source_of(r.tags.get(CONTINUED_FROM)) for r in attempts)), None)
    if found is None or depth > len(by_digest):
        return None
    digest, step = found
    source = sorted(by_digest.get(digest, ()), key=lambda r: r.start_time)
    if not source:
        return None
    before = source_curve(source, by_digest, depth + 1)
    curve = stitch(source[-1], source[:-1] + ([before] if before else []))
    history = {k: tuple(p for p in points if p[0] <= step) for k, points in curve.history.items()}
    return dataclasses.replace(curve, history=history, start_time=source[0].start_time)


def _config(run: CurveRun, pool: Sequence[str] = ()) -> tuple[tuple[str, str], ...]:
    """The run's params minus the seed, the `pool` fields and the fields outside the digest (how
    it ran, such as `compile`); a field added after the run was recorded reads as the value the
    run had, so the run groups with later runs of its config."""
    keys = (set(run.params) | set(fields_added_later())) - {"seed", *pool, *fields_not_in_digest()}
    return tuple(sorted((k, canonical_number(run.param(k))) for k in keys))


def _varying(configs: Sequence[tuple[tuple[str, str], ...]]) -> list[str]:
    """The params (other than the task, which the label names anyway) that differ across groups."""
    keys = sorted({k for c in configs for k, _ in c} - {"task"})
    return [k for k in keys if len({dict(c).get(k, "") for c in configs}) > 1]


def _label(task: str, params: Mapping[str, str], varying: Sequence[str]) -> str:
    parts = [task] + [f"{SHORT_PARAM.get(k, k)}={params.get(k, GAP)}" for k in varying]
    return " ".join(parts)


def seed_interval(values: Sequence[float]) -> tuple[float | None, float | None]:
    """The 95% interval of the mean of `values` (module docstring)."""
    if len(values) < 2:
        return None, None
    if len(values) == 2:
        return min(values), max(values)
    import numpy as np
    from scipy.stats import bootstrap

    result = bootstrap((np.asarray(values, dtype=float),), np.mean, confidence_level=CONFIDENCE,
                       method="percentile", random_state=BOOTSTRAP_SEED)
    return float(result.confidence_interval.low), float(result.confidence_interval.high)


def build_curves(runs: Iterable[CurveRun], names: Sequence[str] = METRICS,
                 budget: float = DEFAULT_BUDGET, required: bool = False,
                 title: str = "", pool: Sequence[str] = ()) -> Curves:
    """Points per group, metric and step. A metric no run logged is left out; with `required`
    (metrics the user named) that is a DataError. `pool`: config fields that do not split
    groups (`group_runs`, `check_pool`)."""
    runs = list(runs)
    if not runs:
        raise DataError("no job runs to draw")
    keys = metric_keys(names, budget)
    check_pool(pool)
    groups, warnings = group_runs(runs, pool)
    points: list[Point] = []
    for group in groups:
        for key in keys.values():
            per_seed = [_by_step(r.history[key]) for r in group.runs if r.history.get(key)]
            for step in sorted({s for h in per_seed for s in h}):
                values = [h[step] for h in per_seed if step in h and math.isfinite(h[step])]
                low, high = seed_interval(values)
                mean = statistics.fmean(values) if values else None
                points.append(Point(group.label, key, step, mean, low, high, len(values)))
    present = tuple(k for k in keys.values() if any(p.metric == k for p in points))
    absent = [k for k in keys.values() if k not in present]
    if not present or (required and absent):
        which = "any of " if not present and len(absent) > 1 else ""
        raise DataError(f"no {_counted(runs)} job run logged {which}{', '.join(absent)}"
                        + _budgets_logged(runs, absent))
    notes = []
    if pool:
        notes.append(f"pooled over {', '.join(pool)}: runs that differ only in it and the seed are "
                     "one group, each step's mean over the seeds logged there (n)")
    if absent:
        notes.append(f"not logged by any run (left out): {', '.join(absent)}")
    for g in groups:
        for r in g.runs:
            if r.read_from:
                notes.append(f"seed {r.seed} of {g.label}: its run of steps = {r.read_from} up to "
                             f"step {dict(g.params)['steps']}, the same training there")
    running = [r.name for g in groups for r in g.running]
    if running:
        notes.append(f"RUNNING, so partial: {', '.join(running)}")
    return Curves(float(budget), present, tuple(groups), tuple(points), tuple(notes),
                  tuple(warnings), title)


def check_pool(pool: Sequence[str]) -> None:
    """Each field to pool over is a config field other than the task and the seed (ConfigError)."""
    from aegis.config import AegisConfig

    known = [f.name for f in dataclasses.fields(AegisConfig)]
    for name in pool:
        if name not in known:
            raise ConfigError(f"--pool: unknown config field '{name}'")
        if name in ("task", "seed"):
            why = "a curve is of one task" if name == "task" else "seeds are pooled always"
            raise ConfigError(f"--pool: '{name}' cannot be pooled over ({why})")


def _by_step(history: Sequence[tuple[int, float]]) -> dict[int, float]:
    return {int(step): float(value) for step, value in history}


def _counted(runs: Sequence[CurveRun]) -> str:
    return "FINISHED or RUNNING" if any(r.status == RUNNING for r in runs) else "FINISHED"


def _budgets_logged(runs: Sequence[CurveRun], absent: Sequence[str]) -> str:
    """'; budgets logged: 4.0 (pick one with --budget)' when an absent eval metric exists at
    another budget, since a wrong --budget is the likely cause."""
    prefixes = tuple({a.rsplit("/", 1)[0] + "/" for a in absent if a.startswith("eval/")})
    budgets = sorted({k.rsplit("/", 1)[1] for r in runs for k in r.metrics
                      if prefixes and k.startswith(prefixes)}, key=number_or_text)
    return f"; budgets logged: {', '.join(budgets)} (pick one with --budget)" if budgets else ""


# ---- points -> CSV, markdown, PNG ---------------------------------------------------------------

def render_csv(curves: Curves) -> str:
    """group, metric, step, mean, low, high, n; empty cells where a value does not exist."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["group", "metric", "step", "mean", "low", "high", "n"])
    for p in curves.points:
        w.writerow([p.group, p.metric, p.step, number_text(p.mean), number_text(p.low), number_text(p.high), p.n])
    return buf.getvalue()


def format_point(point: Point | None) -> str:
    """`0.95 [0.90, 1.00] (3)`; one seed has no interval: `0.95 (1)`."""
    if point is None or point.mean is None:
        return GAP
    if point.low is None:
        return f"{point.mean:.2f} ({point.n})"
    return f"{point.mean:.2f} [{point.low:.2f}, {point.high:.2f}] ({point.n})"


def halfway_step(steps: int, critic_warmup: int = 0) -> int:
    """S/2 of a run whose actor trains S = steps - critic_warmup steps: the critic warmup
    trains no policy, so a curve's midpoint is halfway through the actor's steps."""
    return critic_warmup + (steps - critic_warmup) // 2


def halfway_rows(curves: Curves) -> list[list[str]]:
    """Per group: the mean CRR at S/2 and at S (its `steps`), their change, and the lowest FR any
    seed had after the first policy evaluation: is the curve still falling where it is read?"""
    crr, fr = metric_key("crr", curves.budget), metric_key("fr", curves.budget)
    rows = []
    for g in curves.groups:
        length = _run_length(g)
        if length is None:
            continue
        steps, warmup = length
        half = halfway_step(steps, warmup)
        at = {p.step: p for p in curves.curve(g.label, crr)}
        a, b = at.get(half), at.get(steps)
        change = (f"{b.mean - a.mean:+.3f}" if a is not None and b is not None
                  and a.mean is not None and b.mean is not None else GAP)
        later = [v for r in g.runs for v in _after_first_policy_evaluation(r.history.get(fr, ()), warmup)]
        rows.append([g.label, f"{steps - warmup}", format_point(a) if a else f"{GAP} (none at {half})",
                     format_point(b) if b else f"{GAP} (none at {steps})", change,
                     f"{min(later):.2f}" if later else GAP, job_hours(g)])
    return rows


def job_hours(group: Group) -> str:
    """The median wall hours of the group's own FINISHED runs (`JobRun.hours`; a stand-in's
    hours are its longer run's), with their count."""
    hours = [h for r in group.runs if r.status == FINISHED and not r.read_from
             and (h := r.hours) is not None]
    return f"{statistics.median(hours):.2f} ({len(hours)})" if hours else GAP


def _trained_on(curves: Curves):
    """Each seed's run of a group trained on past another group's end (the same config but a
    larger `steps`): (long group, run, the shorter group's run of that seed or None, the shorter
    group's steps, the long group's steps, their critic_warmup)."""
    for long in curves.groups:
        for short in curves.groups:
            apart = _steps_apart(long, short)
            if apart is None:
                continue
            s_long, s_short, warmup = apart
            shorter = {r.seed: r for r in short.runs}
            for r in long.runs:
                yield long, r, shorter.get(r.seed), s_short, s_long, warmup


def _end_step(logged: Mapping[int, float], s_long: int) -> int:
    """Where a trained-on run is read at its end: its `steps`, or, short of them (RUNNING), its
    latest reading."""
    return s_long if s_long in logged or not logged else max(logged)


def _end_flag(run: CurveRun, end_step: int, s_long: int, warmup: int) -> str:
    """` @step (running)` where a run is read short of its `steps`, else nothing; the step is the
    actor's, as in the rest of the row."""
    return f" @{end_step - warmup} ({run.status.lower()})" if end_step != s_long else ""


def plateau_rows(curves: Curves) -> list[list[str]]:
    """Per seed of a group trained on past another group's end (the same config but a larger
    `steps`, such as S to 3S): that seed's CRR at the shorter group's end and at its own, and the
    change: is S on a plateau or a peak? The reading at S comes from the shorter group's run of the
    same seed, else from the longer run's own history. A longer run still RUNNING shows its latest
    reading instead, flagged."""
    crr = metric_key("crr", curves.budget)
    rows = []
    for long, r, base, s_short, s_long, warmup in _trained_on(curves):
        own = _by_step(r.history.get(crr, ()))
        at_s = _by_step(base.history.get(crr, ())).get(s_short) if base else None
        at_s = own.get(s_short) if at_s is None else at_s
        end_step = _end_step(own, s_long)
        at_end = own.get(end_step)
        change = (f"{at_end - at_s:+.3f}" if at_s is not None and at_end is not None
                  and math.isfinite(at_s) and math.isfinite(at_end) else GAP)
        rows.append([long.label, str(r.seed), f"{s_short - warmup}", f"{s_long - warmup}",
                     _value(at_s), _value(at_end) + _end_flag(r, end_step, s_long, warmup), change])
    return rows


def window_readings(history: Sequence[tuple[int, float]], end: int, width: int) -> list[float]:
    """The finite readings logged in the window (end - width, end]."""
    return [v for step, v in sorted(_by_step(history).items())
            if end - width < step <= end and math.isfinite(v)]


def window_change_interval(at_s: Sequence[float], at_end: Sequence[float],
                           confidence: float = CONFIDENCE) -> tuple[float, float] | None:
    """Percentile bootstrap interval of mean(at_end) - mean(at_s), each window's readings
    resampled on their own (`aegis.intervals.difference_interval`, as `aegis compare` reads two
    checkpoints' episodes); None with fewer than 2 a side. Neighbouring checkpoints' readings are
    correlated, so this is narrower than the truth."""
    if len(at_s) < 2 or len(at_end) < 2:
        return None
    from aegis.intervals import Bootstrap, Sample, difference_interval

    ci = difference_interval([Sample.of(at_s)], [Sample.of(at_end)],
                             Bootstrap(confidence=confidence, seed=BOOTSTRAP_SEED))
    return ci.low, ci.high


def plateau_window_rows(curves: Curves, width: int = WINDOW,
                        band: float = BAND) -> list[list[str]]:
    """`plateau_rows` read on window means instead of single evaluations: per seed trained on past
    a shorter group's S, the mean of its CRR readings in (S - width, S] and in (end - width, end],
    their change and its interval, and where its curve is flat from (`flat_from`, within `band`).
    A single checkpoint moves by more than the episode noise of its reading (docs/curves/issue8.md,
    section 31), and a window of evaluations averages over checkpoints. The window at S reads the
    shorter group's run of the seed, else the longer run."""
    crr = metric_key("crr", curves.budget)
    rows = []
    for long, r, base, s_short, s_long, warmup in _trained_on(curves):
        own = r.history.get(crr, ())
        a = window_readings(base.history.get(crr, ()), s_short, width) if base else []
        a = a or window_readings(own, s_short, width)
        end_step = _end_step(_by_step(own), s_long)
        b = window_readings(own, end_step, width)
        change, interval = GAP, GAP
        if a and b:
            change = f"{statistics.fmean(b) - statistics.fmean(a):+.3f}"
            ci = window_change_interval(a, b)
            interval = f"[{ci[0]:+.3f}, {ci[1]:+.3f}]" if ci else GAP
        flat = flat_from(own, warmup, end_step, width, band)
        rows.append([long.label, str(r.seed), f"{s_short - warmup}", f"{s_long - warmup}",
                     _window_text(a), _window_text(b) + _end_flag(r, end_step, s_long, warmup), change,
                     interval, GAP if flat is None else str(flat)])
    return rows


def flat_from(history: Sequence[tuple[int, float]], warmup: int, end: int, width: int,
              band: float = BAND) -> int | None:
    """Where a curve flattens: the first window end e = warmup + k * width (k >= 1) from which
    the mean of every later window up to `end` is within `band` of the mean of the window ending
    at e (issue 8's rule for the next S, docs/curves/issue8.md, section 29), as an actor step
    (e - warmup). None when no window end before the last qualifies, or a window is empty."""
    ends = list(range(warmup + width, end + 1, width))
    means = []
    for e in ends:
        readings = window_readings(history, e, width)
        if not readings:
            return None
        means.append(statistics.fmean(readings))
    for k, m in enumerate(means[:-1]):
        if all(abs(later - m) <= band for later in means[k + 1:]):
            return ends[k] - warmup
    return None


def _window_text(readings: Sequence[float]) -> str:
    return f"{statistics.fmean(readings):.3f} ({len(readings)})" if readings else GAP


def _run_length(group: Group) -> tuple[int, int] | None:
    """(steps, critic_warmup) of the group's config; None where `steps` is not a logged number."""
    params = dict(group.params)
    try:
        return int(float(params["steps"])), int(float(params.get("critic_warmup", "0")))
    except (KeyError, ValueError):
        return None


def _steps_apart(long: Group, short: Group) -> tuple[int, int, int] | None:
    """(long's steps, short's steps, their critic_warmup) when the two groups' configs differ in
    `steps` alone and long's is the larger; else None."""
    a, b = _run_length(long), _run_length(short)
    if a is None or b is None or a[0] <= b[0]:
        return None
    same_rest = _steps_and_rest(long.params)[1] == _steps_and_rest(short.params)[1]
    return (a[0], b[0], a[1]) if same_rest else None


def _value(v: float | None) -> str:
    return f"{v:.3f}" if v is not None and math.isfinite(v) else GAP


def _after_first_policy_evaluation(history: Sequence[tuple[int, float]], warmup: int) -> list[float]:
    """The finite values logged after the critic warmup, less the first of them."""
    policy = sorted((step, v) for step, v in _by_step(history).items() if step > warmup)
    return [v for _, v in policy[1:] if math.isfinite(v)]


def render_md(curves: Curves, window: int = WINDOW, band: float = BAND) -> str:
    """One row per group at its last step; a metric whose last step is earlier says so (@step).
    With CRR among the metrics, a second table reads each curve at S/2 and S (`halfway_rows`),
    a third each longer run at S and at its end (`plateau_rows`), and a fourth the same on
    means over windows of `window` steps (`plateau_window_rows`)."""
    header = ["group", "seeds", "step", *curves.metrics]
    rows = []
    for g in curves.groups:
        last = {k: c[-1] for k in curves.metrics if (c := curves.curve(g.label, k))}
        step = max((p.step for p in last.values()), default=0)
        cells = []
        for k in curves.metrics:
            p = last.get(k)
            text = format_point(p)
            cells.append(text + (f" @{p.step}" if p is not None and p.step != step else ""))
        seeds = str(len(g.runs)) + (f" ({len(g.running)} running)" if g.running else "")
        rows.append([g.label, seeds, str(step), *cells])
    out = [curves.title, ""] if curves.title else []
    out += markdown_table(header, rows)
    out += ["", f"Mean over seeds at each group's last evaluation step, {CONFIDENCE:.0%} interval "
                "in brackets (bootstrap over seeds for 3 or more, min-max for 2), seed count in "
                "parentheses."]
    out += [f"- {n}" for n in curves.notes]
    has_crr = metric_key("crr", curves.budget) in curves.metrics
    halfway = halfway_rows(curves) if has_crr else []
    if halfway:
        out += ["", *markdown_table(["group", "S (the actor's steps)", "CRR at S/2", "CRR at S",
                                     "change", "lowest FR after the first", "hours a job"], halfway),
                "", "S is the group's `steps` less its `critic_warmup` (the warmup trains no "
                    "policy), S/2 the step halfway through the actor's; the lowest FR is over "
                    "every seed's policy evaluations after its first. Hours a job: the median "
                    "over FINISHED runs (count in parentheses) of each run's train/wall_seconds, "
                    "its training time summed over resumes, or for a run that predates it, "
                    "MLflow's start to end."]
    plateau = plateau_rows(curves) if has_crr else []
    if plateau:
        out += ["", *markdown_table(["group", "seed", "S", "trained to", "CRR at S", "CRR at its end",
                                     "change"], plateau),
                "", "Each seed of a group that differs from another only in `steps`, trained on "
                    "past that group's S: its CRR at S (the shorter run of the same seed) against "
                    "its CRR at its own end. Steps count the actor's, as above."]
        out += ["", *markdown_table(["group", "seed", "S", "trained to", "window mean at S",
                                     "window mean at its end", "change", "95% interval",
                                     f"flat from (±{band:g})"],
                                    plateau_window_rows(curves, window, band)),
                "", f"The same seeds, each side the mean of the CRR readings in the {window:,} "
                    "steps up to it (their count in parentheses); the interval is a percentile "
                    "bootstrap of the change, each window's readings resampled on their own "
                    "(neighbouring checkpoints are correlated, so it is narrow). Flat from: the "
                    f"first window end (every {window:,} actor steps) from which every later "
                    f"window's mean, up to the run's end, is within {band:g} of that window's."]
    if curves.warnings:
        out += ["", "Warnings:"] + [f"- {w}" for w in curves.warnings]
    return "\n".join(out) + "\n"


def plot_title(key: str, budget: float) -> str:
    if key.startswith("eval/"):
        return f"{key.rsplit('/', 1)[0]} at δ0 = {float(budget)!r}"
    return f"{key} (no budget)"


def plot_curves(curves: Curves, path: str | Path) -> Path:
    """PNG: one panel per metric, step on x, one line per group with its interval shaded;
    RUNNING groups dashed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import FuncFormatter, MaxNLocator

    from aegis.atomic import atomic_write

    n = len(curves.metrics)
    cols = min(3, n)
    rows = math.ceil(n / cols)
    # The legend goes below the panels: group labels run to ~90 characters, and beside them
    # they squeezed the panels and ran over the title.
    fig, axes = plt.subplots(rows, cols, figsize=(4.3 * cols, 3.2 * rows + 0.25 * len(curves.groups)),
                             squeeze=False, layout="constrained")
    colors = plt.get_cmap("tab10" if len(curves.groups) <= 10 else "tab20").colors
    for ax, key in zip(axes.flat, curves.metrics):
        for i, g in enumerate(curves.groups):
            pts = curves.curve(g.label, key)
            if not pts:
                continue
            color = colors[i % len(colors)]
            steps = [p.step for p in pts]
            nan = math.nan
            ax.plot(steps, [nan if p.mean is None else p.mean for p in pts], color=color,
                    linestyle="--" if g.running else "-", marker="." if len(pts) < 30 else None)
            ax.fill_between(steps, [nan if p.low is None else p.low for p in pts],
                            [nan if p.high is None else p.high for p in pts], color=color,
                            alpha=0.2, linewidth=0)
        ax.set_title(plot_title(key, curves.budget), fontsize="medium")
        ax.set_xlabel("training step")
        # Few, short tick labels: step counts like 12500 run into each other at full length.
        ax.xaxis.set_major_locator(MaxNLocator(5, integer=True))
        ax.xaxis.set_major_formatter(FuncFormatter(_step_label))
    for ax in list(axes.flat)[n:]:
        ax.set_axis_off()
    handles = [plt.Line2D([], [], color=colors[i % len(colors)],
                          linestyle="--" if g.running else "-",
                          label=g.label + (" (running)" if g.running else ""))
               for i, g in enumerate(curves.groups)]
    fig.legend(handles=handles, loc="outside lower center", fontsize="small")
    if curves.title:
        fig.suptitle(curves.title)
    path = Path(path)
    atomic_write(path, lambda tmp: fig.savefig(tmp, format="png", dpi=110))
    plt.close(fig)
    return path


# ---- MLflow ------------------------------------------------------------------------------------

def read_curve_runs(experiment: str, keys: Iterable[str], sweep: str = "",
                    finished_only: bool = False, uri: str | None = None) -> list[CurveRun]:
    """The FINISHED (and, unless `finished_only`, RUNNING) job runs of an experiment, with the
    history of each of `keys` they logged."""
    client, uri = read_store(uri)
    runs = search_job_runs(client, uri, experiment, sweep)
    statuses = (FINISHED,) if finished_only else (FINISHED, RUNNING)
    if not any(r.info.status in statuses for r in runs):
        counts = Counter(r.info.status for r in runs)
        raise DataError(f"experiment '{experiment}' has no {' or '.join(statuses)} job runs ("
                        + ", ".join(f"{n} {s}" for s, n in sorted(counts.items())) + ")")
    # KILLED and FAILED runs too: they may be earlier attempts of a job (group_runs).
    kept = [r for r in runs if r.info.status in statuses or r.info.status in (KILLED, FAILED)]
    keys = list(keys)
    out = []
    for r in kept:
        job = job_run(r)
        # Only keys the run logged: a missing one would be a round trip for nothing.
        history = {k: _history(client, r.info.run_id, k) for k in keys if k in r.data.metrics}
        out.append(CurveRun(**job.__dict__, history=history))
    return out


def _history(client, run_id: str, key: str) -> tuple[tuple[int, float], ...]:
    metrics = client.get_metric_history(run_id, key)
    # Logged order, so a step logged twice keeps its later value in _by_step.
    return tuple((m.step, m.value) for m in sorted(metrics, key=lambda m: (m.timestamp, m.step)))


def pick_parent(runs: Iterable[JobRun], parents: Iterable) -> str | None:
    """The sweep parent run (aegis.kind=sweep) of the latest launch that any of `runs` is a
    child of; each launch of a sweep makes its own parent run."""
    ids = {r.tags.get(PARENT) for r in runs}
    candidates = [p for p in parents if p.info.run_id in ids]
    if not candidates:
        return None
    return max(candidates, key=lambda p: p.info.start_time or 0).info.run_id


def log_on_parent(experiment: str, runs: Sequence[JobRun], paths: Sequence[Path],
                  sweep: str = "", uri: str | None = None) -> str | None:
    """Log `paths` under curves/ on the sweep's parent run; its id, or None if there is none."""
    from aegis.tracking.tracker import with_lock_retries

    client, uri = read_store(uri)
    exp = require_experiment(client, experiment, uri)
    if sweep:
        quoted(sweep, "--sweep")  # the same one-line error as the job runs' search
    filt = tag_is(KIND, Kind.SWEEP) + (f" and {tag_is(SWEEP, sweep)}" if sweep else "")
    parent = pick_parent(runs, search_all_runs(client, [exp.experiment_id], filt))
    if parent is None:
        return None
    for path in paths:
        with_lock_retries(lambda p=path: client.log_artifact(parent, str(p), ARTIFACT_DIR))
    return parent


def _step_label(step: float, _pos=None) -> str:
    """12500 -> '12.5k', 1000000 -> '1M', 500 -> '500'."""
    if abs(step) >= 1e6:
        return f"{step / 1e6:g}M"
    if abs(step) >= 1e3:
        return f"{step / 1e3:g}k"
    return f"{step:g}"
