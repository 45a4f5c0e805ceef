"""Sweep files: the product and zips expand to the right jobs, the shipped files say what the
paper's tables need, and every bad file gets a one-line error naming the file and the key."""

from __future__ import annotations

import re
import textwrap
from pathlib import Path

import pytest

from aegis.config import make_config
from aegis.envs.tasks import TASKS
from aegis.errors import ConfigError
from aegis.jobs.slurm import SlurmOptions
from aegis.sweep.sweepfile import RunOptions, SweepFileError, job_key, load_sweep, select

SWEEPS = Path(__file__).resolve().parent.parent / "sweeps"
VELOCITY = [name for name, t in TASKS.items() if t.velocity in ("x", "planar")]
CHEETAH = "OfflineHalfCheetahVelocityGymnasium-v1"

GOOD = """
name = "t"
[base]
preset = "smoke"
task = "HalfCheetahVel"
[axes]
alpha = [0.5, 0.9]
seed = [0, 1, 2]
[[zip]]
method = ["aegis", "idql-saute"]
penalty = [8, 100]
[run]
workers = 3
threads = 2
gpus = [0, 1]
retries = 1
timeout = 90
[slurm]
partition = "gpu"
time = 30
gpus = 1
cpus = 4
"""


def write(tmp_path: Path, text: str, name: str = "s.toml") -> Path:
    path = tmp_path / name
    path.write_text(textwrap.dedent(text))
    return path


def test_product_with_a_zip_group(tmp_path):
    sweep = load_sweep(write(tmp_path, GOOD))
    assert len(sweep.jobs) == 2 * 3 * 2
    combos = {(j.config.alpha, j.config.seed, j.config.method, j.config.penalty) for j in sweep.jobs}
    assert len(combos) == 12
    # The zip pairs method with its penalty; it never crosses them.
    assert {(m, n) for _, _, m, n in combos} == {("aegis", 8.0), ("idql-saute", 100.0)}
    # File order, the last dimension fastest.
    assert [j.key for j in sweep.jobs[:3]] == ["HalfCheetahVel-a0.5-n8-s0",
                                               "HalfCheetahVel-a0.5-n100-s0-idql-saute",
                                               "HalfCheetahVel-a0.5-n8-s1"]
    assert sweep.run == RunOptions(workers=3, threads=2, gpus=(0, 1), retries=1, timeout=90.0)
    assert sweep.slurm == SlurmOptions(partition="gpu", time=30, gpus=1, cpus=4)
    assert sweep.experiment == "t"


def test_command_line_limits_override_the_files_and_bad_ones_name_their_flag(tmp_path):
    from aegis.study.studyfile import RunOptions as StudyRun
    from aegis.sweep.launcher import LaunchOptions

    sweep = load_sweep(write(tmp_path, GOOD))  # [run]: 3 workers, 2 threads, gpus 0 and 1, ...
    # Only what is given replaces the file's; the sweep's own fields (gpus) stay.
    assert sweep.run.overridden(workers=1, threads=None, timeout=0) == RunOptions(
        workers=1, threads=2, gpus=(0, 1), retries=1, timeout=0.0)
    opts = LaunchOptions.from_sweep(sweep, workers=None, threads=4, retries=None, timeout=None,
                                    experiment="e", out=None)
    assert (opts.workers, opts.threads, opts.retries, opts.timeout, opts.experiment) == (3, 4, 1, 90.0, "e")
    # A study's trials are checked like workers: at least 1.
    assert StudyRun(trials=8).overridden(trials=2, retries=3) == StudyRun(trials=2, retries=3)
    for given, message in [({"workers": 0}, "--workers must be >= 1, got 0"),
                           ({"trials": 0}, "--trials must be >= 1, got 0"),
                           ({"threads": -1}, "--threads must be >= 0, got -1"),
                           ({"timeout": -0.5}, "--timeout must be >= 0, got -0.5")]:
        with pytest.raises(ConfigError, match=f"^{re.escape(message)}$"):
            StudyRun().overridden(**given)


def test_jobs_are_the_preset_plus_base_plus_axes(tmp_path):
    sweep = load_sweep(write(tmp_path, GOOD))
    job = sweep.jobs[1]
    expected = make_config("smoke", task=CHEETAH, alpha=0.5, seed=0, method="idql-saute",
                           penalty=100)
    assert job.config == expected
    assert job.digest == expected.digest()
    # The short task name is stored as DSRL's, so the digest does not depend on the spelling.
    assert job.config.task == CHEETAH


def test_other_varied_fields_appear_in_the_job_name(tmp_path):
    sweep = load_sweep(write(tmp_path, """
        name = "lr"
        [base]
        preset = "toy"
        task = "toy-two-state"
        [axes]
        learning_rate = [0.001, 0.0003]
        eval_budgets = [[1.0, 2.0], [3.0]]
    """))
    assert [j.key for j in sweep.jobs] == [
        "toy-two-state-a0.9-n8-s0-learning_rate=0.001-eval_budgets=1_2",
        "toy-two-state-a0.9-n8-s0-learning_rate=0.001-eval_budgets=3",
        "toy-two-state-a0.9-n8-s0-learning_rate=0.0003-eval_budgets=1_2",
        "toy-two-state-a0.9-n8-s0-learning_rate=0.0003-eval_budgets=3"]
    assert sweep.jobs[0].config.eval_budgets == (1.0, 2.0)


def test_a_zip_whose_named_fields_tell_its_rows_apart_names_no_more(tmp_path):
    sweep = load_sweep(write(tmp_path, """
        name = "z"
        [base]
        preset = "toy"
        task = "toy-two-state"
        [[zip]]
        alpha = [0.5, 0.9]
        eval_budgets = [[], [1.0, 2.0]]
        [[zip]]
        seed = [0, 0]
        steps = [10, 20]
    """))
    # alpha alone tells the first group's rows apart; seed repeats, so the second names steps
    assert [j.key for j in sweep.jobs] == [
        "toy-two-state-a0.5-n8-s0-steps=10", "toy-two-state-a0.5-n8-s0-steps=20",
        "toy-two-state-a0.9-n8-s0-steps=10", "toy-two-state-a0.9-n8-s0-steps=20"]
    assert [j.config.eval_budgets for j in sweep.jobs][2] == (1.0, 2.0)


def test_job_key_follows_the_conventions():
    cfg = make_config("paper", task=CHEETAH, alpha=0.9, penalty=8, seed=0)
    assert job_key(cfg) == "HalfCheetahVel-a0.9-n8-s0"
    assert job_key(cfg.replace(method="idql-saute", penalty=100.0, seed=2)) == \
        "HalfCheetahVel-a0.9-n100-s2-idql-saute"
    assert job_key(cfg.replace(penalty=0.5)) == "HalfCheetahVel-a0.9-n0.5-s0"


def test_only_filters_on_config_fields(tmp_path):
    sweep = load_sweep(write(tmp_path, GOOD))
    assert {j.config.seed for j in select(sweep.jobs, ["seed=1"])} == {1}
    both = select(sweep.jobs, ["seed=1", "seed=2", "method=idql-saute"])
    assert len(both) == 2 * 2 and {j.config.method for j in both} == {"idql-saute"}
    assert len(select(sweep.jobs, ["alpha=0.50"])) == 6  # compared as numbers, not strings
    assert len(select(sweep.jobs, ["task=HalfCheetahVel"])) == 12  # short task names too
    with pytest.raises(ConfigError, match="unknown config field 'sed'"):
        select(sweep.jobs, ["sed=1"])
    with pytest.raises(ConfigError, match="--only expects key=value, got 'seed'"):
        select(sweep.jobs, ["seed"])
    with pytest.raises(ConfigError, match="'seed' must be an integer"):
        select(sweep.jobs, ["seed=one"])
    with pytest.raises(ConfigError, match="--only seed=7 matches none of the 12 jobs"):
        select(sweep.jobs, ["seed=7"])
    assert len(select(sweep.jobs, [])) == 12


# ---- the shipped sweep files ------------------------------------------------------------------

def test_table4_alpha():
    sweep = load_sweep(SWEEPS / "table4-alpha.toml")
    assert len(sweep.jobs) == 4 * 3 * 5
    assert {j.config.task for j in sweep.jobs} == set(VELOCITY)
    assert {j.config.alpha for j in sweep.jobs} == {0.5, 0.7, 0.9, 0.95}
    assert {j.config.seed for j in sweep.jobs} == {0, 1, 2}
    assert {j.config.penalty for j in sweep.jobs} == {8.0}
    assert all(j.config == make_config("paper", task=j.config.task, alpha=j.config.alpha,
                                       seed=j.config.seed, penalty=8) for j in sweep.jobs)


def test_table5_penalty():
    sweep = load_sweep(SWEEPS / "table5-penalty.toml")
    assert len(sweep.jobs) == 4 * 3 * 5
    assert {j.config.task for j in sweep.jobs} == set(VELOCITY)
    assert {j.config.penalty for j in sweep.jobs} == {0.0, 4.0, 8.0, 12.0}
    assert {j.config.alpha for j in sweep.jobs} == {0.9}
    assert {j.config.seed for j in sweep.jobs} == {0, 1, 2}
    assert all(j.config.steps == 1_000_000 for j in sweep.jobs)  # the paper preset


@pytest.mark.parametrize("name,field,values", [
    ("table4-alpha-cpu", "alpha", {0.5, 0.7, 0.9, 0.95}),
    ("table5-penalty-cpu", "penalty", {0.0, 4.0, 8.0, 12.0}),
])
def test_cpu_variants(name, field, values):
    sweep = load_sweep(SWEEPS / f"{name}.toml")
    assert len(sweep.jobs) == 4 * 3
    assert {j.config.task for j in sweep.jobs} == {CHEETAH}
    assert {getattr(j.config, field) for j in sweep.jobs} == values
    cpu = make_config("cpu")
    assert all(j.config.steps == cpu.steps and j.config.precision == cpu.precision
               for j in sweep.jobs)


def test_table1_baseline_pairs_idql_saute_with_penalty_100():
    sweep = load_sweep(SWEEPS / "table1-baseline.toml")
    assert len(sweep.jobs) == 2 * 3 * 5
    pairs = {(j.config.method, j.config.penalty) for j in sweep.jobs}
    assert pairs == {("aegis", 8.0), ("idql-saute", 100.0)}
    assert sum(j.key.endswith("-idql-saute") for j in sweep.jobs) == 15


def test_smoke_and_demo():
    smoke = load_sweep(SWEEPS / "smoke.toml")
    assert len(smoke.jobs) == 4 and smoke.preset == "smoke" and smoke.run.workers == 2
    demo = load_sweep(SWEEPS / "demo-alpha.toml")
    assert {j.config.task for j in demo.jobs} == {CHEETAH}
    assert len(demo.jobs) == 2 and demo.run.workers == 2 and demo.run.threads == 1
    assert all(j.config.dataset == "" for j in demo.jobs)  # the built-in dataset
    # the demo's runs are the seed-0 HalfCheetahVel ones of issue 8's acceptance sweep, evaluated
    # half as often, so its README figures are theirs; at S = 10k (`cpu-90k`) they were section
    # 18's (docs/runs/issue8-critics-long/)
    long = load_sweep(SWEEPS / "issue8-critics-long-cpu.toml").jobs
    assert {j.config.replace(eval_every=2500).digest() for j in long
            if j.config.seed == 0 and j.config.task == CHEETAH} == {j.config.digest()
                                                                     for j in demo.jobs}
    assert {j.config.eval_every for j in long} == {1250}
    # the plateau check trains on from the acceptance sweep's seed-1 jobs: `steps` is all
    plateau = load_sweep(SWEEPS / "issue8-critics-long-3s-cpu.toml").jobs
    assert {j.config.steps for j in plateau} == {200_000}  # 3S of S = 40k
    assert {j.config.replace(steps=120_000).digest() for j in plateau} == {
        j.config.digest() for j in long if j.config.seed == 1}


# ---- bad files ------------------------------------------------------------------------------

BASE = '[base]\npreset = "toy"\ntask = "toy-two-state"\n'


@pytest.mark.parametrize("text,message", [
    ('name = "t"\ncolour = 3\n' + BASE,
     "unknown key 'colour'; valid keys: name, description"),
    ('name = "t"\n' + BASE + '[run]\nworker = 2\n',
     "unknown key 'run.worker'; valid keys: workers, threads"),
    ('name = "t"\n' + BASE + '[slurm]\nqueue = "x"\n', "unknown key 'slurm.queue'"),
    ('name = "t"\n[base]\npreset = "toy"\nalpah = 0.5\n',
     "[base]: unknown config field 'alpah'"),
    ('name = "t"\n' + BASE + '[axes]\nsede = [1]\n', "axes.sede[0]: unknown config field 'sede'"),
    (BASE, "missing key 'name'"),
    ('name = "a b"\n' + BASE, "'name' must be a string of letters, digits"),
    ('name = 3\n' + BASE, "'name' must be a string of letters"),
    ('name = "t"\n', "missing table [base]"),
    ('name = "t"\nbase = 3\n', "'base' must be a table ([base]), got 3"),
    ('name = "t"\n[base]\npreset = "fast"\n', "'base.preset' must be one of paper, cpu, cpu-100k, cpu-90k, cpu-30k, cpu-5k, smoke, toy"),
    ('name = "t"\n' + BASE + '[axes]\nalpha = 0.5\n', "'axes.alpha' must be a list of values, got 0.5"),
    ('name = "t"\n' + BASE + '[axes]\nalpha = []\n', "'axes.alpha' is an empty list"),
    ('name = "t"\n' + BASE + '[axes]\nseed = [1, 2, 1]\n', "'axes.seed' lists 1 twice"),
    ('name = "t"\n' + BASE + '[axes]\nalpha = [0.5, 1.5]\n',
     "axes.alpha[1]: config field 'alpha' must lie in (0, 1), got 1.5"),
    ('name = "t"\n' + BASE + '[axes]\nsteps = ["many"]\n',
     "axes.steps[0]: config field 'steps' must be an integer, got 'many'"),
    ('name = "t"\n[base]\npreset = "toy"\ntask = "toy-two-state"\nalpha = 2.0\n',
     "[base]: config field 'alpha' must lie in (0, 1), got 2.0"),
    ('name = "t"\n' + BASE + '[[zip]]\nmethod = ["aegis", "idql-saute"]\npenalty = [8]\n',
     "zip group 1 has lists of unequal length: method (2), penalty (1)"),
    ('name = "t"\n' + BASE + '[[zip]]\nmethod = ["aegis"]\npenalty = [-8]\n',
     "zip[1].penalty[0]: config field 'penalty' must be >= 0, got -8"),
    ('name = "t"\nzip = 3\n' + BASE, "'zip' must be an array of tables ([[zip]])"),
    ('name = "t"\n' + BASE + '[axes]\nseed = [1]\n[[zip]]\nseed = [2]\n',
     "'seed' is varied twice (axes.seed and zip[1].seed)"),
    ('name = "t"\n[base]\npreset = "toy"\ntask = "toy-two-state"\nseed = 1\n[axes]\nseed = [2]\n',
     "'seed' is set in [base] and varied in axes.seed; keep one"),
    ('name = "t"\n' + BASE + '[run]\nworkers = 0\n', "'run.workers' must be >= 1, got 0"),
    ('name = "t"\n' + BASE + '[run]\nworkers = "2"\n', "'run.workers' must be an integer, got '2'"),
    ('name = "t"\n' + BASE + '[run]\ntimeout = -1\n', "'run.timeout' must be >= 0, got -1"),
    ('name = "t"\n' + BASE + '[run]\ngpus = [0, "a"]\n', "'run.gpus' must list device indices"),
    ('name = "t"\n' + BASE + '[run]\ngpus = [1, 1]\n', "'run.gpus' lists a device twice"),
    ('name = "t"\n' + BASE + '[slurm]\ntime = 0\n', "'slurm.time' must be >= 1, got 0"),
    ('name = "t"\n' + BASE + '[axes]\nseed = [0, 1]\n[[zip]]\nsteps = [1, 1.0]\n',
     "zip group 1 lists the row steps = 1.0 twice"),
    ('name = "t"\n' + BASE + '[[zip]]\nseed = [0, 0]\nsteps = [10, 10]\n',
     "zip group 1 lists the row seed = 0, steps = 10 twice"),
])
def test_bad_file_is_one_line_naming_file_and_key(tmp_path, text, message):
    path = write(tmp_path, text)
    with pytest.raises(SweepFileError) as err:
        load_sweep(path)
    text = str(err.value)
    assert text.startswith(f"{path}: ")
    assert message in text
    assert "\n" not in text
    assert isinstance(err.value, ConfigError)


def test_unparsable_toml_names_the_line(tmp_path):
    path = write(tmp_path, 'name = "t"\n[base]\npreset = "toy\n')
    with pytest.raises(SweepFileError, match=r"invalid TOML: .*line 3") as err:
        load_sweep(path)
    assert str(err.value).startswith(f"{path}: ") and "\n" not in str(err.value)


def test_missing_file(tmp_path):
    with pytest.raises(SweepFileError, match=f"sweep file '{tmp_path / 'nope.toml'}' does not exist"):
        load_sweep(tmp_path / "nope.toml")


def test_jobs_with_equal_names_are_an_error(tmp_path):
    # Two datasets whose file names (the job name shows the stem) are the same.
    path = write(tmp_path, BASE.replace('preset = "toy"', 'preset = "smoke"').replace(
        "toy-two-state", CHEETAH) + '[axes]\ndataset = ["a/d.hdf5", "b/d.hdf5"]\n')
    path.write_text('name = "t"\n' + path.read_text())
    with pytest.raises(SweepFileError, match="have the same name 'HalfCheetahVel-a0.9-n8-s0-dataset=d'"):
        load_sweep(path)


def test_cli_reports_a_bad_file_in_one_line(tmp_path, capsys):
    from aegis.cli import main

    path = write(tmp_path, 'name = "t"\n' + BASE + '[axes]\nalpha = []\n')
    assert main(["sweep", str(path), "--dry-run"]) == 2
    err = capsys.readouterr().err
    assert err == f"aegis sweep: error: {path}: 'axes.alpha' is an empty list\n"


@pytest.mark.parametrize("path", sorted(p for p in SWEEPS.glob("*.toml") if not p.name.startswith("study-")),
                         ids=lambda p: p.name)
def test_every_shipped_sweep_file_parses_and_is_named_for_its_file(path):
    sweep = load_sweep(path)
    assert sweep.name == path.stem and sweep.jobs


def test_uniform_weight_control_pairs_the_same_job_with_and_without_weights():
    sweep = load_sweep(SWEEPS / "control-uniform-cpu.toml")
    configs = [j.config for j in sweep.jobs]
    assert len(configs) == 6
    for seed in (0, 1, 2):
        a, b = sorted((c for c in configs if c.seed == seed), key=lambda c: c.uniform_weights)
        assert (a.uniform_weights, b.uniform_weights) == (False, True)
        assert a.to_dict() | {"uniform_weights": True} == b.to_dict()
        assert a.steps == 120_000 and a.seed == seed  # the cpu preset


# ---- overrides on the command line --------------------------------------------------------------

def test_an_override_sets_a_base_field_and_enters_every_jobs_digest(tmp_path):
    path = write(tmp_path, GOOD)
    plain, longer = load_sweep(path), load_sweep(path, ["steps=20000"])
    assert longer.overrides == ("steps=20000",)
    assert [j.key for j in longer.jobs] == [j.key for j in plain.jobs]
    assert {j.config.steps for j in longer.jobs} == {20000}
    assert {j.config.steps for j in plain.jobs} == {make_config("smoke").steps}
    assert not {j.digest for j in longer.jobs} & {j.digest for j in plain.jobs}
    # An override equal to the file's value is the same config, so the same digest.
    same = load_sweep(path, [f"steps={make_config('smoke').steps}"])
    assert [j.digest for j in same.jobs] == [j.digest for j in plain.jobs]


def test_a_comma_list_replaces_an_axis_or_makes_a_new_one(tmp_path):
    path = write(tmp_path, GOOD)
    sweep = load_sweep(path, ["seed=5,6", "alpha=0.7", "critic_layers=2,3"])
    assert dict(sweep.base)["alpha"] == 0.7
    dims = [tuple(k for k, _ in d) for d in sweep.dimensions]
    assert dims == [("seed",), ("critic_layers",), ("method", "penalty")]  # [axes], then [[zip]]
    assert len(sweep.jobs) == 2 * 2 * 2
    assert {(j.config.seed, j.config.critic_layers, j.config.alpha) for j in sweep.jobs} == {
        (s, c, 0.7) for s in (5, 6) for c in (2, 3)}
    assert "HalfCheetahVel-a0.7-n8-s5-critic_layers=2" in {j.key for j in sweep.jobs}


def test_an_override_of_a_zipped_field_keeps_its_group(tmp_path):
    path = write(tmp_path, GOOD)
    sweep = load_sweep(path, ["penalty=4,50"])
    assert {(j.config.method, j.config.penalty) for j in sweep.jobs} == {
        ("aegis", 4.0), ("idql-saute", 50.0)}
    with pytest.raises(SweepFileError, match="zip group 1 has lists of unequal length"):
        load_sweep(path, ["penalty=4,50,60"])


def test_list_fields_take_brackets_and_preset_can_be_replaced(tmp_path):
    path = write(tmp_path, GOOD)
    sweep = load_sweep(path, ["eval_budgets=[1,2,4]", "preset=toy", "task=toy-two-state",
                              "method=aegis"])
    assert {j.config.eval_budgets for j in sweep.jobs} == {(1.0, 2.0, 4.0)}
    assert sweep.preset == "toy"
    axis = load_sweep(path, ["eval_budgets=[1,2],[4]"])
    assert {j.config.eval_budgets for j in axis.jobs} == {(1.0, 2.0), (4.0,)}


@pytest.mark.parametrize("override, message", [
    ("stepz=3", "override 'stepz=3': unknown config field 'stepz'; valid fields: task, "),
    ("alpha=2", "override 'alpha=2': config field 'alpha' must lie in"),
    ("alpha=0.5,x", "override 'alpha=0.5,x': config field 'alpha' must be a number, got 'x'"),
    ("steps=-3", "override 'steps=-3': config field 'steps' must be >= 1"),
    ("seed", "override 'seed': expected KEY=VALUE"),
    ("seed=", "override 'seed=': an empty value"),
    ("seed=1,1", "override 'seed=1,1': lists a value twice"),
    ("preset=fast", "override 'preset=fast': the preset must be one of"),
])
def test_a_bad_override_is_one_line_naming_the_file_and_the_override(tmp_path, override, message):
    path = write(tmp_path, GOOD)
    with pytest.raises(SweepFileError) as info:
        load_sweep(path, [override])
    assert str(info.value).startswith(f"{path}: {message}") and "\n" not in str(info.value)


def test_cli_takes_overrides_after_the_file_and_reports_a_bad_one_in_one_line(tmp_path, capsys,
                                                                              monkeypatch):
    from aegis.cli import main

    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{tmp_path / 'none.db'}")
    path = write(tmp_path, GOOD)
    assert main(["sweep", str(path), "seed=0", "alpha=0.5,0.7,0.9", "--dry-run"]) == 0
    out = capsys.readouterr().out
    assert "overrides: seed=0 alpha=0.5,0.7,0.9" in out and "6 jobs" in out
    assert "HalfCheetahVel-a0.7-n100-s0-idql-saute" in out
    assert main(["sweep", str(path), "alhpa=0.5", "--dry-run"]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"aegis sweep: error: {path}: override 'alhpa=0.5': unknown config "
                          "field 'alhpa'") and err.count("\n") == 1
    assert not (tmp_path / "none.db").exists()


def test_sweep_help_documents_the_overrides(capsys):
    from aegis.cli import main

    with pytest.raises(SystemExit):
        main(["sweep", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "FILE [KEY=VALUE ...]" in text and "KEY=V1,V2,... makes KEY an axis" in text
    assert "aegis.command and aegis.overrides" in text
