"""DSRL HDF5 format: reading like DSRL, one-line validation errors, atomic writes, cards, `data info`."""

from __future__ import annotations

import json
import re

import h5py
import numpy as np
import pytest
from conftest import synthetic_arrays

from aegis.cli import main
from aegis.data import dsrl
from aegis.data.dataset import KEYS, OfflineDataset
from aegis.data.dsrl import card_path, read_card, read_dsrl, write_dsrl
from aegis.envs.tasks import get_task
from aegis.errors import DataError

CHEETAH = get_task("HalfCheetahVel")  # 17 observations, 6 actions in [-1, 1]


def write_raw(path, arrays, **attrs):
    with h5py.File(path, "w") as f:
        for key, value in arrays.items():
            f.create_dataset(key, data=value)
        f.attrs.update(attrs)
    return path


def test_reads_like_dsrl_column_vectors_float64_and_extra_keys(tmp_path):
    arrays = synthetic_arrays()
    raw = {k: (v[:, None] if v.ndim == 1 else v) for k, v in arrays.items()}  # (N, 1) scalars
    raw["infos/qpos"] = np.zeros((5, 3))  # an extra key, ignored
    path = write_raw(tmp_path / "d.hdf5", raw)
    data = read_dsrl(path, CHEETAH)
    assert data.rewards.shape == (5,) and data.rewards.dtype == np.float32
    assert data.observations.dtype == np.float32
    np.testing.assert_array_equal(data.observations, arrays["observations"].astype(np.float32))
    np.testing.assert_array_equal(data.episode_ends(), [3, 5])


def test_round_trip_keeps_arrays_and_stays_dsrl_shaped(tmp_path, small_dataset):
    path = write_dsrl(tmp_path / "sub" / "d.hdf5", small_dataset, card={"task": CHEETAH.name})
    back = read_dsrl(path, CHEETAH)
    for key in KEYS:
        np.testing.assert_array_equal(getattr(back, key), getattr(small_dataset, key))
    with h5py.File(path, "r") as f:
        assert sorted(f.keys()) == sorted(KEYS)  # the card is an attribute, not a key
        assert f["terminals"].dtype == np.bool_ and f["rewards"].shape == (5,)


def test_card_in_attribute_and_sidecar_with_stats(tmp_path, small_dataset):
    path = write_dsrl(tmp_path / "d.hdf5", small_dataset, card={"task": CHEETAH.name, "seed": 3})
    card = read_card(path)
    assert json.loads(card_path(path).read_text()) == card
    assert card["task"] == CHEETAH.name and card["seed"] == 3
    stats = card["stats"]
    assert (stats["transitions"], stats["episodes"], stats["obs_dim"], stats["act_dim"]) == (5, 2, 17, 6)
    # episode 0: 3 steps of reward 1, episode 1: 2 steps of reward 2; one cost step each
    assert stats["reward_return"] == {"min": 3.0, "max": 4.0, "mean": 3.5}
    assert stats["cost_return"] == {"min": 1.0, "max": 1.0, "mean": 1.0}
    assert stats["episode_length"] == {"min": 2.0, "max": 3.0, "mean": 2.5}


def test_read_card_falls_back_to_sidecar_and_none_without(tmp_path):
    path = write_raw(tmp_path / "d.hdf5", synthetic_arrays())
    assert read_card(path) is None
    card_path(path).write_text('{"task": "x"}')
    assert read_card(path) == {"task": "x"}
    card_path(path).write_text("[1, 2]")
    with pytest.raises(DataError, match=r"d\.hdf5\.card\.json: the dataset card must be a JSON object"):
        read_card(path)


def one_line_error(fn, *args):
    with pytest.raises(DataError) as info:
        fn(*args)
    message = str(info.value)
    assert "\n" not in message
    return message


def test_missing_file_and_non_hdf5(tmp_path):
    missing = tmp_path / "none.hdf5"
    assert one_line_error(read_dsrl, missing) == f"{missing}: no such dataset file"
    text = tmp_path / "d.hdf5"
    text.write_text("observations,actions\n1,2\n")
    assert one_line_error(read_dsrl, text) == f"{text}: not an HDF5 file (DSRL datasets are HDF5)"
    assert one_line_error(read_dsrl, tmp_path) == f"{tmp_path}: not a file"


def test_truncated_file(tmp_path, small_dataset):
    whole = write_dsrl(tmp_path / "whole.hdf5", small_dataset).read_bytes()
    half = tmp_path / "half.hdf5"
    half.write_bytes(whole[: len(whole) // 2])
    for read in (read_dsrl, read_card):
        assert one_line_error(read, half).startswith(f"{half}: cannot read the HDF5 file (")


def test_missing_key(tmp_path):
    arrays = synthetic_arrays()
    del arrays["timeouts"]
    path = write_raw(tmp_path / "d.hdf5", arrays)
    assert one_line_error(read_dsrl, path).startswith(f"{path}: missing key 'timeouts'")


def test_group_instead_of_array(tmp_path):
    arrays = synthetic_arrays()
    del arrays["costs"]
    path = write_raw(tmp_path / "d.hdf5", arrays)
    with h5py.File(path, "a") as f:
        f.create_group("costs")
    assert one_line_error(read_dsrl, path) == f"{path}: 'costs' is an HDF5 group, not an array"


def test_lengths_that_differ(tmp_path):
    arrays = synthetic_arrays()
    arrays["costs"] = arrays["costs"][:4]
    path = write_raw(tmp_path / "d.hdf5", arrays)
    assert one_line_error(read_dsrl, path) == f"{path}: 'costs' has 4 rows but 'observations' has 5"


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_nan_or_inf(tmp_path, bad):
    arrays = synthetic_arrays()
    arrays["next_observations"][2, 4] = bad
    path = write_raw(tmp_path / "d.hdf5", arrays)
    assert one_line_error(read_dsrl, path) == f"{path}: 'next_observations' holds NaN or inf (first at row 2)"


def test_sizes_that_do_not_fit_the_task(tmp_path):
    path = write_raw(tmp_path / "obs.hdf5", synthetic_arrays(obs_dim=27))
    assert one_line_error(read_dsrl, path, CHEETAH) == (
        f"{path}: 'observations' has 27 columns but {CHEETAH.name} observations have 17")
    path = write_raw(tmp_path / "act.hdf5", synthetic_arrays(act_dim=8))
    assert one_line_error(read_dsrl, path, CHEETAH) == (
        f"{path}: 'actions' has 8 columns but {CHEETAH.name} actions have 6")
    read_dsrl(path)  # without a task there is nothing to compare with


def test_actions_outside_the_action_space(tmp_path):
    arrays = synthetic_arrays()
    arrays["actions"][1, 2] = 1.0 + 5e-6  # FISOR-style rounding: within the tolerance
    read_dsrl(write_raw(tmp_path / "ok.hdf5", arrays), CHEETAH)
    arrays["actions"][3, 4] = -1.01
    path = write_raw(tmp_path / "bad.hdf5", arrays)
    assert one_line_error(read_dsrl, path, CHEETAH) == (
        f"{path}: 'actions' row 3 column 4 = -1.01 is outside {CHEETAH.name}'s action space [-1, 1]")


def test_environment_spaces_are_cached_per_task(tmp_path, monkeypatch):
    calls = []
    real = dsrl.observation_action_dims
    monkeypatch.setattr(dsrl, "observation_action_dims", lambda spec: calls.append(spec) or real(spec))
    dsrl._env_spaces.cache_clear()
    path = write_raw(tmp_path / "d.hdf5", synthetic_arrays())
    for _ in range(3):
        read_dsrl(path, CHEETAH)
    assert calls == [CHEETAH]
    dsrl._env_spaces.cache_clear()


class Interrupted(Exception):
    pass


def interrupt_after(monkeypatch, n_arrays):
    """Make h5py raise while writing the (n_arrays + 1)-th array."""
    real = h5py.Group.create_dataset
    written = []

    def create_dataset(self, name, *args, **kwargs):
        if len(written) == n_arrays:
            raise Interrupted(name)
        written.append(name)
        return real(self, name, *args, **kwargs)

    monkeypatch.setattr(h5py.Group, "create_dataset", create_dataset)


def test_interrupted_write_leaves_no_file_and_no_temp(tmp_path, monkeypatch, small_dataset):
    interrupt_after(monkeypatch, 3)
    with pytest.raises(Interrupted):
        write_dsrl(tmp_path / "d.hdf5", small_dataset)
    assert list(tmp_path.iterdir()) == []


def test_interrupted_write_keeps_the_old_file(tmp_path, monkeypatch, small_dataset):
    path = write_dsrl(tmp_path / "d.hdf5", small_dataset, card={"version": "old"})
    before = sorted(p.name for p in tmp_path.iterdir())
    new = OfflineDataset.from_arrays(synthetic_arrays(lengths=(4, 4, 4), seed=1))
    interrupt_after(monkeypatch, 5)
    with pytest.raises(Interrupted):
        write_dsrl(path, new, card={"version": "new"})
    assert sorted(p.name for p in tmp_path.iterdir()) == before == ["d.hdf5", "d.hdf5.card.json"]
    monkeypatch.undo()
    old = read_dsrl(path)
    np.testing.assert_array_equal(old.observations, small_dataset.observations)
    assert read_card(path)["version"] == "old"


# ---- aegis data info ------------------------------------------------------------------------

def test_data_info_prints_sizes_ranges_card_and_plots(tmp_path, small_dataset, capsys):
    path = write_dsrl(tmp_path / "d.hdf5", small_dataset, card={"task": CHEETAH.name, "seed": 7})
    png = tmp_path / "plots" / "returns.png"
    assert main(["data", "info", str(path), "--gamma", "0.5", "--plot", str(png)]) == 0
    out = capsys.readouterr().out
    assert re.search(rf"task\s+{CHEETAH.name} \(from the card\)", out)
    assert re.search(r"transitions\s+5\n", out) and re.search(r"episodes\s+2\n", out)
    assert re.search(r"reward return\s+min 3.00  max 4.00  mean 3.50", out)
    # gamma 0.5: 1 + .5 + .25 = 1.75 and 2 + 1 = 3
    assert re.search(r"discounted reward return \(γ=0.5\)\s+min 1.75  max 3.00  mean 2.38", out)
    assert re.search(r"discounted cost return \(γ=0.5\)\s+min 1.00  max 1.00", out)
    # DSRL: (R - 5.75) / (2806.93 - 5.75)
    assert f"min {(3 - 5.75) / 2801.18:.3f}  max {(4 - 5.75) / 2801.18:.3f}" in out
    assert '"seed": 7' in out
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_data_info_task_from_file_name_and_bad_input(tmp_path, capsys):
    path = write_raw(tmp_path / f"{CHEETAH.name}-250-2.hdf5", synthetic_arrays(obs_dim=27))
    assert main(["data", "info", str(path)]) == 2
    err = capsys.readouterr().err
    assert err == (f"aegis data: error: {path}: 'observations' has 27 columns but {CHEETAH.name} "
                   f"observations have 17\n")
    assert main(["data", "info", str(path), "--gamma", "1.5"]) == 2
    assert capsys.readouterr().err == "aegis data: error: --gamma must lie in (0, 1), got 1.5\n"
