"""infra/: the compose stack and the Dockerfiles, checked for structure; and the image that
`infra/ci/docker.sh` builds from the root Dockerfile, run where one was built (AEGIS_TEST_DOCKER;
`.ci/run` builds it after the suite and runs that test then)."""

from __future__ import annotations

import argparse
import os
import re
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import yaml

from services import service

ROOT = Path(__file__).resolve().parents[1]
INFRA = ROOT / "infra"


def _compose() -> dict:
    return yaml.safe_load((INFRA / "compose.yaml").read_text())


def _flag(command: list[str], name: str) -> str:
    return command[command.index(name) + 1]


def test_compose_has_postgres_mlflow_and_the_dashboard_on_loopback_ports():
    services = _compose()["services"]
    assert set(services) == {"postgres", "mlflow", "optuna-dashboard", "aegis"}
    assert services["postgres"]["image"].startswith("postgres:")
    assert services["postgres"]["ports"] == ["127.0.0.1:5432:5432"]
    assert services["mlflow"]["ports"] == ["127.0.0.1:5000:5000"]
    assert services["optuna-dashboard"]["ports"] == ["127.0.0.1:8080:8080"]
    assert services["aegis"]["profiles"] == ["jobs"]  # not started by a plain `up`


def test_both_servers_use_the_databases_postgres_creates():
    compose = _compose()
    pg = compose["services"]["postgres"]
    env = pg["environment"]
    user, db = env["POSTGRES_USER"], env["POSTGRES_DB"]
    assert env["POSTGRES_PASSWORD"] == "${POSTGRES_PASSWORD:-aegis}"
    init = pg["volumes"][1].split(":")
    assert init[1] == "/docker-entrypoint-initdb.d/init.sql"
    created = re.findall(r"CREATE DATABASE (\w+)", (INFRA / init[0]).read_text())
    uri = re.compile(r"postgresql(\+psycopg2)?://(\w+):\$\{POSTGRES_PASSWORD:-aegis\}@postgres:5432/(\w+)$")

    mlflow = compose["services"]["mlflow"]["command"]
    assert mlflow[:2] == ["mlflow", "server"]
    m = uri.match(_flag(mlflow, "--backend-store-uri"))
    assert m and m.group(2) == user and m.group(3) == db
    assert "--serve-artifacts" in mlflow
    assert _flag(mlflow, "--artifacts-destination") == "/mlartifacts"
    assert "mlartifacts:/mlartifacts" in compose["services"]["mlflow"]["volumes"]
    assert (_flag(mlflow, "--host"), _flag(mlflow, "--port")) == ("0.0.0.0", "5000")
    assert "mlflow:*" in _flag(mlflow, "--allowed-hosts").split(",")  # the aegis container's Host

    dashboard = compose["services"]["optuna-dashboard"]["command"]
    assert dashboard[0] == "optuna-dashboard"
    m = uri.match(dashboard[1])
    assert m and m.group(2) == user and m.group(3) in created
    for name in ("mlflow", "optuna-dashboard"):
        assert compose["services"][name]["depends_on"]["postgres"]["condition"] == "service_healthy"
    assert set(compose["volumes"]) >= {"pgdata", "mlartifacts"}
    assert compose["services"]["aegis"]["environment"]["MLFLOW_TRACKING_URI"] == "http://mlflow:5000"


def test_the_images_compose_builds_exist_and_install_what_the_commands_run():
    compose = _compose()
    for name, service in compose["services"].items():
        if "build" in service:
            dockerfile = INFRA / service["build"]["context"] / service["build"]["dockerfile"]
            assert dockerfile.is_file(), (name, dockerfile)
    services = (INFRA / "services.Dockerfile").read_text()
    assert services.startswith("#") and _base(services) == "python:3.11-slim"
    # psycopg 3: SQLAlchemy 2.1's driver for the postgresql:// URLs of the commands above
    for package in ("mlflow==", "optuna==", "optuna-dashboard==", "psycopg[binary]", "psycopg2-binary"):
        assert package in services


def test_root_dockerfile_is_cpu_torch_then_the_project_with_postgres():
    text = (ROOT / "Dockerfile").read_text()
    lines = [ln.strip() for ln in text.splitlines() if ln.strip() and not ln.startswith("#")]
    assert _base(text) == "python:3.11-slim"
    torch = next(i for i, ln in enumerate(lines) if "torch==" in ln)
    project = next(i for i, ln in enumerate(lines) if '".[postgres]"' in ln)
    assert torch < project  # CPU torch first, so nothing resolves a CUDA build
    # the +cpu label: no index, CUDA's or PyPI's, can hand it another build
    assert "torch==2.13.0+cpu --index-url https://download.pytorch.org/whl/cpu" in lines[torch]
    assert 'ENTRYPOINT ["aegis"]' in lines
    assert any("apt-get install" in ln and "g++" in ln for ln in lines)  # torch.compile's CPU kernels
    extras = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["optional-dependencies"]
    # postgresql:// is psycopg 3 under SQLAlchemy 2.1, postgresql+psycopg2:// is psycopg2
    assert {d.split(">")[0] for d in extras["postgres"]} == {"psycopg[binary]", "psycopg2-binary"}


def _base(dockerfile: str) -> str:
    """The image a Dockerfile builds FROM: its BASE argument's default."""
    lines = [ln.strip() for ln in dockerfile.splitlines() if ln.strip() and not ln.startswith("#")]
    assert lines[:2] == [lines[0], "FROM ${BASE}"] and lines[0].startswith("ARG BASE="), lines[:2]
    return lines[0].removeprefix("ARG BASE=")


def test_ci_builds_both_dockerfiles_through_arguments_they_declare():
    script = (INFRA / "ci" / "docker.sh").read_text()
    given = set(re.findall(r'--build-arg "?(\w+)=', script))
    assert given == {"BASE", "PIP_NO_INDEX", "PIP_FIND_LINKS"}
    for dockerfile in (ROOT / "Dockerfile", INFRA / "services.Dockerfile"):
        declared = set(re.findall(r"^ARG (\w+)", dockerfile.read_text(), re.M))
        assert given <= declared, dockerfile  # an undeclared --build-arg is silently unused
        # a venv: the CI base's python3 is Debian's, which refuses pip installs outside one
        assert "python3 -m venv /opt/venv" in dockerfile.read_text()
    assert "TORCH=torch==2.13.0+cpu" in script
    ci = (ROOT / ".ci" / "run").read_text()
    before, after = ci.split("infra/ci/docker.sh ci\n")
    assert "make test" in before  # the suite's time stays its own
    assert "-k built_image" in after  # the image's test runs once there is an image
    # opt-in: ~20 minutes on 2 cores, beyond the 25-minute bar for the whole of .ci/run
    assert 'DOCKER=${AEGIS_CI_DOCKER:-0}' in before and 'if [ "$DOCKER" != 1 ]; then exit 0; fi' in before


def test_the_built_image_runs_aegis_help_with_every_subcommand():
    image = service("docker")
    from aegis.cli import build_parser

    docker = shutil.which("docker")
    assert docker, "AEGIS_TEST_DOCKER is set but there is no docker client"
    env = {**os.environ, "COLUMNS": "80"}
    out = subprocess.run([docker, "run", "--rm", "--network", "none", "-e", "COLUMNS=80", image,
                          "--help"], capture_output=True, text=True, timeout=120, env=env)
    assert out.returncode == 0, out.stderr
    (sub,) = [a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction)]
    commands = sub.choices  # this checkout's commands
    listed = re.findall(r"^    (\w+) ", out.stdout, re.M)
    assert listed == list(commands)
    # the same help the checkout prints: the image holds this code, not an older build
    local = subprocess.run([sys.executable, "-m", "aegis", "--help"], capture_output=True, text=True,
                           env=env, cwd=ROOT, timeout=120)
    assert out.stdout == local.stdout


def test_slurm_example_sweep_has_the_documented_slurm_table():
    data = tomllib.loads((INFRA / "slurm" / "table4-alpha.toml").read_text())
    assert set(data["slurm"]) == {"partition", "time", "gpus", "cpus"}
    assert data["slurm"]["cpus"] >= data["run"]["threads"]
    script = (INFRA / "slurm" / "launch-sweep.sbatch").read_text()
    assert script.startswith("#!/bin/bash")
    assert "aegis sweep \"$SWEEP_FILE\" \"$@\" --backend slurm" in script
    assert "#SBATCH --partition" not in script  # a partition name fits one cluster only


def test_ci_runs_the_readmes_test_command_and_make_installs_what_tests_need():
    root = Path(__file__).resolve().parent.parent
    readme = (root / "README.md").read_text()
    assert "make test" in readme and "make demo" in readme
    assert "make test" in (root / ".ci" / "run").read_text()
    makefile = (root / "Makefile").read_text()
    test_rule = makefile.split("\ntest:", 1)[1].split("\n\n", 1)[0]
    assert "setup" in test_rule and "system-deps" in test_rule and "pytest" in test_rule
    assert "torch==2.13.0" in makefile  # the CPU build, installed before anything can pull CUDA
    assert "apt-get update" in makefile
    demo_rule = makefile.split("\ndemo:", 1)[1].split("\n\n", 1)[0]
    assert "aegis sweep sweeps/demo-alpha.toml" in demo_rule and "aegis table" in demo_rule


def test_make_test_spreads_the_suite_over_workers_and_the_slurm_files_share_one():
    root = Path(__file__).resolve().parent.parent
    makefile = (root / "Makefile").read_text()
    test_rule = makefile.split("\ntest:", 1)[1].split("\n\n", 1)[0]
    assert "-n $(TEST_WORKERS) --dist loadgroup" in test_rule
    # Every file that drives the real cluster runs on one worker: one of them kills slurmd.
    from tests.conftest import SHARED_GROUPS

    asks = re.compile(r'^\s+service\("slurm"\)', re.M)  # a fixture's statement, not the gate's test
    drives_slurm = {p.name for p in (root / "tests").glob("test_*.py") if asks.search(p.read_text())}
    assert drives_slurm >= {"test_slurm_cluster.py", "test_backend_contract.py"}
    assert {SHARED_GROUPS.get(name) for name in drives_slurm} == {"slurm"}
