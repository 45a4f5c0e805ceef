"""Study files: every error names its key, the shipped files parse, and the search space reaches
Optuna's suggest API with the file's ranges."""

from __future__ import annotations

import textwrap
from pathlib import Path

import optuna
import pytest

from aegis.study.storage import default_storage, has_heartbeat, journal_path, open_storage, redact
from aegis.study.studyfile import StudyFileError, load_study

ROOT = Path(__file__).resolve().parent.parent
CHEETAH = "OfflineHalfCheetahVelocityGymnasium-v1"

GOOD = f"""
name = "s"
[base]
preset = "smoke"
task = "{CHEETAH}"
[space.alpha]
type = "float"
low = 0.5
high = 0.9
"""


def write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "study.toml"
    path.write_text(textwrap.dedent(text))
    return path


def error_of(tmp_path: Path, text: str) -> str:
    with pytest.raises(StudyFileError) as info:
        load_study(write(tmp_path, text))
    message = str(info.value)
    assert "\n" not in message
    return message


@pytest.mark.parametrize("path", sorted((ROOT / "sweeps").glob("study-*.toml")), ids=lambda p: p.name)
def test_shipped_study_files_parse(path):
    study = load_study(path)
    assert study.name == path.stem
    assert study.space
    assert study.budget() == 2.0  # delta_0 = 20 / (L (1 - gamma)) for HalfCheetah at gamma 0.99


def test_shipped_paper_study_is_constrained_at_the_paper_preset():
    study = load_study(ROOT / "sweeps" / "study-aegis.toml")
    assert study.preset == "paper" and study.objective.kind == "constrained"
    assert study.objective.fr_threshold == 0.75
    cfg = study.config({"alpha": 0.7}, seed=3)
    assert cfg.alpha == 0.7 and cfg.seed == 3 and cfg.steps == 1_000_000
    assert cfg.eval_budgets == (2.0,)


def test_defaults_and_budget_added_to_the_evaluated_ones(tmp_path):
    study = load_study(write(tmp_path, GOOD + "[objective]\nbudget = 3.0\n"))
    assert study.objective.kind == "constrained" and study.objective.seeds == (0,)
    assert study.sampler.name == "tpe" and study.pruner.name == "median"
    assert study.run.trials == 8 and study.run.workers == 1
    assert (study.run.retries, study.run.timeout) == (0, 0.0)  # no retries, no time limit
    assert study.config({}, 0).eval_budgets == (3.0,)
    timed = load_study(write(tmp_path, GOOD + "[run]\nretries = 2\ntimeout = 600\n"))
    assert (timed.run.retries, timed.run.timeout) == (2, 600.0)


@pytest.mark.parametrize("text, expected", [
    ("bogus = 1\n" + GOOD, "unknown key 'bogus'"),
    (GOOD + "bogus = 1\n", "unknown key 'space.alpha.bogus'"),
    (GOOD.replace('name = "s"', 'name = "a b"'), "'name' must be a string of letters"),
    (GOOD.replace("[space.alpha]", "[space.alhpa]"), "'space.alhpa': unknown config field 'alhpa'"),
    (GOOD.replace("[space.alpha]", "[space.seed]"), "'space.seed': field 'seed' cannot be tuned"),
    (GOOD + "[space.beta]\nlow = 1\nhigh = 2\n", "'space.beta.type' must be one of float, int, categorical"),
    (GOOD.replace("high = 0.9", "high = 0.4"), "'space.alpha': low must be below high"),
    (GOOD.replace("high = 0.9", "high = 1.5"), "space.alpha.high: config field 'alpha' must lie in (0, 1)"),
    (GOOD.replace("low = 0.5", 'low = "a"'), "'space.alpha.low' must be a number"),
    (GOOD.replace("high = 0.9\n", ""), "missing key 'space.alpha.high'"),
    (GOOD + "log = true\nstep = 0.1\n", "step and log cannot be combined"),
    (GOOD + "[space.penalty]\ntype = \"float\"\nlow = 0.0\nhigh = 8.0\nlog = true\n",
     "'space.penalty': a log scale needs low > 0"),
    (GOOD + "[space.penalty]\ntype = \"int\"\nlow = 0.5\nhigh = 4\n", "'space.penalty.low' must be an integer"),
    (GOOD + "[space.num_candidates]\ntype = \"categorical\"\nchoices = []\n",
     "'space.num_candidates.choices' must be a non-empty list"),
    (GOOD + "[space.num_candidates]\ntype = \"categorical\"\nchoices = [4, 0]\n",
     "space.num_candidates.choices[1]: config field 'num_candidates' must be >= 1"),
    (GOOD + "[space.num_candidates]\ntype = \"categorical\"\nchoices = [4]\nlow = 1\n",
     "'space.num_candidates.low' does not apply to a categorical parameter"),
    (GOOD.replace('task = "', 'alpha = 0.7\ntask = "'), "'alpha' is set in [base] and tuned"),
    (GOOD + "[objective]\nkind = \"pareto\"\n", "'objective.kind' must be one of constrained, multi"),
    (GOOD + "[objective]\nfr_threshold = 1.5\n", "'objective.fr_threshold' must lie in [0, 1]"),
    (GOOD + "[objective]\nkind = \"multi\"\nfr_threshold = 0.5\n",
     "'objective.fr_threshold' applies only to kind = \"constrained\""),
    (GOOD + "[objective]\nseeds = []\n", "'objective.seeds' is an empty list"),
    (GOOD + "[objective]\nseeds = [0, 0]\n", "'objective.seeds' lists a seed twice"),
    (GOOD + "[objective]\nbudget = 500.0\n", "'objective.budget' must lie in [0, 1/(1-gamma)]"),
    (GOOD + "[sampler]\nname = \"cmaes\"\n", "'sampler.name' must be one of tpe, random"),
    (GOOD + "[pruner]\nname = \"asha\"\n", "'pruner.name' must be one of median, hyperband, none"),
    (GOOD + "[objective]\nkind = \"multi\"\n[pruner]\nname = \"median\"\n",
     "'pruner.name' must be \"none\" for a multi-objective study"),
    (GOOD + "[run]\ntrials = 0\n", "'run.trials' must be >= 1"),
    (GOOD + "[run]\nworkers = \"2\"\n", "'run.workers' must be an integer"),
    (GOOD + "[run]\nretries = -1\n", "'run.retries' must be >= 0"),
    (GOOD + "[run]\ntimeout = -1\n", "'run.timeout' must be >= 0"),
    (GOOD.replace(f'task = "{CHEETAH}"', 'task = "toy-two-state"'), "'base.task' must be a MuJoCo task"),
    (GOOD.replace("[space.alpha]\ntype = \"float\"\nlow = 0.5\nhigh = 0.9\n", "[space]\n"),
     "[space] is empty"),
    (f"name = \"s\"\n[base]\npreset = \"smoke\"\ntask = \"{CHEETAH}\"\n", "missing table [space]"),
    ("name = \"s\"\n[base\n", "invalid TOML"),
])
def test_each_bad_study_file_is_one_line_naming_the_key(tmp_path, text, expected):
    message = error_of(tmp_path, text)
    assert expected in message
    assert str(tmp_path / "study.toml") in message


def test_missing_study_file(tmp_path):
    with pytest.raises(StudyFileError, match="study file '.*nope.toml' does not exist"):
        load_study(tmp_path / "nope.toml")


def test_search_space_reaches_optuna_with_the_files_ranges(tmp_path):
    study = load_study(write(tmp_path, GOOD + textwrap.dedent("""
        [space.learning_rate]
        type = "float"
        low = 1e-4
        high = 1e-2
        log = true
        [space.penalty]
        type = "int"
        low = 0
        high = 12
        step = 4
        [space.num_candidates]
        type = "categorical"
        choices = [8, 16]
    """)))
    opt = optuna.create_study(sampler=optuna.samplers.RandomSampler(seed=0))
    seen = {p.name: set() for p in study.space}
    for _ in range(40):
        trial = opt.ask()
        for p in study.space:
            seen[p.name].add(p.suggest(trial))
        opt.tell(trial, 0.0)
    assert all(0.5 <= a <= 0.9 for a in seen["alpha"])
    assert all(1e-4 <= lr <= 1e-2 for lr in seen["learning_rate"])
    assert seen["penalty"] <= {0, 4, 8, 12} and len(seen["penalty"]) > 1
    assert seen["num_candidates"] == {8, 16}
    dist = opt.trials[0].distributions
    assert dist["learning_rate"].log and dist["penalty"].step == 4


def test_default_storage_is_a_journal_next_to_the_mlflow_store(tmp_path):
    assert default_storage(f"sqlite:///{tmp_path}/x/mlflow.db") == str(tmp_path / "x" / "optuna-journal.log")
    assert journal_path(str(tmp_path / "j.log")) == tmp_path / "j.log"
    assert journal_path("sqlite:///a.db") is None
    storage = open_storage(str(tmp_path / "j.log"))
    assert not has_heartbeat(storage)
    rdb = open_storage(f"sqlite:///{tmp_path}/optuna.db")
    assert has_heartbeat(rdb)  # an RDB gets heartbeats and stale-trial retry


def test_a_storage_password_is_never_shown(tmp_path):
    url = "postgresql://aegis:s3cret-pw@127.0.0.1:1/optuna"
    assert redact(url) == "postgresql://aegis:***@127.0.0.1:1/optuna"
    from aegis.errors import ConfigError

    with pytest.raises(ConfigError) as info:
        open_storage(url).get_all_studies()
    assert "s3cret-pw" not in str(info.value)
    assert "postgresql://aegis:***@127.0.0.1:1/optuna" in str(info.value)


def test_redact_blanks_only_the_password_of_the_netloc_in_any_form():
    from aegis.study.storage import redact_text, sqlalchemy_url

    assert redact("sqlite:////tmp/a:b@c/optuna.db") == "sqlite:////tmp/a:b@c/optuna.db"  # a path
    assert redact("postgres://u:p%40ss@h:5/db?x=1") == "postgres://u:***@h:5/db?x=1"
    url = "postgresql://u:p%40ss@h/db"
    assert redact_text("failed for p@ss, p%40ss", url) == "failed for ***, ***"
    assert sqlalchemy_url("postgres://u@h/db") == "postgresql://u@h/db"  # SQLAlchemy refuses postgres://
    assert sqlalchemy_url("postgresql+psycopg2://u@h/db") == "postgresql+psycopg2://u@h/db"


def test_a_study_on_the_mlflow_stores_own_database_is_refused_before_anything_opens(tmp_path):
    from aegis.errors import ConfigError
    from aegis.study.runner import StudyOptions, run_study
    from aegis.study.storage import shares_database

    assert shares_database("postgresql://a:pw@h:5/db", "postgresql+psycopg2://a@h:5/db")
    assert not shares_database("postgresql://a:pw@h:5/optuna", "postgresql://a:pw@h:5/mlflow")
    assert shares_database(f"sqlite:///{tmp_path}/m.db", f"sqlite:///{tmp_path}/../{tmp_path.name}/m.db")
    assert not shares_database(str(tmp_path / "optuna-journal.log"), f"sqlite:///{tmp_path}/m.db")
    study = load_study(write(tmp_path, GOOD))
    with pytest.raises(ConfigError, match="is the MLflow store's own database") as info:
        run_study(study, StudyOptions(storage="postgresql://a:pw@127.0.0.1:1/db", out=tmp_path / "o"),
                  uri="postgresql://a:pw@127.0.0.1:1/db")
    assert ":pw@" not in str(info.value)
    assert not (tmp_path / "o").exists()


# ---- overrides on the command line --------------------------------------------------------------

def test_an_override_sets_a_base_field_of_every_trial(tmp_path):
    path = write(tmp_path, GOOD)
    study = load_study(path, ["steps=20000", "penalty=4"])
    assert study.overrides == ("steps=20000", "penalty=4")
    cfg = study.config({"alpha": 0.7}, seed=0)
    assert (cfg.steps, cfg.penalty, cfg.alpha) == (20000, 4.0, 0.7)
    assert load_study(path).config({"alpha": 0.7}, seed=0).steps != 20000


@pytest.mark.parametrize("override, expected", [
    ("steps=1,2", "override 'steps=1,2': a study takes one value per field"),
    ("alpha=0.6", "override 'alpha=0.6': 'alpha' is tuned by [space.alpha]"),
    ("stepz=1", "override 'stepz=1': unknown config field 'stepz'; valid fields: task, "),
    ("steps=-1", "override 'steps=-1': config field 'steps' must be >= 1"),
    ("train_actor=maybe", "override 'train_actor=maybe': config field 'train_actor' must be"),
])
def test_a_bad_study_override_is_one_line_naming_it(tmp_path, override, expected):
    path = write(tmp_path, GOOD)
    with pytest.raises(StudyFileError) as info:
        load_study(path, [override])
    assert str(info.value).startswith(f"{path}: {expected}") and "\n" not in str(info.value)


def test_cli_reports_a_bad_study_override_in_one_line_exit_2(tmp_path, capsys):
    from aegis.cli import main

    path = write(tmp_path, GOOD)
    assert main(["study", str(path), "steps=1,2"]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"aegis study: error: {path}: override 'steps=1,2': a study takes one "
                          "value per field") and err.count("\n") == 1
