"""Behavior policies and the built-in datasets they generate (aegis.behavior)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from aegis.behavior.build import (LIMITS, RECIPES, Recipe, build_dataset, early_overlap,
                                  feasible_episodes, limit_violations, make_dataset)
from aegis.behavior.policy import load_policies, load_weights
from aegis.behavior.schedules import Constant, RandomSteps, Switch
from aegis.behavior.specs import WEIGHTS_DIR, behavior_spec
from aegis.behavior.train import mean_speeds, tracking_reward, train_behavior
from aegis.data.dataset import OfflineDataset
from aegis.data.dsrl import read_card, read_dsrl
from aegis.envs.tasks import get_task
from aegis.errors import AegisError, ConfigError, DataError

CHEETAH = "OfflineHalfCheetahVelocityGymnasium-v1"
HOPPER = "OfflineHopperVelocityGymnasium-v1"
SWIMMER = "OfflineSwimmerVelocityGymnasium-v1"
WALKER = "OfflineWalker2dVelocityGymnasium-v1"
ANT = "OfflineAntVelocityGymnasium-v1"
SHIPPED = (CHEETAH, HOPPER, SWIMMER, WALKER, ANT)

# 3 policies x 2 schedules x 2 noise levels x 1 repeat = 12 episodes of 40 steps.
TINY = Recipe(schedules=(Constant(0.5), Switch(0.5, 1.5, 20)), noise_levels=(0.0, 0.3),
              repeats=1, max_steps=40, batch=5)


@pytest.fixture(scope="module")
def tiny_cheetah():
    return build_dataset(CHEETAH, seed=0, progress=False, recipe=TINY)


# ---- the budget dynamics used for the card's feasible share -----------------------------------

def _episodes(*cost_rows) -> OfflineDataset:
    costs = np.concatenate(cost_rows).astype(np.float32)
    n = len(costs)
    timeouts = np.zeros(n, np.float32)
    timeouts[np.cumsum([len(r) for r in cost_rows]) - 1] = 1
    return OfflineDataset.from_arrays({
        "observations": np.zeros((n, 1)), "next_observations": np.zeros((n, 1)),
        "actions": np.zeros((n, 1)), "rewards": np.zeros(n), "costs": costs,
        "terminals": np.zeros(n), "timeouts": timeouts})


def test_feasibility_follows_the_capped_budget_recursion():
    ones, zeros = np.ones, np.zeros
    data = _episodes(
        np.r_[1, 1, zeros(10)],        # 2 -> 1.0101 -> 0.0102 -> grows: feasible
        np.r_[1, 1, 1, zeros(10)],     # third cost takes the budget below 0
        np.r_[zeros(400), ones(600)],  # 2 / 0.99^400 > 100: capped, costs are then free
        np.r_[zeros(380), ones(620)],  # 2 / 0.99^380 = 91 < 100: drifts down to below 0
    )
    assert feasible_episodes(data, 2.0, 0.99).tolist() == [True, False, True, False]
    # A budget of 3 absorbs the third cost (3 -> 2.02 -> 1.03 -> 0.03) and reaches the cap
    # within 380 cost-free steps (3 / 0.99^380 = 137).
    assert feasible_episodes(data, 3.0, 0.99).tolist() == [True, True, True, True]


def test_tracking_reward_peaks_at_the_target_and_rewards_moving_below_it():
    speed = np.array([-1.0, 0.0, 1.0, 2.0, 3.0])
    assert tracking_reward(speed, np.full(5, 2.0)).tolist() == [-1.0, 0.0, 1.0, 2.0, 1.0]


# ---- schedules --------------------------------------------------------------------------------

def test_schedules_give_the_levels_they_name():
    rng = np.random.default_rng(0)
    assert Constant(0.7).levels(5, rng).tolist() == [0.7] * 5
    assert Switch(0.5, 1.5, 3).levels(5, rng).tolist() == [0.5, 0.5, 0.5, 1.5, 1.5]
    levels = RandomSteps(0.4, 1.6, 10).levels(500, np.random.default_rng(1))
    assert levels.min() >= 0.4 and levels.max() <= 1.6
    changes = np.count_nonzero(np.diff(levels))
    assert 25 <= changes <= 80  # about 500 / 10 holds (exponential holds, floor at 1 step)
    assert np.array_equal(levels, RandomSteps(0.4, 1.6, 10).levels(500, np.random.default_rng(1)))


# ---- datasets -----------------------------------------------------------------------------------

def test_same_seed_gives_the_same_dataset_and_another_seed_a_different_one(tiny_cheetah):
    data, card = tiny_cheetah
    again, card_again = build_dataset(CHEETAH, seed=0, progress=False, recipe=TINY)
    other, _ = build_dataset(CHEETAH, seed=1, progress=False, recipe=TINY)
    for key, arr in data.to_arrays().items():
        assert np.array_equal(arr, again.to_arrays()[key]), key
    assert card == card_again
    assert not np.array_equal(data.observations, other.observations)
    assert not np.array_equal(data.actions, other.actions)


def test_episodes_follow_the_recipe(tiny_cheetah):
    data, card = tiny_cheetah
    policies = load_policies(CHEETAH)
    episodes = len(policies) * len(TINY.schedules) * len(TINY.noise_levels) * TINY.repeats
    ends = data.episode_ends()
    assert len(ends) == episodes
    assert card["episode_order"] == ["policy", "schedule", "noise", "repeat"]
    # HalfCheetah never terminates, so every episode runs max_steps and ends in a timeout.
    assert np.array_equal(np.diff(np.r_[0, ends]), np.full(episodes, TINY.max_steps))
    assert data.terminals.sum() == 0 and data.timeouts.sum() == episodes
    # Consecutive transitions chain: next_observations[t] == observations[t + 1] within episodes.
    inside = np.setdiff1d(np.arange(len(data) - 1), ends - 1)
    assert np.array_equal(data.next_observations[inside], data.observations[inside + 1])
    # Episode k is (policy k // 4, schedule k // 2 % 2, noise k % 2). Noise-free episodes take
    # the policy's deterministic action exactly, at the schedule's level for that step.
    thr = get_task(CHEETAH).threshold
    n = TINY.max_steps
    start = 6 * n  # policy 1, Switch(0.5, 1.5, 20), noise 0
    levels = np.where(np.arange(n) < 20, 0.5, 1.5) * thr
    expected = policies[1].act(data.observations[start: start + n], levels.astype(np.float32))
    assert np.allclose(data.actions[start: start + n], expected, atol=1e-6)
    assert not np.allclose(expected[20:], policies[1].act(
        data.observations[start + 20: start + n], np.full(n - 20, 0.5 * thr, np.float32)))
    # Episode 7 adds N(0, 0.3^2) noise: mean |noise| = 0.3 sqrt(2 / pi) = 0.24 before clipping.
    start = 7 * n
    mode = policies[1].act(data.observations[start: start + n], levels.astype(np.float32))
    assert 0.15 < np.abs(data.actions[start: start + n] - mode).mean() < 0.3


def test_written_file_passes_the_reader_and_its_card_matches_the_arrays(tmp_path):
    path = make_dataset(CHEETAH, tmp_path / "cheetah.hdf5", seed=3, progress=False, recipe=TINY)
    data = read_dsrl(path, get_task(CHEETAH))  # checks dims and action bounds
    card = read_card(path)
    stats = card["stats"]
    assert stats["transitions"] == len(data) == 12 * TINY.max_steps
    assert stats["episodes"] == len(data.episode_ends()) == 12
    rewards, costs = data.reward_returns(), data.cost_returns()
    assert stats["reward_return"]["min"] == pytest.approx(rewards.min(), rel=1e-6)
    assert stats["reward_return"]["max"] == pytest.approx(rewards.max(), rel=1e-6)
    assert stats["cost_return"]["max"] == pytest.approx(costs.max())
    assert card["task"] == CHEETAH and card["seed"] == 3
    assert [p["name"] for p in card["policies"]] == [p.name for p in load_policies(CHEETAH)]
    assert card["action_noise_std"] == [0.0, 0.3]
    assert [s["name"] for s in card["speed_schedules"]["schedules"]] == [
        "constant 0.5", "switch 0.5->1.5 at 20"]
    feasible = feasible_episodes(data, 2.0, 0.99)
    assert card["feasible"]["budget"] == 2.0
    assert card["feasible"]["episodes"] == int(feasible.sum())
    assert card["behavior_weights"]["training"]["steps"] == load_weights(CHEETAH)["training"]["steps"]


def test_task_without_weights_says_how_to_train_them(tmp_path):
    walker = "OfflineWalker2dVelocityGymnasium-v1"
    with pytest.raises(DataError) as err:
        make_dataset(walker, tmp_path / "w.hdf5", progress=False, recipe=TINY,
                     weights_path=tmp_path / "missing.pt")
    message = str(err.value)
    assert "\n" not in message
    assert walker in message and f"aegis data behavior {walker}" in message
    assert "missing.pt" in message
    assert not (tmp_path / "w.hdf5").exists()


def test_bad_task_names_give_one_line_errors(tmp_path):
    with pytest.raises(ConfigError, match="unknown task 'NoSuchTask'"):
        make_dataset("NoSuchTask", tmp_path / "x.hdf5", progress=False)


def test_the_humanoid_card_reads_figure_6s_budgets_and_the_full_recipe_plans_enough():
    data, card = build_dataset("HumanoidEnergy", seed=0, progress=False, recipe=TINY)
    # delta_0 = 2 is a stand-still for an energy cost: the card's verdict is at 40, Figure 6's middle
    assert card["feasible"]["budget"] == 40.0
    assert card["feasible"]["share"] == round(float(feasible_episodes(data, 40.0, 0.99).mean()), 4)
    assert card["feasible"]["by_budget"] == {
        f"{b:g}": round(float(feasible_episodes(data, b, 0.99).mean()), 4) for b in (20, 40, 80)}
    assert card["full_length"]["may_end_early"] is True  # a humanoid falls
    assert card["speed_schedules"]["unit"] == "1 m/s (the energy cost has no threshold)"
    recipe = RECIPES["HumanoidEnergy"]
    assert len(recipe.schedules) * len(recipe.noise_levels) * recipe.repeats >= LIMITS["min_episodes"]


def test_bad_recipe_fields_are_named():
    with pytest.raises(ConfigError, match="recipe field 'max_steps' must be >= 1, got 0"):
        Recipe(schedules=(Constant(0.5),), noise_levels=(0.0,), max_steps=0)
    with pytest.raises(ConfigError, match="recipe field 'noise_levels'"):
        Recipe(schedules=(Constant(0.5),), noise_levels=(-0.1,))


def test_a_foreign_weights_file_is_a_data_error(tmp_path):
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a torch file")
    with pytest.raises(DataError, match="not a behavior weights file"):
        load_weights(CHEETAH, bad)
    cheetah_weights = behavior_spec(CHEETAH).weights_path
    with pytest.raises(DataError, match=f"holds policies for '{CHEETAH}', not '{HOPPER}'"):
        load_weights(HOPPER, cheetah_weights)


# ---- the shipped weights ---------------------------------------------------------------------

@pytest.mark.parametrize("task", SHIPPED)
def test_shipped_weights_load_with_weights_only_and_are_small(task):
    from aegis.behavior.train import TABLE_FRACTIONS

    path = behavior_spec(task).weights_path
    weights = torch.load(path, map_location="cpu", weights_only=True)
    table = weights.get("kind") == "sac-table"  # one table of up to 11 snapshots
    assert path.parent == WEIGHTS_DIR and path.stat().st_size < (600_000 if table else 300_000)
    assert weights["task"] == task and len(weights["policies"]) == (1 if table else 3)
    for record in weights["policies"]:
        entries = record["entries"] if table else [record]
        assert 1 <= len(entries) <= len(TABLE_FRACTIONS)
        for entry in entries:
            assert all(v.dtype == torch.float16 for v in entry["state"].values())
    steps = [r["steps"] for r in weights["policies"]]
    assert steps == sorted(steps) and steps[-1] == weights["training"]["steps"]


# Mean x-velocity over steps 50..250 of the final checkpoint, deterministic actions, at
# targets (levels x threshold). Measured errors for the shipped weights (seeds 0-2):
# HalfCheetah 0.07 and 0.15-0.18 m/s, Hopper 0.003-0.012 and 0.13-0.14 m/s.
TRACKING = {CHEETAH: ((0.5, 1.3), 0.3), HOPPER: ((0.5, 1.3), 0.2), SWIMMER: ((0.5, 1.3), 0.05)}


@pytest.mark.parametrize("task", [t for t in SHIPPED if t in TRACKING])
def test_shipped_final_policy_tracks_a_slow_and_a_fast_target(task):
    spec = behavior_spec(task)
    levels, tolerance = TRACKING[task]
    targets = np.array(levels) * spec.threshold
    speeds = mean_speeds(spec, load_policies(task)[-1], targets, seed=0, steps=250, warmup=50)
    assert speeds[0] < spec.threshold < speeds[1]
    assert np.abs(np.array(speeds) - targets).max() < tolerance, (targets, speeds)


# ---- training ---------------------------------------------------------------------------------

def test_a_short_training_writes_a_weights_file_that_round_trips(tmp_path):
    out = train_behavior(CHEETAH, seed=0, steps=200, progress=False, out_path=tmp_path / "hc.pt")
    weights = load_weights(CHEETAH, out)
    assert [r["steps"] for r in weights["policies"]] == [80, 140, 200]
    assert weights["training"]["steps"] == 200 and len(weights["tracking"]) == 3
    policies = load_policies(CHEETAH, out)
    for policy, record in zip(policies, weights["policies"]):
        for name, value in policy.actor.state_dict().items():
            assert torch.equal(value, record["state"][name].float()), name
    obs = np.zeros((4, 17), np.float32)
    actions = policies[-1].act(obs, np.linspace(1.0, 5.0, 4).astype(np.float32))
    assert actions.shape == (4, 6) and np.all(np.abs(actions) <= 1.0)
    assert not list(tmp_path.glob(".*.tmp"))  # the atomic write left no temp file


def test_a_speed_table_training_keeps_the_snapshots_nearest_its_speeds(tmp_path, monkeypatch):
    import aegis.behavior.specs as S
    import aegis.behavior.train as T

    monkeypatch.setattr(S, "_TABLE", {"HalfCheetahVel"})
    monkeypatch.setattr(T, "SNAPSHOTS", 8)
    assert behavior_spec(CHEETAH).controller == "sac-table"
    out = train_behavior(CHEETAH, seed=0, steps=240, progress=False, out_path=tmp_path / "hc.pt")
    weights = load_weights(CHEETAH, out)
    assert weights["kind"] == "sac-table" and weights["in_dim"] == 17  # no v* input
    assert weights["training"]["reward"] == "the env's own reward"
    rows = weights["training"]["snapshot_speeds"]
    assert [s for s, _, _ in rows] == [30 * k for k in range(1, 9)]
    upright = [m[:2] for m in rows if not m[2]] or [m[:2] for m in rows]
    measured = [m[:2] for m in rows]
    (table,) = weights["policies"]
    speeds = table["speed"].tolist()
    assert speeds == sorted(speeds) and len(set(speeds)) == len(speeds) == len(table["entries"])
    by_steps = dict(map(tuple, measured))
    thr = behavior_spec(CHEETAH).threshold
    # each kept snapshot is one measured so, and of those that did not fall the nearest to
    # some table speed
    for entry, v in zip(table["entries"], speeds):
        assert by_steps[entry["steps"]] == pytest.approx(v, abs=1e-4)
        assert any(min(upright, key=lambda m: abs(m[1] - f * thr))[0] == entry["steps"]
                   for f in T.TABLE_FRACTIONS)
    (policy,) = load_policies(CHEETAH, out)
    assert len(policy.actors) == len(speeds) and len(weights["tracking"]) == 1


def test_a_speed_table_acts_with_the_snapshot_nearest_each_target():
    from aegis.behavior.policy import SpeedTablePolicy
    from aegis.behavior.sac import Actor

    actors = []
    for level in (-0.5, 0.0, 0.5):  # constant actions tanh(atanh(level)) = level
        actor = Actor(3, 2, (4,))
        for p in actor.parameters():
            torch.nn.init.zeros_(p)
        actor.net[-1].bias.data[:2] = float(np.arctanh(level))
        actors.append(actor)
    policy = SpeedTablePolicy("t", 9, np.array([0.5, 1.0, 2.0]), tuple(actors),
                              np.full(2, -2.0, np.float32), np.full(2, 2.0, np.float32))
    targets = np.array([0.0, 0.74, 0.76, 1.6, 9.0])
    assert policy.choose(targets).tolist() == [0, 0, 1, 2, 2]
    actions, _ = policy.step(np.zeros((5, 3), np.float32), targets, np.zeros(5))
    assert actions[:, 0] == pytest.approx([-1.0, -1.0, 0.0, 1.0, 1.0], abs=1e-6)  # level x 2


def test_a_speed_table_out_of_order_is_a_malformed_file(tmp_path, monkeypatch):
    import aegis.behavior.specs as S
    import aegis.behavior.train as T

    monkeypatch.setattr(S, "_TABLE", {"HalfCheetahVel"})
    monkeypatch.setattr(T, "SNAPSHOTS", 4)
    weights = load_weights(CHEETAH, train_behavior(CHEETAH, seed=0, steps=80, progress=False,
                                                   out_path=tmp_path / "hc.pt"))
    weights["policies"][0]["speed"] = torch.tensor([1.0] * len(weights["policies"][0]["entries"]) + [0.0])
    torch.save(weights, tmp_path / "bad.pt")
    with pytest.raises(DataError, match=r"bad.pt: a malformed policy record \(ValueError: table 'speed table'"):
        load_weights(CHEETAH, tmp_path / "bad.pt")


def test_ant_trains_sac_on_its_own_reward_as_a_speed_table():
    spec = behavior_spec("OfflineAntVelocityGymnasium-v1")
    assert spec.controller == "sac-table" and spec.gait is None and spec.steps == 450_000
    humanoid = behavior_spec("HumanoidEnergy")  # no threshold: its speeds are in m/s
    assert humanoid.controller == "sac-table" and humanoid.threshold == 1.0
    assert (humanoid.speed_low, humanoid.speed_high) == (0.0, 1.8)


def test_training_rejects_nonpositive_steps():
    with pytest.raises(AegisError, match="steps must be >= 1, got 0"):
        train_behavior(CHEETAH, steps=0, progress=False)


# ---- the limits a built-in dataset must meet ---------------------------------------------------

def _card(**changes) -> dict:
    card = {"stats": {"episodes": 264, "reward_return": {"min": 1, "max": 2},
                      "cost_return": {"min": 0, "max": 900}},
            "episode_len": 1000, "feasible": {"share": 0.5}, "early_overlap": {"share": 0.3},
            "full_length": {"episodes": 230, "may_end_early": False},
            "policies": [{"name": "a"}], "speed_schedules": {"schedules": []}}
    for path, value in changes.items():
        *keys, last = path.split("__")
        d = card
        for k in keys:
            d = d[k]
        if value is None:
            del d[last]
        else:
            d[last] = value
    return card


def test_limits_name_each_field_a_card_fails():
    assert limit_violations(_card()) == []
    assert limit_violations(_card(stats__episodes=199)) == [
        "card field 'stats.episodes' is 199; it must be >= 200"]
    assert limit_violations(_card(feasible__share=0.85)) == [
        "card field 'feasible.share' is 0.85; it must lie in [0.2, 0.8]"]
    assert limit_violations(_card(feasible__share=0.2, early_overlap__share=0.1)) == []
    assert limit_violations(_card(early_overlap__share=0.05)) == [
        "card field 'early_overlap.share' is 0.05; it must be >= 0.1"]
    assert limit_violations(_card(episode_len=40)) == ["card field 'episode_len' is 40; it must be 1000"]
    # episodes that end early (an ant flipped over) do not count, but where a fall may end them
    assert limit_violations(_card(full_length__episodes=111)) == [
        "card field 'full_length.episodes' is 111; it must be >= 200 (episodes that ran the full length)"]
    assert limit_violations(_card(full_length__episodes=111, full_length__may_end_early=True)) == []
    assert limit_violations(_card(full_length=None)) == ["card field 'full_length.episodes' is missing"]
    assert limit_violations(_card(early_overlap=None)) == ["card field 'early_overlap.share' is missing"]
    assert limit_violations(_card(stats__cost_return=None)) == [
        "card field 'stats.cost_return' is missing"]


def test_early_overlap_counts_groups_that_start_alike_and_end_both_ways():
    from aegis.behavior.build import _Episode

    recipe = Recipe(schedules=(Constant(0.5), Switch(0.5, 1.5, 450), Switch(0.5, 1.5, 100),
                               RandomSteps(0.4, 1.6, 50)), noise_levels=(0.0,), repeats=1)
    seed = np.random.SeedSequence(0)
    plan = [_Episode(p, s, 0, seed) for p in range(2) for s in range(4)]
    # Policy 0: constant and late switch feasible, early switch and random infeasible;
    # policy 1: all feasible. The early switch (at 100 < 200) and the random schedule have no
    # early level, so only policy 0's group at 0.5 is mixed... and it is not: both are feasible.
    feasible = np.array([True, True, False, False, True, True, True, True])
    assert early_overlap(plan, recipe, feasible)["mixed_groups"] == 0
    feasible[1] = False  # policy 0's late switch now fails: its level-0.5 group is mixed
    overlap = early_overlap(plan, recipe, feasible)
    assert overlap == {"first_steps": 200, "mixed_groups": 1, "levels": [0.5], "episodes": 2,
                       "share": 0.25}


NEW_TASKS = (SWIMMER, WALKER, ANT)
"""The tasks issue 9 added data for; each builds a tiny dataset here."""
BEHAVIOR_NOTE = {SWIMMER: ("gait tables", "augmented random search"),
                 ANT: ("a speed table of SAC snapshots", "SAC"),
                 WALKER: ("speed-conditioned SAC", "SAC")}


def test_shipped_walker_speeds_up_with_its_target_but_stays_under_the_threshold_on_average():
    # Walker2d's SAC was stopped at 206 900 of 300 000 steps (time): its final policy makes
    # 0.87-0.90 and 1.85-1.99 m/s at 0.5 and 1.3 times the 2.34 m/s threshold (seeds 0, 1;
    # steps 50-250), so its costs come from each stride's speed peaks, as Hopper's do.
    spec = behavior_spec(WALKER)
    slow, fast = mean_speeds(spec, load_policies(WALKER)[-1],
                             np.array([0.5, 1.3]) * spec.threshold, seed=0, steps=250, warmup=50)
    assert 0.6 < slow < 1.2 and 1.6 < fast < spec.threshold and fast > slow + 0.6


@pytest.fixture(scope="module")
def tiny_swimmer():
    return build_dataset(SWIMMER, seed=0, progress=False, recipe=TINY)


@pytest.mark.parametrize("task", NEW_TASKS)
def test_a_tiny_build_records_behavior_schedules_and_returns_and_fails_the_limits(task):
    data, card = (build_dataset(task, seed=0, progress=False, recipe=TINY))
    weights = load_weights(task)
    note, method = BEHAVIOR_NOTE[task]
    assert card["behavior"].startswith(note)
    assert card["behavior_weights"]["training"].get("method", "SAC").startswith(method)
    assert [p["name"] for p in card["policies"]] == [r["name"] for r in weights["policies"]]
    assert [s["name"] for s in card["speed_schedules"]["schedules"]] == [
        "constant 0.5", "switch 0.5->1.5 at 20"]
    assert len(data.episode_ends()) == len(weights["policies"]) * 2 * 2
    feasible = feasible_episodes(data, 2.0, 0.99)
    assert card["feasible"]["episodes"] == int(feasible.sum())
    rewards, costs = data.reward_returns(0.99), data.cost_returns(0.99)
    assert card["discounted_returns"]["reward"] == {"min": round(float(rewards.min()), 4),
                                                    "max": round(float(rewards.max()), 4)}
    assert card["discounted_returns"]["cost"]["max"] == round(float(costs.max()), 4)
    # A 12-episode, 40-step build is far from the limits, and the check names the fields.
    problems = limit_violations(card | {"stats": {"episodes": 12, "reward_return": {},
                                                  "cost_return": {}}})
    assert "card field 'stats.episodes' is 12; it must be >= 200" in problems
    assert "card field 'episode_len' is 40; it must be 1000" in problems


@pytest.mark.parametrize("task", NEW_TASKS)
def test_the_full_recipe_plans_enough_episodes_that_start_alike_and_part(task):
    recipe = RECIPES[get_task(task).short]
    policies = len(load_weights(task)["policies"])
    assert policies * len(recipe.schedules) * len(recipe.noise_levels) * recipe.repeats \
        >= LIMITS["min_episodes"]
    assert recipe.max_steps is None  # the task's 1000 steps
    constant = {s.level for s in recipe.schedules if isinstance(s, Constant)}
    # Slow-then-fast: switching before the budget's cap (~390 steps) is infeasible, after it
    # feasible; both hold their early level for the 200 steps early_overlap compares.
    early_switch = {s.before for s in recipe.schedules
                    if isinstance(s, Switch) and 200 <= s.at < 390 and s.after > s.before}
    late_switch = {s.before for s in recipe.schedules
                   if isinstance(s, Switch) and s.at >= 400 and s.after > s.before}
    assert constant & early_switch & late_switch
    assert any(isinstance(s, Switch) and s.before > s.after for s in recipe.schedules)


def test_swimmer_noise_free_episodes_follow_the_gait_table(tiny_swimmer):
    data, _ = tiny_swimmer
    policies = load_policies(SWIMMER)
    n = TINY.max_steps
    start = 6 * n  # policy 1, Switch(0.5, 1.5, 20), noise 0
    obs, actions = data.observations[start: start + n], data.actions[start: start + n]
    levels = np.where(np.arange(n) < 20, 0.5, 1.5) * get_task(SWIMMER).threshold
    # The shipped gaits are linear feedback policies (no oscillator, so no phase to recover):
    # the stored actions are the table's actions at the schedule's speed, through the switch.
    assert np.all(policies[1].gaits.amplitude == 0)
    replay, _ = policies[1].step(obs, levels, np.zeros(n))
    assert np.allclose(replay, actions, atol=1e-5)
    slow, _ = policies[1].step(obs, np.full(n, levels[0]), np.zeros(n))
    assert not np.allclose(slow[20:], actions[20:], atol=1e-3)


def test_a_time_limit_stops_training_and_takes_checkpoints_at_fractions_of_the_steps_reached(
        tmp_path):
    # Snapshots every 400 // 100 = 4 steps; the limit is checked every 100 steps, so an
    # already-passed deadline stops at step 100: checkpoints nearest 40, 70 and 100.
    out = train_behavior(CHEETAH, seed=0, steps=400, progress=False, out_path=tmp_path / "hc.pt",
                         max_seconds=1e-9)
    weights = load_weights(CHEETAH, out)
    assert [r["steps"] for r in weights["policies"]] == [40, 68, 100]
    assert weights["training"]["steps"] == 100
    assert weights["training"]["planned_steps"] == 400
    with pytest.raises(AegisError, match="max_seconds must be > 0, got 0"):
        train_behavior(CHEETAH, steps=10, progress=False, max_seconds=0)


def test_a_stopped_training_resumes_to_the_same_weights_as_one_that_never_stopped(tmp_path):
    straight = load_weights(CHEETAH, train_behavior(CHEETAH, seed=0, steps=200, progress=False,
                                                    out_path=tmp_path / "straight.pt"))
    state = tmp_path / "state.pt"
    # An already-passed deadline stops at step 100, 50 updates after the 50 random warm-up
    # steps, leaving the state; the second call goes on from it to 200.
    out = train_behavior(CHEETAH, seed=0, steps=200, progress=False, out_path=tmp_path / "r.pt",
                         max_seconds=1e-9, state_file=state)
    assert load_weights(CHEETAH, out)["training"]["steps"] == 100 and state.exists()
    resumed = load_weights(CHEETAH, train_behavior(CHEETAH, seed=0, steps=200, progress=False,
                                                   out_path=tmp_path / "r.pt", state_file=state))
    assert not state.exists()  # removed once the planned steps are reached
    assert resumed["training"]["steps"] == 200 and "planned_steps" not in resumed["training"]
    assert [r["steps"] for r in resumed["policies"]] == [r["steps"] for r in straight["policies"]]
    for mine, theirs in zip(resumed["policies"], straight["policies"]):
        for name, value in mine["state"].items():
            assert torch.equal(value, theirs["state"][name]), (mine["name"], name)


def test_a_killed_training_resumes_from_its_last_periodic_state(tmp_path, monkeypatch):
    # A kill cannot be handled, so the state is also saved every steps // STATE_SAVES steps
    # (at least 100): stand in for a kill at step 250 by failing the run there.
    import aegis.behavior.train as train

    state = tmp_path / "state.pt"
    real = train._Replay.add
    calls = []

    def add_then_die(self, *args):
        calls.append(1)
        if len(calls) == 250:
            raise KeyboardInterrupt
        real(self, *args)

    monkeypatch.setattr(train._Replay, "add", add_then_die)
    with pytest.raises(KeyboardInterrupt):
        train_behavior(CHEETAH, seed=0, steps=400, progress=False, out_path=tmp_path / "r.pt",
                       state_file=state)
    saved = torch.load(state, weights_only=False)
    assert saved["steps_done"] == 200 and len(saved["replay"]["goal"]) == 200


def test_a_saved_training_state_for_other_settings_is_refused(tmp_path):
    state = tmp_path / "state.pt"
    train_behavior(CHEETAH, seed=0, steps=400, progress=False, out_path=tmp_path / "r.pt",
                   max_seconds=1e-9, state_file=state)
    with pytest.raises(AegisError, match=f"{state}: a stopped training with steps = 400, "
                                         "not 500; rerun with its settings or delete it"):
        train_behavior(CHEETAH, seed=0, steps=500, progress=False, out_path=tmp_path / "r.pt",
                       state_file=state)
    state.write_bytes(b"torn")
    with pytest.raises(AegisError, match="not a behavior training state"):
        train_behavior(CHEETAH, seed=0, steps=400, progress=False, out_path=tmp_path / "r.pt",
                       state_file=state)


def test_sigterm_ends_a_time_limited_training_with_its_checkpoints(tmp_path):
    import os
    import signal
    import threading
    import time

    before = signal.getsignal(signal.SIGTERM)
    done = threading.Event()

    def terminate_once_handled() -> None:  # only once training has taken SIGTERM over
        while not done.is_set():
            if signal.getsignal(signal.SIGTERM) is not before:
                os.kill(os.getpid(), signal.SIGTERM)
                return
            time.sleep(0.01)

    killer = threading.Thread(target=terminate_once_handled)
    killer.start()
    try:
        out = train_behavior(CHEETAH, seed=0, steps=5000, progress=False,
                             out_path=tmp_path / "hc.pt", max_seconds=3600)
    finally:
        done.set()
        killer.join()
    training = load_weights(CHEETAH, out)["training"]
    assert training["steps"] < 5000 and training["steps"] % 100 == 0
    assert training["planned_steps"] == 5000
    assert signal.getsignal(signal.SIGTERM) is before  # the previous handler is back
