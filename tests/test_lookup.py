"""Dataset lookup order: explicit path, $AEGIS_DATA_DIR, DSRL's cache, then the built-in build."""

from __future__ import annotations

from pathlib import Path

import pytest

from aegis.data import lookup
from aegis.data.lookup import find_dsrl_named, resolve_dataset
from aegis.envs.tasks import get_task
from aegis.errors import ConfigError, DataError

TASK = get_task("HalfCheetahVel").name


@pytest.fixture
def dirs(tmp_path, monkeypatch):
    aegis_dir, dsrl_dir = tmp_path / "aegis", tmp_path / "dsrl"
    aegis_dir.mkdir()
    dsrl_dir.mkdir()
    monkeypatch.setenv("AEGIS_DATA_DIR", str(aegis_dir))
    monkeypatch.setenv("DSRL_DATASET_DIR", str(dsrl_dir))
    return aegis_dir, dsrl_dir


def touch(path: Path) -> Path:
    path.write_bytes(b"")
    return path


class FakeBuilder:
    def __init__(self):
        self.calls = []

    def __call__(self, task, out_path, seed=0, progress=True):
        self.calls.append((task, Path(out_path), seed, progress))
        return touch(Path(out_path))


def never_build(*args, **kwargs):
    raise AssertionError("the builder must not run when a dataset exists")


def test_explicit_path_wins_over_everything(dirs, tmp_path):
    aegis_dir, dsrl_dir = dirs
    touch(aegis_dir / f"{TASK}.hdf5")
    mine = touch(tmp_path / "mine.hdf5")
    assert resolve_dataset(TASK, str(mine), build=never_build) == mine


def test_explicit_path_missing_is_an_error(dirs, tmp_path):
    touch(dirs[0] / f"{TASK}.hdf5")  # a fallback exists, but an explicit path must not fall back
    with pytest.raises(DataError, match=r"^dataset file '.*nope\.hdf5' does not exist$"):
        resolve_dataset(TASK, str(tmp_path / "nope.hdf5"), build=never_build)
    with pytest.raises(DataError, match=r"is not a file$"):
        resolve_dataset(TASK, str(tmp_path), build=never_build)


def test_aegis_dir_own_file_wins_over_dsrl_names_and_cache(dirs):
    aegis_dir, dsrl_dir = dirs
    own = touch(aegis_dir / f"{TASK}.hdf5")
    touch(aegis_dir / f"{TASK}-250-9999.hdf5")
    touch(dsrl_dir / f"{TASK}-250-9999.hdf5")
    touch(aegis_dir / f"{TASK}-aegis.hdf5")
    assert resolve_dataset(TASK, build=never_build) == own


def test_aegis_dir_dsrl_name_wins_over_dsrl_cache_and_builtin(dirs):
    aegis_dir, dsrl_dir = dirs
    named = touch(aegis_dir / f"{TASK}-250-10.hdf5")
    touch(dsrl_dir / f"{TASK}-250-9999.hdf5")
    touch(aegis_dir / f"{TASK}-aegis.hdf5")
    assert resolve_dataset(TASK, build=never_build) == named


def test_dsrl_cache_wins_over_builtin(dirs):
    aegis_dir, dsrl_dir = dirs
    cached = touch(dsrl_dir / f"{TASK}-250-1000.hdf5")
    touch(aegis_dir / f"{TASK}-aegis.hdf5")
    assert resolve_dataset(TASK, build=never_build) == cached


def test_dsrl_cache_defaults_to_home(tmp_path, monkeypatch):
    monkeypatch.setenv("HOME", str(tmp_path))
    monkeypatch.delenv("DSRL_DATASET_DIR", raising=False)
    monkeypatch.delenv("AEGIS_DATA_DIR", raising=False)
    cache = tmp_path / ".dsrl" / "datasets"
    cache.mkdir(parents=True)
    cached = touch(cache / f"{TASK}-250-5.hdf5")
    assert resolve_dataset("HalfCheetahVel", build=never_build) == cached
    assert lookup.builtin_path(TASK) == tmp_path / ".aegis" / "datasets" / f"{TASK}-aegis.hdf5"


def test_dsrl_name_pattern_and_deterministic_choice(tmp_path):
    for name in (f"{TASK}-250-1000.hdf5", f"{TASK}-300-1000.hdf5", f"{TASK}-250-999.hdf5",
                 f"{TASK}-250.5-20.hdf5",
                 # none of these count:
                 f"{TASK}-250-5000.h5", f"{TASK}-aegis.hdf5", f"{TASK}-x-5000.hdf5",
                 f"{TASK}-250-5000.hdf5.card.json", f".{TASK}-250-5000.hdf5.abc.tmp",
                 "OfflineAntVelocityGymnasium-v1-250-5000.hdf5", f"x{TASK}-250-5000.hdf5"):
        touch(tmp_path / name)
    # most trajectories first, then the larger max_cost
    assert find_dsrl_named(tmp_path, TASK) == tmp_path / f"{TASK}-300-1000.hdf5"
    assert find_dsrl_named(tmp_path / "missing", TASK) is None


def test_builtin_is_reused_without_building(dirs):
    built = touch(dirs[0] / f"{TASK}-aegis.hdf5")
    assert resolve_dataset(TASK, build=never_build) == built


def test_a_builtin_dataset_of_another_recipe_is_rebuilt(dirs, capsys):
    import json

    from aegis.behavior.build import card_differences
    from aegis.data.dsrl import card_path

    built = touch(dirs[0] / f"{TASK}-aegis.hdf5")
    card = {"made_by": "aegis.behavior.build.make_dataset", "seed": 0, "repeats": 2,
            "episode_len": 1000, "action_noise_std": [0.0, 0.1, 0.2, 0.4],
            "speed_schedules": {"schedules": [{"kind": "Constant", "name": "constant 0.5",
                                               "level": 0.5}]},
            "behavior_weights": {"sha256": "0" * 64}}
    card_path(built).write_text(json.dumps(card))
    assert card_differences(card, TASK) == ["speed_schedules.schedules", "behavior_weights.sha256"]
    build = FakeBuilder()
    assert resolve_dataset(TASK, build=build) == built and len(build.calls) == 1
    assert "was made by another recipe or behavior (card fields speed_schedules.schedules, " \
           "behavior_weights.sha256 differ); rebuilding it" in capsys.readouterr().err
    # a card today's recipe and weights would write is used as it is, and so is a hand-made file
    import hashlib

    from aegis.behavior.build import RECIPES
    from aegis.behavior.schedules import describe
    from aegis.behavior.specs import behavior_spec

    spec = behavior_spec(TASK)
    card["speed_schedules"]["schedules"] = [describe(s) for s in RECIPES[spec.task.short].schedules]
    card["behavior_weights"]["sha256"] = hashlib.sha256(spec.weights_path.read_bytes()).hexdigest()
    card_path(built).write_text(json.dumps(card))
    assert resolve_dataset(TASK, build=never_build) == built
    card_path(built).write_text(json.dumps(card | {"made_by": "me", "seed": 3}))
    assert resolve_dataset(TASK, build=never_build) == built


def test_builder_runs_only_when_nothing_is_found(dirs, monkeypatch):
    aegis_dir, _ = dirs
    nested = aegis_dir / "deeper" / "still"
    monkeypatch.setenv("AEGIS_DATA_DIR", str(nested))  # the builder's directory is created
    build = FakeBuilder()
    path = resolve_dataset("HalfCheetahVel", build=build, seed=4)
    assert path == nested / f"{TASK}-aegis.hdf5"
    assert build.calls == [(TASK, path, 4, True)]
    assert resolve_dataset(TASK, build=build) == path  # second time: found, not rebuilt
    assert len(build.calls) == 1


def test_builder_failure_lists_where_it_looked(dirs):
    aegis_dir, dsrl_dir = dirs

    def no_policies(task, out_path, seed=0, progress=True):
        raise DataError(f"no built-in behavior policies for {task}")

    with pytest.raises(DataError) as info:
        resolve_dataset(TASK, build=no_policies)
    message = str(info.value)
    assert message == (
        f"no dataset for {TASK} (looked in {aegis_dir / (TASK + '.hdf5')}, "
        f"{aegis_dir / (TASK + '-*-*.hdf5')}, {dsrl_dir / (TASK + '-*-*.hdf5')}, "
        f"{aegis_dir / (TASK + '-aegis.hdf5')}) and the built-in one could not be made: "
        f"no built-in behavior policies for {TASK}")


def test_builder_that_writes_nothing(dirs):
    with pytest.raises(DataError, match="the dataset builder reported .* but no file is there"):
        resolve_dataset(TASK, build=lambda task, out, seed=0, progress=True: out)


def test_missing_builder_module_is_a_clear_error(dirs, monkeypatch):
    import builtins

    real_import = builtins.__import__

    def fake_import(name, *args, **kwargs):
        if name == "aegis.behavior.build":
            raise ModuleNotFoundError(f"No module named '{name}'", name=name)
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", fake_import)
    with pytest.raises(DataError, match=r"and this installation has no built-in dataset builder "
                                        r"\(aegis\.behavior\.build\)$"):
        resolve_dataset(TASK)


def test_unknown_task(dirs):
    with pytest.raises(ConfigError, match="unknown task 'Nope'"):
        resolve_dataset("Nope", build=never_build)


# ---- aegis data make / behavior ----------------------------------------------------------------

def fake_module(monkeypatch, name, **functions):
    import sys
    import types

    module = types.ModuleType(name)
    module.__dict__.update(functions)
    monkeypatch.setitem(sys.modules, name, module)
    monkeypatch.setitem(sys.modules, "aegis.behavior", types.ModuleType("aegis.behavior"))


def test_data_make_calls_the_builder_with_the_builtin_path(dirs, monkeypatch, capsys, tmp_path):
    from aegis.cli import main

    build = FakeBuilder()
    checked = []
    fake_module(monkeypatch, "aegis.behavior.build", make_dataset=build,
                limit_violations=lambda card: checked.append(card) or [])
    card = {"stats": {"episodes": 264}, "feasible": {"budget": 2.0, "share": 0.4},
            "early_overlap": {"share": 0.3}}
    monkeypatch.setattr("aegis.data.dsrl.read_card", lambda path: card)  # the fake file has none
    assert main(["data", "make", "HalfCheetahVel", "--seed", "3"]) == 0
    assert build.calls == [(TASK, dirs[0] / f"{TASK}-aegis.hdf5", 3, True)]
    assert main(["data", "make", TASK, "--out", str(tmp_path / "x.hdf5")]) == 0
    assert build.calls[1] == (TASK, tmp_path / "x.hdf5", 0, True)
    out = capsys.readouterr().out.splitlines()
    assert f"dataset written to {tmp_path / 'x.hdf5'}" in out
    assert checked == [card, card] and out[-1] == "meets the built-in dataset limits"  # each build
    assert "episodes 264, feasible at delta0 = 2.0: 0.4, early overlap share 0.3" in out


def test_data_behavior_calls_the_trainer(monkeypatch, capsys, tmp_path):
    import aegis.behavior.resume  # noqa: F401 - imported before fake_module hides the package
    from aegis.cli import main

    monkeypatch.setenv("AEGIS_DATA_DIR", str(tmp_path))
    calls = []

    def train_behavior(task, seed=0, steps=None, progress=True, max_seconds=None, state_file=None):
        calls.append((task, seed, steps, progress, state_file))
        return Path("/weights/x.pt")

    fake_module(monkeypatch, "aegis.behavior.train", train_behavior=train_behavior)
    assert main(["data", "behavior", "HalfCheetahVel", "--steps", "500", "--seed", "2"]) == 0
    # a stopped training's state lives under $AEGIS_DATA_DIR, named by task and seed
    state = tmp_path / ".behavior" / "HalfCheetahVel-seed2.state.pt"
    assert calls == [(TASK, 2, 500, True, state)]
    assert capsys.readouterr().out == "behavior policies written to /weights/x.pt\n"
    assert main(["data", "behavior", TASK, "--steps", "0"]) == 2
    assert capsys.readouterr().err == "aegis data: error: --steps must be >= 1, got 0\n"


def test_data_make_without_the_builder_module(monkeypatch, capsys):
    import sys

    from aegis.cli import main

    monkeypatch.setitem(sys.modules, "aegis.behavior.build", None)  # import raises ModuleNotFoundError
    assert main(["data", "make", "HalfCheetahVel"]) == 1
    assert capsys.readouterr().err == ("aegis data: error: this installation has no dataset builder "
                                       "(aegis.behavior.build.make_dataset)\n")
    assert main(["data", "make", "Nope"]) == 2
