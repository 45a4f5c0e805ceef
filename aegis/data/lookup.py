"""Where a task's offline data comes from. Nothing is ever downloaded.

`resolve_dataset(task, dataset)` returns the first of:

1. `dataset`, an explicit path, if given (a DataError if it does not exist);
2. in `$AEGIS_DATA_DIR` (default `~/.aegis/datasets`): `{Task}.hdf5`, else the DSRL-named
   `{Task}-{max_cost}-{num_trajectories}.hdf5` with the most trajectories (ties: the larger
   max_cost);
3. in DSRL's own cache, `$DSRL_DATASET_DIR` (default `~/.dsrl/datasets`): the DSRL-named file,
   chosen the same way;
4. the built-in dataset `$AEGIS_DATA_DIR/{Task}-aegis.hdf5`, built on first use by
   `aegis.behavior.build.make_dataset` (rolling out the package's behavior policies), and
   rebuilt when its card shows another recipe, seed or behavior weights than today's.

`{Task}` is DSRL's task name (e.g. OfflineHalfCheetahVelocityGymnasium-v1; the paper's short
name is accepted as `task`). In the DSRL names max_cost is a number and num_trajectories an
integer; no other file name counts, so a user's own data goes in as `{Task}.hdf5`. Real DSRL
data thus wins over the built-in substitute as soon as it is present.
"""

from __future__ import annotations

import os
import re
from collections.abc import Callable, Iterable
from pathlib import Path

from aegis.envs.tasks import TaskSpec, get_task
from aegis.errors import AegisError, DataError

Builder = Callable[..., Path]
"""make_dataset(task: str, out_path: Path, seed: int = 0, progress: bool = True) -> Path"""


def aegis_data_dir() -> Path:
    return Path(os.environ.get("AEGIS_DATA_DIR") or "~/.aegis/datasets").expanduser()


def dsrl_data_dir() -> Path:
    return Path(os.environ.get("DSRL_DATASET_DIR") or "~/.dsrl/datasets").expanduser()


def builtin_path(task: str | TaskSpec) -> Path:
    """Where the built-in dataset of `task` lives (built or not)."""
    return aegis_data_dir() / f"{_spec(task).name}-aegis.hdf5"


def find_dsrl_named(directory: Path, task: str | TaskSpec) -> Path | None:
    """The `{Task}-{max_cost}-{num_trajectories}.hdf5` in `directory` with the most
    trajectories (then the larger max_cost, then the name), or None."""
    name = _spec(task).name
    pattern = re.compile(rf"{re.escape(name)}-(\d+(?:\.\d+)?)-(\d+)\.hdf5")
    found = []
    if directory.is_dir():
        for path in directory.iterdir():
            match = pattern.fullmatch(path.name)
            if match and path.is_file():
                found.append((int(match.group(2)), float(match.group(1)), path.name, path))
    return max(found)[3] if found else None


def find_dataset(task: str | TaskSpec) -> Path | None:
    """Lookup levels 2-4 without building: the file `resolve_dataset` would use, or None."""
    spec = _spec(task)
    own = aegis_data_dir() / f"{spec.name}.hdf5"
    if own.is_file():
        return own
    for directory in (aegis_data_dir(), dsrl_data_dir()):
        path = find_dsrl_named(directory, spec)
        if path is not None:
            return path
    built = builtin_path(spec)
    return built if built.is_file() else None


def searched(task: str | TaskSpec) -> str:
    """The places `find_dataset` looks, for error messages."""
    name = _spec(task).name
    return (f"{aegis_data_dir() / (name + '.hdf5')}, {aegis_data_dir() / (name + '-*-*.hdf5')}, "
            f"{dsrl_data_dir() / (name + '-*-*.hdf5')}, {builtin_path(name)}")


def resolve_dataset(task: str | TaskSpec, dataset: str | os.PathLike = "",
                    build: Builder | None = None, seed: int = 0, progress: bool = True) -> Path:
    """The dataset file for `task` (module docstring: lookup order). The built-in dataset is
    built with `build` (default: aegis.behavior.build.make_dataset) only when nothing is found."""
    if dataset:
        path = Path(dataset).expanduser()
        if not path.is_file():
            raise DataError(f"dataset file '{path}' does not exist" if not path.exists()
                            else f"dataset '{path}' is not a file")
        return path
    spec = _spec(task)
    path = find_dataset(spec)
    if path is not None and not (path == builtin_path(spec) and _stale(path, spec, seed)):
        return path
    where = searched(spec)
    if build is None:
        build = _default_builder(spec, where)
    out = builtin_path(spec)
    out.parent.mkdir(parents=True, exist_ok=True)
    try:
        built = Path(build(spec.name, out, seed=seed, progress=progress))
    except AegisError as err:
        raise DataError(f"no dataset for {spec.name} (looked in {where}) and the built-in one "
                        f"could not be made: {err}") from None
    if not built.is_file():
        raise DataError(f"the dataset builder reported {built} for {spec.name}, but no file is there")
    return built


def prepare_datasets(configs: Iterable, progress: bool = False) -> None:
    """Find (or build, once) every dataset the configs' jobs need, before any of them starts: a
    missing file is one error now instead of one failed job each, and two workers never build
    the same built-in dataset side by side. Toy tasks sample their data and are skipped."""
    from aegis.oracle.toy import is_toy

    for task, dataset in sorted({(cfg.task, cfg.dataset) for cfg in configs}):
        if not is_toy(task):
            resolve_dataset(task, dataset, progress=progress)


def _stale(path: Path, spec: TaskSpec, seed: int) -> bool:
    """A built-in dataset whose card today's recipe or behavior weights would write otherwise
    (aegis.behavior.build.card_differences) is rebuilt, and says so: it was made before a
    change to them, and its episodes are not the ones the task ships now."""
    import json

    from aegis.data.dsrl import card_path, read_card

    try:  # the sidecar, written with the file, is quicker to read than the HDF5 attribute
        sidecar = card_path(path)
        card = json.loads(sidecar.read_text()) if sidecar.is_file() else read_card(path)
    except (DataError, OSError, ValueError):
        return False  # unreadable: reading the dataset later says why
    if not card or card.get("made_by") != "aegis.behavior.build.make_dataset":
        return False  # a file put there by hand is used as it is
    try:
        from aegis.behavior.build import card_differences
    except ModuleNotFoundError:
        return False
    differ = card_differences(card, spec.name, seed)
    if differ:
        import sys

        print(f"aegis: the built-in dataset {path} was made by another recipe or behavior "
              f"(card fields {', '.join(differ)} differ); rebuilding it", file=sys.stderr)
    return bool(differ)


def _default_builder(spec: TaskSpec, where: str) -> Builder:
    try:
        from aegis.behavior.build import make_dataset
    except ModuleNotFoundError as err:
        if not (err.name or "").startswith("aegis.behavior"):
            raise
        raise DataError(f"no dataset for {spec.name} (looked in {where}) and this installation "
                        f"has no built-in dataset builder (aegis.behavior.build)") from None
    return make_dataset


def _spec(task: str | TaskSpec) -> TaskSpec:
    return task if isinstance(task, TaskSpec) else get_task(task)
