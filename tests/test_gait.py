"""Oscillator gait policies and their search (aegis.behavior.gait)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from aegis.behavior.gait import GaitPolicy, Gaits, GaitSearch, gait_speeds, increasing, speed_table
from aegis.behavior.policy import load_policies, load_weights
from aegis.behavior.specs import behavior_spec
from aegis.behavior.train import train_behavior
from aegis.envs.tasks import get_task
from aegis.errors import ConfigError, DataError

SWIMMER = "OfflineSwimmerVelocityGymnasium-v1"


def _two_row_policy() -> GaitPolicy:
    gaits = Gaits.open_loop(frequency=[0.02, 0.04], amplitude=[[0.0, 0.0], [1.0, 0.5]],
                            offset=[[0.0, -1.0], [0.0, -1.0]], bias=[[0.1, 0.0], [0.1, 0.0]],
                            obs_dim=8)
    return GaitPolicy("test", 0, np.array([0.0, 0.2]), gaits, np.full(2, -1.0, np.float32),
                      np.full(2, 1.0, np.float32))


def test_a_target_between_rows_interpolates_and_targets_beyond_clamp():
    policy = _two_row_policy()
    mid = policy.at(np.array([0.1, -5.0, 5.0]))
    assert mid.frequency.tolist() == pytest.approx([0.03, 0.02, 0.04])
    assert np.allclose(mid.amplitude, [[0.5, 0.25], [0.0, 0.0], [1.0, 0.5]])
    # a_j = bias_j + amp_j sin(phase + offset_j), by hand at phase pi / 2 and target 0.1.
    actions, phase = policy.step(np.zeros((1, 8)), np.array([0.1]), np.array([math.pi / 2]))
    assert actions[0].tolist() == pytest.approx([0.1 + 0.5, 0.25 * math.sin(math.pi / 2 - 1.0)])
    assert phase[0] == pytest.approx(math.pi / 2 + 2 * math.pi * 0.03)


def test_a_speed_change_moves_the_parameters_not_the_phase():
    policy = _two_row_policy()
    phase = np.array([1.0])
    for target in (0.2, 0.2, 0.0, 0.0):  # the schedule drops to the resting row
        _, nxt = policy.step(np.zeros((1, 8)), np.array([target]), phase)
        expected = 0.04 if target == 0.2 else 0.02
        assert nxt[0] == pytest.approx(np.mod(phase[0] + 2 * math.pi * expected, 2 * math.pi))
        phase = nxt


def test_actions_stay_in_bounds():
    k = 50
    gaits = Gaits.open_loop(np.full(k, 0.05), np.ones((k, 2)), np.zeros((k, 2)),
                            np.tile([0.3, -0.3], (k, 1)), obs_dim=8)
    a = gaits.actions(np.linspace(0, 2 * math.pi, k), np.zeros((k, 8)))
    assert a.shape == (k, 2) and a.max() == 1.0 and a.min() == -1.0  # 1.3 and -1.3 clipped


def test_a_travelling_wave_swims_where_a_resting_swimmer_glides():
    task = get_task(SWIMMER)
    rows = Gaits.open_loop(np.full(3, 0.02), [[0.0, 0.0], [1.0, 1.0], [1.0, 1.0]],
                           [[0.0, 0.0], [0.0, -math.pi / 4], [0.0, math.pi / 4]], np.zeros((3, 2)),
                           obs_dim=8)
    rest, ahead, back = gait_speeds(task, rows, steps=300, warmup=100, same_start=True)
    # Swimmer glides on its random initial velocity (|v| <= 0.1 m/s) with little drag; the
    # joints' phase lag sets the direction. Measured: 0.038, 0.096 and -0.113 m/s.
    assert abs(rest) < 0.05
    assert ahead > rest + 0.04 and back < -0.08, (rest, ahead, back)


def test_a_speed_table_is_thinned_to_increasing_speeds():
    task = get_task(SWIMMER)
    search = GaitSearch(frequency=(0.01, 0.08), eval_steps=300, warmup=100, table_rows=5)
    base = Gaits.open_loop([0.02], [[1.0, 1.0]], [[0.0, -math.pi / 4]], np.zeros((1, 2)), obs_dim=8)
    speeds, rows = speed_table(task, base, "amplitude", search)
    assert np.all(np.diff(speeds) > 0) and len(rows) == len(speeds) >= 2
    assert rows.amplitude[0].tolist() == [0.0, 0.0]  # scale 0 rests, and is kept as the floor
    with pytest.raises(ConfigError, match="scale must be 'amplitude', 'frequency' or 'feedback'"):
        speed_table(task, base, "offset", search)


def test_bad_search_fields_are_named():
    with pytest.raises(ConfigError, match="gait field 'frequency'"):
        GaitSearch(frequency=(0.1, 0.05))
    with pytest.raises(ConfigError, match="gait field 'elite' \\(9\\) must not exceed 4"):
        GaitSearch(frequency=(0.01, 0.08), population=4, elite=9)
    with pytest.raises(ConfigError, match="gait field 'elite' \\(3\\) must not exceed 2 for "
                                          "method 'ars'"):
        GaitSearch(method="ars", population=4, elite=3)
    with pytest.raises(ConfigError, match="gait field 'warmup'"):
        GaitSearch(frequency=(0.01, 0.08), eval_steps=100, warmup=100)
    with pytest.raises(ConfigError, match="gait field 'method' must be one of ars, cem"):
        GaitSearch(method="sac")
    with pytest.raises(ConfigError, match="gait field 'starts' must be >= 1, got 0"):
        GaitSearch(starts=0)


def test_explicit_reset_seeds_match_the_same_start_rows():
    task = get_task(SWIMMER)
    rows = Gaits.open_loop([0.02, 0.03], [[1.0, 1.0], [0.5, 0.5]], [[0.0, -0.8], [0.0, -0.8]],
                           np.zeros((2, 2)), obs_dim=8)
    same = gait_speeds(task, rows, steps=60, warmup=10, seed=5, same_start=True)
    explicit = gait_speeds(task, rows, steps=60, warmup=10, reset_seeds=np.array([5, 5]))
    assert np.array_equal(same, explicit)


@pytest.fixture(scope="module")
def searched(tmp_path_factory):
    """A one-iteration search (the smallest step budget buys one)."""
    out = tmp_path_factory.mktemp("gait") / "sw.pt"
    return train_behavior(SWIMMER, seed=0, steps=1, progress=False, out_path=out)


def test_a_one_iteration_search_writes_a_gait_file_that_round_trips(searched):
    spec = behavior_spec(SWIMMER)
    out = searched
    weights = load_weights(SWIMMER, out)
    assert weights["kind"] == "gait" and weights["training"]["search"]["iterations"] == 1
    assert weights["training"]["steps"] == spec.gait.steps_per_iteration
    assert [r["name"] for r in weights["policies"]] == [
        "iter1-feedback", "final-feedback", "search-path"]
    policies = load_policies(SWIMMER, out)
    for policy, record in zip(policies, weights["policies"]):
        assert all(v.dtype == torch.float16 for v in record["state"].values())
        assert np.array_equal(policy.speed, record["state"]["speed"].double().numpy())
        assert np.all(np.diff(policy.speed) > 0)
    assert len(weights["tracking"]) == 3


def test_a_gait_file_missing_a_table_column_is_a_data_error(searched, tmp_path):
    weights = torch.load(searched, weights_only=True)
    del weights["policies"][0]["state"]["speed"]
    torch.save(weights, tmp_path / "broken.pt")
    with pytest.raises(DataError, match="broken.pt: a malformed policy record") as err:
        load_weights(SWIMMER, tmp_path / "broken.pt")
    assert "\n" not in str(err.value)


def test_a_linear_gait_acts_on_the_observation():
    k = np.zeros((1, 2, 8))
    k[0, 0, 3], k[0, 1, 0] = 0.5, -2.0
    gaits = Gaits.linear(k)
    obs = np.zeros((1, 8))
    obs[0, 3], obs[0, 0] = 0.4, 0.25
    assert gaits.actions(np.zeros(1), obs).tolist() == [[0.2, -0.5]]
    # Scaling the feedback by c scales the action (inside the clip).
    half = gaits.scaled("feedback", np.array([0.5]))
    assert half.actions(np.zeros(1), obs).tolist() == [[0.1, -0.25]]


def test_increasing_keeps_each_row_faster_than_all_before_it():
    gaits = Gaits.linear(np.arange(5.0).reshape(5, 1, 1))
    speeds, rows = increasing(np.array([0.0, 0.2, 0.1, 0.3, 0.3]), gaits)
    assert speeds.tolist() == [0.0, 0.2, 0.3] and rows.feedback.ravel().tolist() == [0, 1, 3]
