"""The real services a test can run against, found through the variables that
`infra/ci/services.sh env` prints:

- AEGIS_TEST_POSTGRES: a postgresql:// URL of a server on which the test may create databases;
- AEGIS_TEST_MLFLOW: the http:// URL of an MLflow tracking server (PostgreSQL behind it);
- AEGIS_TEST_SLURM: "1" where a Slurm cluster with accounting answers (SLURM_CONF set);
- AEGIS_TEST_DOCKER: the tag of an image built from the repository's Dockerfile, on the daemon
  DOCKER_HOST names (`infra/ci/docker.sh env`).

Without one, its tests skip with the reason; with AEGIS_REQUIRE_SERVICES=1 (`.ci/run` sets it)
they fail instead, so CI cannot pass with a service missing. The image is the exception: `.ci/run`
builds it after the suite, so that the suite's time stays its own, and runs its tests then, with
AEGIS_TEST_DOCKER set; in the suite itself they skip.
"""

from __future__ import annotations

import os
import subprocess
import time

import pytest

SERVICES = {
    "postgres": ("AEGIS_TEST_POSTGRES", "no PostgreSQL server (infra/ci/services.sh start)"),
    "mlflow": ("AEGIS_TEST_MLFLOW", "no MLflow tracking server (infra/ci/services.sh start)"),
    "slurm": ("AEGIS_TEST_SLURM", "no Slurm cluster with accounting (infra/ci/services.sh start)"),
    "docker": ("AEGIS_TEST_DOCKER", "no aegis image (infra/ci/docker.sh ci, then its env)"),
}
# Built by .ci/run after the suite, which then runs these tests itself: never required in the suite.
AFTER_THE_SUITE = {"docker"}


def required() -> bool:
    return os.environ.get("AEGIS_REQUIRE_SERVICES", "") not in ("", "0")


def service(name: str) -> str:
    """The service's address (its variable's value), or skip, or fail under AEGIS_REQUIRE_SERVICES."""
    variable, reason = SERVICES[name]
    value = os.environ.get(variable, "")
    if value:
        return value
    if required() and name not in AFTER_THE_SUITE:
        pytest.fail(f"{reason}: {variable} is unset and AEGIS_REQUIRE_SERVICES is on")
    pytest.skip(reason)


# sacct's states for a job that has not ended yet; slurmctld sends a job's end to slurmdbd after
# the job's own process has exited, so a test that reads sacct right after submitit has seen the
# result can still read one of these.
NOT_ENDED = ("PENDING", "RUNNING", "COMPLETING", "REQUEUED", "RESIZING", "SUSPENDED")


def sacct_jobs(*selection: str, seconds: float = 60) -> list[tuple[str, str]]:
    """(JobName, State) of the jobs `sacct -X` selects (e.g. "-S", since or "-j", ids), read again
    until none is still in NOT_ENDED or `seconds` pass, whichever comes first."""
    deadline = time.monotonic() + seconds
    while True:
        out = subprocess.run(["sacct", "-n", "-X", "-P", "-o", "JobName,State", *selection],
                             capture_output=True, text=True, check=True).stdout
        jobs = [tuple(line.split("|", 1)) for line in out.splitlines()]
        if not any(state.startswith(NOT_ENDED) for _, state in jobs) or time.monotonic() > deadline:
            return jobs
        time.sleep(1)
