"""The tracking vocabulary, in one place: run statuses, run kinds, tag and attribute names, metric
key formats, and the search filters built from them.

Everything that writes runs (the sweep launcher, the study runner and objective) and everything
that reads them (tables, curves, the UI links, resuming) takes its names from here. Pure
constants: importing this costs nothing and imports no mlflow.
"""

from __future__ import annotations

import enum


class RunStatus(enum.StrEnum):
    """MLflow's run statuses that aegis sets or reads (equal to MLflow's strings)."""

    RUNNING = "RUNNING"
    FINISHED = "FINISHED"
    FAILED = "FAILED"
    KILLED = "KILLED"


class Kind(enum.StrEnum):
    """The `aegis.kind` tag: what a run is."""

    SWEEP = "sweep"
    """A sweep launch's parent run."""
    JOB = "job"
    """One sweep job's attempt."""
    STUDY = "study"
    """A study's parent run."""
    TRIAL = "trial"
    """One Optuna trial."""


# ---- tags ---------------------------------------------------------------------------------------

KIND = "aegis.kind"
SWEEP, SWEEP_FILE, JOB_KEY = "aegis.sweep", "aegis.sweep_file", "aegis.job_key"
DIGEST = "aegis.config_digest"
CONTINUED_FROM = "aegis.continued_from"
"""On a job run that trained on from a shorter config's checkpoint: `<its digest>@<step>`."""
TASK, METHOD, ATTEMPT, ERROR = "aegis.task", "aegis.method", "aegis.attempt", "aegis.error"
GIT_COMMIT, GIT_DIRTY, HOST = "aegis.git_commit", "aegis.git_dirty", "aegis.host"
LAUNCHER_HOST, LAUNCHER_PID, LAUNCHER_STARTED = ("aegis.launcher_host", "aegis.launcher_pid",
                                                 "aegis.launcher_started")
THREADS = "aegis.threads"
"""On a job run: the torch threads its worker was limited to (0: torch's default, all cores)."""
COMMAND, OVERRIDES = "aegis.command", "aegis.overrides"
"""On a sweep's or study's parent run: the command line that started it, and its overrides."""
STUDY, STUDY_FILE, STORAGE, OBJECTIVE = ("aegis.study", "aegis.study_file", "aegis.storage",
                                         "aegis.objective")
TRIAL_NUMBER, TRIAL_STATE, CRR_DEFINED = ("aegis.trial_number", "aegis.trial_state",
                                          "aegis.crr_defined")
PARENT = "mlflow.parentRunId"
NOTE = "mlflow.note.content"
MAX_TAG_CHARS = 7000  # MLflow 3 allows 8000 characters per tag value

DATASET_CONTEXT = "training"
"""The `mlflow.data.context` of the dataset input every job logs (the data it learned from)."""

# ---- attributes (search filters) ----------------------------------------------------------------

STATUS_ATTR = "attributes.status"


def continued_from(digest: str, step: int) -> str:
    """The CONTINUED_FROM value of a run that trained on from step `step` of config `digest`."""
    return f"{digest}@{int(step)}"


def source_of(value: str | None) -> tuple[str, int] | None:
    """(digest, step) of a CONTINUED_FROM value; None where there is none or it is malformed."""
    digest, _, step = (value or "").rpartition("@")
    return (digest, int(step)) if digest and step.isdigit() else None


def tag_is(key: str, value: str) -> str:
    """The search filter `tags."key" = 'value'`; a value holding a single quote goes in double
    quotes instead. MLflow's filter grammar has no escapes (`'it\\'s'` matches nothing), so a value
    holding both kinds of quote cannot be searched for: a ValueError."""
    return f"tags.\"{key}\" = {_literal(str(value))}"


def status_is(status: RunStatus) -> str:
    return f"{STATUS_ATTR} = '{RunStatus(status)}'"


def _literal(value: str) -> str:
    if "'" not in value:
        return f"'{value}'"
    if '"' not in value:
        return f'"{value}"'
    raise ValueError(f"MLflow's search cannot match a value holding both kinds of quote: {value!r}")


# ---- metric keys --------------------------------------------------------------------------------

EVAL_PREFIX, CALIB_PREFIX = "eval/", "calib/"
OBJECTIVE_FR, OBJECTIVE_CRR = "objective/fr", "objective/crr"
"""A trial's objective values (the mean over its seeds)."""
BF16 = "train/bf16"
"""What a run logs of its precision: 1.0 in bf16, 0.0 in fp32 (aegis.learner.trainer)."""


def precision_taken(metrics) -> str | None:
    """'bf16' or 'fp32', the precision a run trained in by its latest metrics; None where it
    logged none (`precision = "auto"` resolves per machine, so its param alone does not say)."""
    return None if BF16 not in metrics else ("bf16" if metrics[BF16] else "fp32")


def metric_key(kind: str, budget: float) -> str:
    """`eval/fr/2.0`: an evaluation metric at initial budget `budget`, written with repr of the
    float (as aegis.evaluation's reports name them)."""
    return f"{EVAL_PREFIX}{kind}/{float(budget)!r}"
