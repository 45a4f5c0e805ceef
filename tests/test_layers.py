"""The layers import only downward: cli -> sweep / study (and the readers: tables, report,
curves, comparison) -> jobs / tracking -> run -> learner / oracle / data / envs / evaluation / behavior ->
the shared helpers. Read from the source (every import, at any depth in a module), so a lazy
import inside a function counts too."""

from __future__ import annotations

import ast
import sys
from pathlib import Path

import pytest

AEGIS = Path(__file__).resolve().parent.parent / "aegis"


LAYERS = {
    "cli": 5, "__main__": 5,
    "sweep": 4, "study": 4, "tables": 4, "report": 4, "curves": 4, "comparison": 4,
    "jobs": 3, "tracking": 3,
    "run": 2,
    "learner": 1, "oracle": 1, "data": 1, "envs": 1, "evaluation": 1, "behavior": 1,
    "tomlcheck": 1,
    "config": 0, "overrides": 0, "errors": 0, "atomic": 0, "logs": 0, "intervals": 0,
    "episodes": 0, "reference": 0, "action_scaling": 0, "__init__": 0,
}
"""Each top-level package or module of aegis/ and its layer: it may import its own layer and
those below (the learner never the oracle beside it, and sweep and study not each other)."""


def units() -> list[str]:
    """Every top-level package and module of aegis/."""
    return sorted(p.stem for p in AEGIS.iterdir()
                  if (p.suffix == ".py" or (p / "__init__.py").is_file()) and p.name != "__pycache__")


def imports_of(package: str) -> dict[str, set[str]]:
    """module path -> every module it imports (absolute names); `package` a package or a
    top-level module, all its files at any depth."""
    found = {}
    paths = [AEGIS / f"{package}.py"] if (AEGIS / f"{package}.py").is_file() else \
        sorted((AEGIS / package).rglob("*.py"))
    for path in paths:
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


def unit_of(name: str) -> str | None:
    """The top-level unit an absolute module name lies in ('aegis.learner.agent' -> 'learner')."""
    parts = name.split(".")
    return parts[1] if parts[0] == "aegis" and len(parts) > 1 else "__init__" if name == "aegis" else None


def test_every_top_level_unit_has_a_layer():
    assert set(units()) - set(LAYERS) == set(), "give each new package or module its layer"
    assert {"learner", "oracle", "sweep", "tables"} <= set(units())
    assert not {"launch", "trainer", "agent", "tabular", "toy"} & set(units())  # moved


def upward(unit: str) -> list[str]:
    return [f"{module} imports {name} (layer {LAYERS[unit_of(name)]} > {LAYERS[unit]})"
            for module, names in imports_of(unit).items() for name in sorted(names)
            if unit_of(name) in LAYERS and LAYERS[unit_of(name)] > LAYERS[unit]]


@pytest.mark.parametrize("unit", sorted(LAYERS))
def test_no_unit_imports_a_layer_above_its_own(unit):
    assert unit in units()
    assert imports_of(unit) or unit in ("__init__", "reference")
    assert upward(unit) == []


def test_the_learner_does_not_import_the_oracle_beside_it():
    assert imports_of("learner")
    assert offending("learner", ("aegis.oracle",)) == []


def test_the_readers_import_neither_application():
    for unit in ("tables", "report", "curves"):
        assert offending(unit, ("aegis.launch", "aegis.sweep", "aegis.study")) == [], unit


def test_the_layer_check_sees_an_upward_import(tmp_path, monkeypatch):
    fake = tmp_path / "aegis"
    (fake / "learner").mkdir(parents=True)
    (fake / "learner" / "x.py").write_text("def f():\n    from aegis.run import run_job\n")
    monkeypatch.setattr(sys.modules[__name__], "AEGIS", fake)
    assert upward("learner") == ["aegis/learner/x.py imports aegis.run (layer 2 > 1)"]


def test_no_module_of_the_study_package_imports_the_sweep_package():
    assert imports_of("study")  # the package is there to check
    assert offending("study", ("aegis.launch", "aegis.sweep")) == []
    assert offending("sweep", ("aegis.study",)) == []  # nor the other way round


@pytest.mark.parametrize("package", ["jobs"])
def test_the_job_layer_imports_no_application_and_no_store(package):
    assert offending(package, ("aegis.launch", "aegis.sweep", "aegis.study", "aegis.cli",
                               "aegis.tracking", "mlflow", "optuna")) == []


def test_tracking_knows_no_application():
    assert offending("tracking", ("aegis.launch", "aegis.sweep", "aegis.study", "aegis.cli",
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
