"""The layers import only downward: cli -> sweep (aegis.sweep) / study -> jobs / tracking ->
run -> learner. Read from the source (every import, at any depth in a module), so a lazy import
inside a function counts too."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

AEGIS = Path(__file__).resolve().parent.parent / "aegis"


def imports_of(package: str) -> dict[str, set[str]]:
    """module path -> every module it imports (absolute names)."""
    found = {}
    for path in sorted((AEGIS / package).glob("*.py")):
        names = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                names |= {a.name for a in node.names}
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                names.add(node.module)
        found[str(path.relative_to(AEGIS.parent))] = names
    return found


def offending(package: str, forbidden: tuple[str, ...]) -> list[str]:
    return [f"{module} imports {name}" for module, names in imports_of(package).items()
            for name in sorted(names) if name.split(".")[0] in forbidden
            or any(name == f or name.startswith(f + ".") for f in forbidden)]


def test_no_module_of_the_study_package_imports_the_sweep_package():
    assert imports_of("study")  # the package is there to check
    assert offending("study", ("aegis.sweep", "aegis.sweep")) == []
    assert offending("sweep", ("aegis.study",)) == []  # nor the other way round


@pytest.mark.parametrize("package", ["jobs"])
def test_the_job_layer_imports_no_application_and_no_store(package):
    assert offending(package, ("aegis.sweep", "aegis.sweep", "aegis.study", "aegis.cli",
                               "aegis.tracking", "mlflow", "optuna")) == []


def test_tracking_knows_no_application():
    assert offending("tracking", ("aegis.sweep", "aegis.sweep", "aegis.study", "aegis.cli",
                                  "optuna")) == []


def test_the_worker_modules_import_neither_store():
    worker_side = ("sweep/worker.py", "study/trial_worker.py", "study/objective.py")
    for package in ("sweep", "study"):
        for module, names in imports_of(package).items():
            if module.removeprefix("aegis/") in worker_side:
                assert not {n for n in names if n.split(".")[0] in ("mlflow", "optuna")}, module
                assert not {n for n in names if n.startswith(("aegis.tracking.tracker",
                                                              "aegis.tracking.store",
                                                              "aegis.tracking.relay",
                                                              "aegis.tracking.runs"))}, module
