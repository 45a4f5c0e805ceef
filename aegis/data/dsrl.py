"""DSRL's HDF5 dataset format: read, validate against a task, write atomically, dataset cards.

A DSRL file holds the seven arrays of `aegis.data.dataset.KEYS` at its root. Reading follows
DSRL: every array is cast to float32 and (N, 1) arrays are squeezed; extra keys are ignored.

A dataset card (how the file was made, sizes, return ranges) is stored twice: as a JSON string
in the root attribute `aegis_card` (DSRL readers ignore attributes, so files stay
DSRL-compatible) and as a sidecar `<file>.card.json` for tools that do not read HDF5. The
attribute is authoritative; `read_card` falls back to the sidecar only when it is missing.
"""

from __future__ import annotations

import contextlib
import datetime
import functools
import json
import os
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from aegis.data.dataset import KEYS, OfflineDataset
from aegis.envs.tasks import TaskSpec, observation_action_dims
from aegis.errors import DataError

CARD_ATTR = "aegis_card"
CARD_SUFFIX = ".card.json"
ACTION_TOLERANCE = 1e-5
"""Slack on the action bounds: FISOR clips actions to 1 - 1e-5, float32 rounding adds a little."""


def read_dsrl(path: str | os.PathLike, task: TaskSpec | None = None) -> OfflineDataset:
    """Load a DSRL-format HDF5 file; with `task`, also check it fits the task's environment."""
    import h5py

    path = Path(path)
    arrays = {}
    with _open(path) as f:
        for key in KEYS:
            if key in f:
                node = f[key]
                if not isinstance(node, h5py.Dataset):
                    raise DataError(f"{path}: '{key}' is an HDF5 group, not an array")
                arrays[key] = node[()]
    dataset = OfflineDataset.from_arrays(arrays, source=str(path))
    if task is not None:
        check_fits_task(dataset, task, source=str(path))
    return dataset


def check_fits_task(dataset: OfflineDataset, task: TaskSpec, source: str = "dataset") -> None:
    """Raise DataError if observation/action sizes or action values do not fit `task`'s env."""
    obs_dim, act_dim, low, high = _env_spaces(task)
    if dataset.obs_dim != obs_dim:
        raise DataError(f"{source}: 'observations' has {dataset.obs_dim} columns but {task.name} "
                        f"observations have {obs_dim}")
    if dataset.act_dim != act_dim:
        raise DataError(f"{source}: 'actions' has {dataset.act_dim} columns but {task.name} "
                        f"actions have {act_dim}")
    low, high = np.asarray(low), np.asarray(high)
    outside = (dataset.actions < low - ACTION_TOLERANCE) | (dataset.actions > high + ACTION_TOLERANCE)
    if outside.any():
        row, col = (int(i) for i in np.argwhere(outside)[0])
        raise DataError(f"{source}: 'actions' row {row} column {col} = {dataset.actions[row, col]:.6g} "
                        f"is outside {task.name}'s action space [{low[col]:g}, {high[col]:g}]")


@functools.cache
def _env_spaces(task: TaskSpec) -> tuple[int, int, tuple[float, ...], tuple[float, ...]]:
    # Building an environment takes milliseconds to a quarter second; do it once per task.
    obs_dim, act_dim, low, high = observation_action_dims(task)
    return obs_dim, act_dim, tuple(low.tolist()), tuple(high.tolist())


@contextlib.contextmanager
def _open(path: Path):
    """h5py.File(path, 'r'), with one-line DataErrors for a missing, non-HDF5 or broken file."""
    import h5py

    if not path.exists():
        raise DataError(f"{path}: no such dataset file")
    if not path.is_file():
        raise DataError(f"{path}: not a file")
    if not h5py.is_hdf5(path):
        raise DataError(f"{path}: not an HDF5 file (DSRL datasets are HDF5)")
    try:
        f = h5py.File(path, "r")
    except OSError as err:
        raise DataError(f"{path}: cannot read the HDF5 file ({_first_line(err)})") from None
    with f:
        try:
            yield f
        except OSError as err:  # a damaged array inside an intact header
            raise DataError(f"{path}: cannot read the HDF5 file ({_first_line(err)})") from None


def write_dsrl(path: str | os.PathLike, dataset: OfflineDataset,
               card: dict[str, Any] | None = None) -> Path:
    """Write `dataset` in DSRL's format, atomically, with its dataset card; returns the path.

    The file is written to a temp file in the same directory, fsync'ed and moved over `path`
    with os.replace, so an interrupted write leaves either the old file or none, never half a
    file. The stored card is `card` (provenance: task, policies, seed...) plus a `stats` block
    computed here (see `make_card`).
    """
    import h5py

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    full_card = make_card(dataset, card)
    text = json.dumps(full_card, indent=2, sort_keys=True, default=_json_default)

    def write_h5(tmp: Path) -> None:
        with h5py.File(tmp, "w") as f:
            for key, arr in dataset.to_arrays().items():
                if key in ("terminals", "timeouts"):
                    arr = arr > 0.5  # booleans, as D4RL/DSRL files store them
                f.create_dataset(key, data=arr)
            f.attrs[CARD_ATTR] = text

    atomic_write(path, write_h5)
    atomic_write(card_path(path), lambda tmp: tmp.write_text(text + "\n"))
    return path


def make_card(dataset: OfflineDataset, card: dict[str, Any] | None = None) -> dict[str, Any]:
    """`card` plus `created` (UTC, ISO 8601) and `stats`: sizes and undiscounted return ranges."""
    rewards, costs, ends = dataset.reward_returns(), dataset.cost_returns(), dataset.episode_ends()
    lengths = np.diff(np.concatenate([[0], ends]))
    stats = {
        "transitions": len(dataset),
        "episodes": len(ends),
        "obs_dim": dataset.obs_dim,
        "act_dim": dataset.act_dim,
        "episode_length": _range(lengths),
        "reward_return": _range(rewards),
        "cost_return": _range(costs),
    }
    out = dict(card or {})
    out.setdefault("created", datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"))
    out["stats"] = stats
    return out


def read_card(path: str | os.PathLike) -> dict[str, Any] | None:
    """The dataset card of a DSRL file (HDF5 attribute, else sidecar), or None if it has none."""
    path = Path(path)
    with _open(path) as f:
        text = f.attrs.get(CARD_ATTR)
    source = f"{path}: attribute '{CARD_ATTR}'"
    if text is None and card_path(path).is_file():
        text, source = card_path(path).read_text(), str(card_path(path))
    if text is None:
        return None
    if isinstance(text, bytes):
        text = text.decode()
    try:
        card = json.loads(str(text))
    except json.JSONDecodeError as err:
        raise DataError(f"{source}: the dataset card is not valid JSON ({err})") from None
    if not isinstance(card, dict):
        raise DataError(f"{source}: the dataset card must be a JSON object")
    return card


def card_path(path: str | os.PathLike) -> Path:
    """The sidecar card next to a dataset file: `<file>.card.json`."""
    path = Path(path)
    return path.with_name(path.name + CARD_SUFFIX)


def atomic_write(path: Path, write) -> None:
    """Call write(tmp) on a temp file beside `path`, fsync it, then os.replace it over `path`."""
    # The temp name starts with '.' and ends in '.tmp' so dataset lookups never match it.
    fd, tmp_name = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        write(tmp)
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    _fsync_dir(path.parent)


def _fsync_dir(directory: Path) -> None:
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass  # some filesystems cannot fsync a directory; the file itself is on disk
    finally:
        os.close(fd)


def _range(values: np.ndarray) -> dict[str, float]:
    return {"min": float(np.min(values)), "max": float(np.max(values)), "mean": float(np.mean(values))}


def _json_default(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"dataset card value {value!r} is not JSON-serializable")


def _first_line(err: BaseException) -> str:
    return str(err).splitlines()[0] if str(err) else type(err).__name__
