"""`aegis study report FILE|NAME`: the best feasible trial (or the Pareto front), parameter
importances, and two PNGs logged on the study's MLflow parent run:

  history.png     every trial's CRR by trial number (feasible, infeasible, pruned marked apart)
                  and the best feasible CRR so far; a multi-objective study adds FR;
  importance.png  fANOVA importances of the parameters (Optuna's default evaluator, seeded),
                  for CRR (constrained) or for FR and CRR (multi-objective).
  pareto.png      multi-objective only: FR against CRR, the front highlighted.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from aegis.atomic import atomic_write
from aegis.errors import ConfigError

MIN_TRIALS_FOR_IMPORTANCE = 2


@dataclass
class StudyReport:
    name: str
    kind: str
    """constrained or multi."""
    fr_threshold: float | None
    complete: int
    pruned: int
    failed: int
    best: Any = None
    """The best feasible FrozenTrial (constrained), None when no trial is feasible."""
    front: list[Any] = field(default_factory=list)
    """The Pareto-optimal FrozenTrials (multi-objective)."""
    importances: dict[str, dict[str, float]] = field(default_factory=dict)
    """objective name -> {param: importance}."""
    importance_notes: dict[str, str] = field(default_factory=dict)
    """objective name -> why its importances are undefined."""
    plots: list[Path] = field(default_factory=list)
    parent_run_id: str = ""

    def lines(self) -> list[str]:
        out = [f"study {self.name} ({self.kind}): {self.complete} complete, {self.pruned} pruned, "
               f"{self.failed} failed"]
        if self.kind == "constrained":
            if self.best is None:
                out.append(f"no feasible trial (FR >= {self.fr_threshold:g}) yet")
            else:
                out.append(f"best feasible trial (FR >= {self.fr_threshold:g}): "
                           + _trial_line(self.best))
        else:
            out.append(f"Pareto front (maximize FR, CRR): {len(self.front)} trials")
            for t in sorted(self.front, key=lambda t: (-t.values[0], -t.values[1])):
                out.append("  " + _trial_line(t))
        for objective, values in self.importances.items():
            ranked = sorted(values.items(), key=lambda kv: -kv[1])
            out.append(f"importance for {objective}: "
                       + ", ".join(f"{k} {v:.2f}" for k, v in ranked))
        for objective, why in self.importance_notes.items():
            out.append(f"importance for {objective}: undefined ({why})")
        for path in self.plots:
            out.append(f"plot: {path}" + (f" (artifact of run {self.parent_run_id})"
                                          if self.parent_run_id else ""))
        return out


def _trial_line(t) -> str:
    fr, crr = t.user_attrs.get("fr"), t.user_attrs.get("crr")
    params = ", ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}"
                       for k, v in t.params.items())
    run = t.user_attrs.get("mlflow_run_id", "")
    return (f"trial {t.number}  FR {fr:.3f}  CRR {crr:.3f}  {params}"
            + (f"  (MLflow run {run})" if run else ""))


def feasible(trial) -> bool:
    return all(v <= 0 for v in trial.constraints.values())


def build_report(optuna_study, out_dir: Path | None = None) -> StudyReport:
    """The report of a stored study; with `out_dir`, the plots are drawn there."""
    from optuna.trial import TrialState

    trials = optuna_study.get_trials(deepcopy=False)
    objective = optuna_study.user_attrs.get("aegis_objective", {})
    multi = len(optuna_study.directions) > 1
    kind = "multi" if multi else "constrained"
    complete = [t for t in trials if t.state == TrialState.COMPLETE]
    report = StudyReport(optuna_study.study_name, kind,
                         None if multi else objective.get("fr_threshold"),
                         len(complete), sum(t.state == TrialState.PRUNED for t in trials),
                         sum(t.state == TrialState.FAIL for t in trials))
    if multi:
        report.front = list(optuna_study.best_trials) if complete else []
    else:
        ok = [t for t in complete if feasible(t)]
        report.best = max(ok, key=lambda t: t.value) if ok else None
    report.importances, report.importance_notes = importances(optuna_study, multi)
    if out_dir is not None:
        out_dir.mkdir(parents=True, exist_ok=True)
        report.plots = [plot_history(trials, multi, out_dir / "history.png"),
                        plot_importances(report.importances, report.importance_notes,
                                         out_dir / "importance.png")]
        if multi:
            report.plots.append(plot_pareto(trials, report.front, out_dir / "pareto.png"))
    return report


def importances(optuna_study, multi: bool) -> tuple[dict[str, dict[str, float]], dict[str, str]]:
    """fANOVA importances per objective, and for each objective where they are undefined, why."""
    import optuna
    from optuna.trial import TrialState

    complete = [t for t in optuna_study.get_trials(deepcopy=False) if t.state == TrialState.COMPLETE]
    targets = {"FR": lambda t: t.values[0], "CRR": lambda t: t.values[1]} if multi else \
        {"CRR": lambda t: t.value}
    out, notes = {}, {}
    for name, target in targets.items():
        if len(complete) < MIN_TRIALS_FOR_IMPORTANCE:
            notes[name] = f"{len(complete)} complete trials, {MIN_TRIALS_FOR_IMPORTANCE} needed"
            continue
        if len({target(t) for t in complete}) == 1:
            notes[name] = f"every complete trial has the same {name}"
            continue
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            try:
                values = optuna.importance.get_param_importances(
                    optuna_study, evaluator=optuna.importance.FanovaImportanceEvaluator(seed=0),
                    target=target)
            except (RuntimeError, ValueError) as err:  # e.g. every trial has the same params
                notes[name] = str(err).splitlines()[0]
                continue
        if values and all(math.isfinite(v) for v in values.values()):
            out[name] = dict(values)
        else:
            notes[name] = "fANOVA gave no finite values"
    return out, notes


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_history(trials, multi: bool, path: Path) -> Path:
    from optuna.trial import TrialState

    from matplotlib.ticker import MaxNLocator

    plt = _pyplot()
    rows = 2 if multi else 1
    fig, axes = plt.subplots(rows, 1, figsize=(6, 3.2 * rows), squeeze=False)
    series = [("CRR", 1 if multi else 0)] + ([("FR", 0)] if multi else [])
    for ax, (label, index) in zip(axes[:, 0], series):
        best, best_x, best_y = -math.inf, [], []
        for t in sorted(trials, key=lambda t: t.number):
            if t.state == TrialState.COMPLETE:
                value = t.values[index]
                ok = multi or feasible(t)
                ax.scatter(t.number, value, color="tab:blue" if ok else "tab:red",
                           marker="o" if ok else "x", zorder=3)
                if ok and value > best:
                    best = value
            elif t.state == TrialState.PRUNED and t.intermediate_values and not multi:
                ax.scatter(t.number, t.intermediate_values[max(t.intermediate_values)],
                           color="gray", marker="v", zorder=3)
            if best > -math.inf:
                best_x.append(t.number)
                best_y.append(best)
        if best_x:
            ax.step(best_x, best_y, where="post", color="tab:green",
                    label="best so far" + ("" if multi else " (feasible)"))
        ax.scatter([], [], color="tab:blue", marker="o", label="complete" + ("" if multi else ", feasible"))
        if not multi:
            ax.scatter([], [], color="tab:red", marker="x", label="complete, infeasible")
            ax.scatter([], [], color="gray", marker="v", label="pruned (last report)")
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        ax.set_xlabel("trial")
        ax.set_ylabel(label)
        ax.legend(fontsize=7, loc="best")
    axes[0, 0].set_title("optimization history")
    fig.tight_layout()
    atomic_write(path, lambda tmp: fig.savefig(tmp, format="png", dpi=110))
    plt.close(fig)
    return path


def plot_importances(values: dict[str, dict[str, float]], notes: dict[str, str],
                     path: Path) -> Path:
    """One bar chart per objective; an objective whose importances are undefined says why."""
    plt = _pyplot()
    panels = list(values) + [k for k in notes if k not in values]
    fig, axes = plt.subplots(1, len(panels), figsize=(4.5 * len(panels), 3.2), squeeze=False)
    for ax, objective in zip(axes[0], panels):
        ax.set_title(f"for {objective}")
        if objective not in values:
            ax.text(0.5, 0.5, f"undefined:\n{notes[objective]}", ha="center", va="center",
                    wrap=True, transform=ax.transAxes)
            ax.set_axis_off()
            continue
        ranked = sorted(values[objective].items(), key=lambda kv: kv[1])
        ax.barh([k for k, _ in ranked], [v for _, v in ranked], color="tab:blue")
        ax.set_xlabel("importance (fANOVA)")
    fig.tight_layout()
    atomic_write(path, lambda tmp: fig.savefig(tmp, format="png", dpi=110))
    plt.close(fig)
    return path


def plot_pareto(trials, front, path: Path) -> Path:
    from optuna.trial import TrialState

    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(5, 3.8))
    on_front = {t.number for t in front}
    done = [t for t in trials if t.state == TrialState.COMPLETE]
    others = [t for t in done if t.number not in on_front]
    ax.scatter([t.values[1] for t in others], [t.values[0] for t in others], color="gray",
               label="dominated")
    best = sorted((t for t in done if t.number in on_front), key=lambda t: t.values[1])
    ax.plot([t.values[1] for t in best], [t.values[0] for t in best], "o-", color="tab:red",
            label="Pareto front")
    for t in best:
        ax.annotate(str(t.number), (t.values[1], t.values[0]), fontsize=7,
                    textcoords="offset points", xytext=(3, 3))
    ax.set_xlabel("CRR")
    ax.set_ylabel("FR")
    ax.set_title("FR against CRR")
    ax.legend(fontsize=8)
    fig.tight_layout()
    atomic_write(path, lambda tmp: fig.savefig(tmp, format="png", dpi=110))
    plt.close(fig)
    return path


def study_report(target: str, storage: str | None = None, uri: str | None = None,
                 out: Path | None = None, log: bool = True) -> StudyReport:
    """Report on the study of a study file or a study name; logs the plots on its parent run."""
    import optuna

    from aegis.study.runner import find_parent_runs
    from aegis.study.storage import default_storage, journal_path, open_storage, redact
    from aegis.study.studyfile import load_study
    from aegis.tracking.store import existing_experiment, tracking_uri

    uri = uri or tracking_uri()
    experiment = None
    path = Path(target)
    if target.endswith(".toml") or path.is_file():
        study_def = load_study(path)
        name, experiment = study_def.name, study_def.experiment
    else:
        name = target
    storage_url = storage or default_storage(uri)
    journal = journal_path(storage_url)
    if journal is not None and not journal.is_file():
        raise ConfigError(f"no Optuna journal at {journal} (give --storage, or run where the "
                          f"study ran)")
    backend = open_storage(storage_url)
    try:
        optuna_study = optuna.load_study(study_name=name, storage=backend)
    except KeyError:
        names = [s.study_name for s in optuna.get_all_study_summaries(backend)]
        raise ConfigError(f"no study '{name}' in {redact(storage_url)}; studies there: "
                          f"{', '.join(names) or 'none'}") from None
    out_dir = (out or Path("runs") / "studies" / name / "report").resolve()
    report = build_report(optuna_study, out_dir)
    if log:
        client, experiment_id = existing_experiment(uri, experiment or name)
        if experiment_id is not None:
            from aegis.tracking.tracker import with_lock_retries

            runs = find_parent_runs(client, experiment_id, name, redact(storage_url))
            if runs:
                report.parent_run_id = runs[0].info.run_id
                for plot in report.plots:
                    with_lock_retries(lambda p=plot: client.log_artifact(
                        report.parent_run_id, str(p), "report"))
    return report
