"""benchmarks/job_time.py projects the jobs its preset runs, not a copy of old step counts."""

from pathlib import Path

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"


def test_the_projected_jobs_follow_the_presets_warmup_and_s(monkeypatch):
    monkeypatch.syspath_prepend(str(BENCHMARKS))
    import job_time

    # cpu-30k: 20k critic-only steps, then S = 10k full ones; evaluated every 1,250
    assert job_time.jobs("cpu-30k", eval_every=1_250) == {
        "S job (30k: 20k critic, 10k full, 8 evaluations)": (20_000, 10_000, 8),
        "3S job (50k: 20k critic, 30k full, 24 evaluations)": (20_000, 30_000, 24)}


def test_the_evaluations_follow_the_acceptance_sweeps_file(monkeypatch, tmp_path):
    monkeypatch.syspath_prepend(str(BENCHMARKS))
    import job_time

    sweep = tmp_path / "acceptance.toml"
    sweep.write_text('name = "x"\n[base]\neval_every = 2500\n')
    monkeypatch.setattr(job_time, "ACCEPTANCE_SWEEP", sweep)
    assert job_time.jobs("cpu-30k") == {
        "S job (30k: 20k critic, 10k full, 4 evaluations)": (20_000, 10_000, 4),
        "3S job (50k: 20k critic, 30k full, 12 evaluations)": (20_000, 30_000, 12)}
