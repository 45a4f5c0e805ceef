"""The SwimmerVel `-cpu` variants of the Table 4 and Table 5 sweeps (issue 9)."""

from __future__ import annotations

from pathlib import Path

import pytest

from aegis.config import make_config
from aegis.sweep.sweepfile import load_sweep

SWEEPS = Path(__file__).resolve().parent.parent / "sweeps"
SWIMMER = "OfflineSwimmerVelocityGymnasium-v1"


@pytest.mark.parametrize("name,field,values,fixed", [
    ("table4-alpha-swimmer-cpu", "alpha", {0.5, 0.7, 0.9, 0.95}, ("penalty", 8.0)),
    ("table5-penalty-swimmer-cpu", "penalty", {0.0, 4.0, 8.0, 12.0}, ("alpha", 0.9)),
])
def test_swimmer_cpu_variants(name, field, values, fixed):
    sweep = load_sweep(SWEEPS / f"{name}.toml")
    assert sweep.name == name and len(sweep.jobs) == 4 * 3
    assert {j.config.task for j in sweep.jobs} == {SWIMMER}
    assert {getattr(j.config, field) for j in sweep.jobs} == values
    assert {getattr(j.config, fixed[0]) for j in sweep.jobs} == {fixed[1]}
    assert {j.config.seed for j in sweep.jobs} == {0, 1, 2}
    cpu = make_config("cpu")
    assert all(j.config.steps == cpu.steps and j.config.dataset == "" for j in sweep.jobs)
