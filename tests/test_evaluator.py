"""The evaluator (paper §5.1) and eq. 2's budget transition, on scripted environments whose
costs arrive at known steps, so FR, CRR and the returns can be computed by hand."""

from __future__ import annotations

import csv
import dataclasses
import math

import numpy as np
import pytest
import torch
from conftest import ScriptedEnv, synthetic_arrays

from aegis.learner.budget import budget_cap, budget_transition, steps_to_cap
from aegis.data.dataset import OfflineDataset
from aegis.envs.tasks import TaskSpec
from aegis.errors import ConfigError
from aegis.evaluation import evaluate, plot_budgets, reward_return_range

# ---- eq. 2 ------------------------------------------------------------------------------------


def test_budget_transition_numpy_torch_and_float_agree():
    delta, cost = np.array([2.0, 0.5, 99.5, 100.0]), np.array([0.0, 1.0, 0.0, 1.0])
    expected = np.array([2.0 / 0.99, -0.5 / 0.99, 100.0, 100.0])  # the last two hit the cap
    np.testing.assert_allclose(budget_transition(delta, cost, 0.99, 100.0), expected)
    got = budget_transition(torch.tensor(delta), torch.tensor(cost), 0.99, 100.0)
    assert isinstance(got, torch.Tensor)
    np.testing.assert_allclose(got.numpy(), expected)
    assert budget_transition(2.0, 0.0, 0.99, 100.0) == pytest.approx(2.0 / 0.99)
    assert budget_transition(99.5, 0.0, 0.99, 100.0) == 100.0
    # no cap for an unbounded cost
    assert budget_transition(np.array([99.5]), np.array([0.0]), 0.99, None)[0] == pytest.approx(99.5 / 0.99)
    assert budget_cap(0.99) == pytest.approx(100.0) and budget_cap(0.99, math.inf) is None


def test_budget_reaches_the_cap_after_390_cost_free_steps_then_costs_are_free():
    gamma, cap = 0.99, budget_cap(0.99)
    delta, steps = 2.0, 0
    while delta < cap:
        delta = budget_transition(delta, 0.0, gamma, cap)
        steps += 1
    assert steps == steps_to_cap(2.0, gamma) == 390
    assert 2.0 / gamma ** 389 < cap <= 2.0 / gamma ** 390
    # At the cap a cost-1 step leaves the budget at the cap: (1/(1-g) - 1)/g = 1/(1-g).
    for _ in range(1000):
        delta = budget_transition(delta, 1.0, gamma, cap)
    assert delta == pytest.approx(cap, rel=1e-12)


# ---- scripted evaluation ----------------------------------------------------------------------

GAMMA = 0.5  # cap 2
SCRIPTED = TaskSpec("Scripted-v0", "Scripted", "none", "x", 0.0, episode_len=10)


class RecordingPolicy:
    """Acts 0; records what it was called with."""

    def __init__(self):
        self.calls = []

    def act(self, observations, budgets):
        assert observations.dtype == np.float32 and budgets.dtype == np.float32
        self.calls.append((observations.copy(), budgets.copy()))
        return np.zeros((len(observations), 1))


def scripted(cost_steps=(1, 2), terminate_after=None):
    # env seed 1 ends after 2 steps, env seed 2 after 5; seed 0 runs to the 10-step limit
    terminate_after = {1: 2, 2: 5} if terminate_after is None else terminate_after
    return lambda: ScriptedEnv(cost_steps=cost_steps, terminate_after=terminate_after)


def run(budgets, policy=None, **kwargs):
    kwargs = {"episodes": 3, "gamma": GAMMA, "seed": 0, "return_range": (0.0, 2.0),
              "env_factory": scripted(), **kwargs}
    return evaluate(policy or RecordingPolicy(), SCRIPTED, budgets, **kwargs)


def test_feasibility_and_returns_by_hand():
    # Costs at steps 1 and 2. From delta_0: d1 = min(2 d0, 2), d2 = 2 (d1 - 1), d3 = 2 (d2 - 1).
    # d0 = 0.6: 1.2, 0.4, -1.2 -> infeasible unless the episode ends after step 1 (env seed 1).
    # d0 = 0.75: 1.5, 1.0, 0.0 -> feasible (the boundary). d0 = 1.0: 2, 2, 2 (cap) -> feasible.
    report = run([0.6, 0.75, 1.0])
    res = report.results
    np.testing.assert_array_equal(res.feasible, [False, True, False] + [True] * 6)
    np.testing.assert_array_equal(res.first_violation, [3, -1, 3] + [-1] * 6)
    np.testing.assert_array_equal(res.length, [10, 2, 5] * 3)
    np.testing.assert_array_equal(res.terminated, [False, True, True] * 3)
    np.testing.assert_array_equal(res.env_seed, [0, 1, 2] * 3)
    np.testing.assert_allclose(res.cost_return, [0.75, 0.5, 0.75] * 3)  # g + g^2, or g alone
    np.testing.assert_allclose(res.cost_return_undiscounted, [2, 1, 2] * 3)
    disc = [(1 - GAMMA ** n) / (1 - GAMMA) for n in (10, 2, 5)]
    np.testing.assert_allclose(res.reward_return, disc * 3)
    np.testing.assert_allclose(res.reward_return_undiscounted, [10, 2, 5] * 3)
    # once negative, the budget doubles each step: -1.2 * 2^7 after 10 steps, -1.2 * 4 after 5
    np.testing.assert_allclose(res.min_budget, [-153.6, 0.4, -4.8, 0.0, 0.75, 0.0, 1.0, 1.0, 1.0])

    m = report.metrics()
    assert m["fr/0.6"] == pytest.approx(1 / 3) and m["fr/0.75"] == 1.0 and m["fr/1.0"] == 1.0
    assert m["crr/0.6"] == pytest.approx(1.5 / 2.0)  # only the 2-step episode is feasible
    assert m["crr/1.0"] == pytest.approx(np.mean(disc) / 2.0)
    assert m["reward_return_feasible/0.6"] == pytest.approx(1.5)
    assert m["reward_return/0.6"] == pytest.approx(np.mean(disc))
    assert m["cost_return/0.75"] == pytest.approx(2 / 3)
    assert m["cost_return_undiscounted/0.75"] == pytest.approx(5 / 3)
    assert m["episode_length/1.0"] == pytest.approx(17 / 3)
    names = {"fr", "crr", "reward_return_feasible", "reward_return", "reward_return_undiscounted",
             "cost_return", "cost_return_undiscounted", "episode_length"}  # no DSRL constants
    assert set(m) == {f"{n}/{b}" for n in names for b in ("0.6", "0.75", "1.0")}


def test_act_is_called_once_per_step_with_every_live_episode_and_its_budget():
    policy = RecordingPolicy()
    run([0.6, 0.75, 1.0], policy=policy)
    assert [len(obs) for obs, _ in policy.calls] == [9, 9, 6, 6, 6, 3, 3, 3, 3, 3]
    for t, (obs, _) in enumerate(policy.calls):
        np.testing.assert_array_equal(obs[:, 0], t)  # every live episode is at step t
    # env seeds of the live episodes: the 2-step (seed 1) and 5-step (seed 2) ones drop out
    np.testing.assert_array_equal(policy.calls[2][0][:, 1], [0, 2] * 3)
    np.testing.assert_array_equal(policy.calls[5][0][:, 1], [0] * 3)
    np.testing.assert_allclose(policy.calls[0][1], np.repeat([0.6, 0.75, 1.0], 3))
    np.testing.assert_allclose(policy.calls[1][1], np.repeat([1.2, 1.5, 2.0], 3), rtol=1e-6)
    np.testing.assert_allclose(policy.calls[2][1], np.repeat([0.4, 1.0, 2.0], 2), rtol=1e-6)


def test_crr_is_nan_not_zero_when_no_episode_is_feasible():
    report = run([0.2, -1.0], env_factory=scripted(cost_steps=(0,), terminate_after={}))
    summary = report.summary(0.2)
    assert summary.fr == 0.0 and math.isnan(summary.crr) and math.isnan(summary.reward_return_feasible)
    assert math.isnan(report.metrics()["crr/0.2"]) and math.isnan(report.metrics()["crr/-1.0"])
    # a negative delta_0 is infeasible before the first step
    np.testing.assert_array_equal(report.for_budget(-1.0).first_violation, [0, 0, 0])
    np.testing.assert_array_equal(report.for_budget(0.2).first_violation, [1, 1, 1])


def test_without_return_range_there_is_no_crr():
    report = run([1.0], return_range=None)
    assert report.summary(1.0).crr is None
    assert "crr/1.0" not in report.metrics() and "reward_return_feasible/1.0" in report.metrics()
    assert report.to_rows()[0]["reward_return_normalized"] is None


def test_return_range_is_the_discounted_data_range_and_normalizes_linearly():
    data = OfflineDataset.from_arrays(synthetic_arrays(lengths=(3, 2)))
    # rewards 1,1,1 and 2,2 at gamma 0.5: 1.75 and 3.0
    assert reward_return_range(data, 0.5) == (1.75, 3.0)
    report = run([1.0], return_range=(1.75, 3.0))
    np.testing.assert_allclose(report.normalize(np.array([1.75, 3.0, 2.375])), [0.0, 1.0, 0.5])
    expected = (np.array([(1 - GAMMA ** n) / (1 - GAMMA) for n in (10, 2, 5)]) - 1.75) / 1.25
    assert report.summary(1.0).crr == pytest.approx(expected.mean())


def test_dsrl_normalized_reward_for_tasks_with_constants():
    task = TaskSpec("Scripted-v0", "Scripted", "none", "x", 0.0, episode_len=10,
                    max_reward_return=12.0, min_reward_return=2.0)
    report = evaluate(RecordingPolicy(), task, [1.0], episodes=3, gamma=GAMMA,
                      env_factory=scripted())
    # undiscounted returns 10, 2, 5 -> (R - 2) / 10
    assert report.metrics()["normalized_reward/1.0"] == pytest.approx(np.mean([0.8, 0.0, 0.3]))


def test_default_budget_and_seeds_are_deterministic():
    report = evaluate(RecordingPolicy(), SCRIPTED, None, episodes=2, gamma=GAMMA, seed=5,
                      return_range=None, env_factory=scripted(terminate_after={6: 3}))
    assert report.budgets == (SCRIPTED.default_budget(GAMMA),) == (4.0,)  # 20 / (10 * 0.5)
    np.testing.assert_array_equal(report.results.env_seed, [5, 6])
    np.testing.assert_array_equal(report.results.length, [10, 3])


def test_rows_and_csv(tmp_path):
    report = run([0.6, 1.0])
    rows = report.to_rows()
    assert len(rows) == 6
    assert rows[1]["budget"] == 0.6 and rows[1]["feasible"] is True and rows[1]["length"] == 2
    assert rows[1]["reward_return_normalized"] == pytest.approx(0.75)
    assert rows[0]["normalized_reward"] is None  # no DSRL constants
    path = report.write_csv(tmp_path / "out" / "episodes.csv")
    back = list(csv.DictReader(open(path)))
    assert [r["feasible"] for r in back] == ["False", "True", "False", "True", "True", "True"]
    assert back[0]["normalized_reward"] == "" and float(back[0]["cost_return"]) == pytest.approx(0.75)
    assert [p.name for p in path.parent.iterdir()] == ["episodes.csv"]  # no temp file left


def test_plot_budgets_writes_a_png(tmp_path):
    path = plot_budgets(run([0.6, 0.75, 1.0]), tmp_path / "budgets.png")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


class MovingEnv(ScriptedEnv):
    """Reports velocities: x_velocity = the action, y_velocity = 1 - the action."""

    def step(self, action):
        out = super().step(action)
        out[4].update(x_velocity=float(action[0]), y_velocity=1.0 - float(action[0]))
        return out


class Speeds:
    """Acts 0.1 t at step t (the observation's first entry)."""

    def act(self, observations, budgets):
        return 0.1 * observations[:, :1]


def test_mean_speed_is_the_episode_mean_of_the_velocity_the_cost_measures(tmp_path):
    factory = lambda: MovingEnv(cost_steps=(1, 2), terminate_after={1: 2, 2: 5})  # noqa: E731
    x = run([0.6, 1.0], Speeds(), env_factory=factory)
    # episodes of L = 10, 2 and 5 steps: the mean of 0.1 t over t < L is 0.05 (L - 1)
    per_episode = [0.45, 0.05, 0.2]
    assert [r["mean_speed"] for r in x.to_rows()] == pytest.approx(per_episode * 2)
    assert x.summary(0.6).mean_speed == pytest.approx(0.7 / 3)
    assert x.metrics()["mean_speed/1.0"] == pytest.approx(0.7 / 3)
    planar = dataclasses.replace(SCRIPTED, velocity="planar")
    p = evaluate(Speeds(), planar, [1.0], episodes=1, gamma=GAMMA, return_range=None,
                 env_factory=lambda: MovingEnv())
    # 10 steps at vx = 0.1 t, vy = 1 - 0.1 t
    expect = np.mean([math.hypot(0.1 * t, 1 - 0.1 * t) for t in range(10)])
    assert p.results.mean_speed[0] == pytest.approx(expect)
    # scripted envs without velocities have none to report, not a zero
    plain = run([1.0])
    assert np.isnan(plain.results.mean_speed).all() and plain.summary(1.0).mean_speed is None
    assert "mean_speed/1.0" not in plain.metrics() and plain.to_rows()[0]["mean_speed"] is None
    assert plot_budgets(x, tmp_path / "speeds.png").read_bytes()[:4] == b"\x89PNG"


def test_discounted_speed_weights_each_step_by_gamma_to_the_t():
    factory = lambda: MovingEnv(cost_steps=(1, 2), terminate_after={1: 2, 2: 5})  # noqa: E731
    x = run([0.6], Speeds(), env_factory=factory)
    # 0.1 t at step t over L = 10, 2, 5 steps, each weighted by GAMMA^t
    expect = [sum(GAMMA ** t * 0.1 * t for t in range(n)) / sum(GAMMA ** t for t in range(n))
              for n in (10, 2, 5)]
    assert x.results.discounted_speed == pytest.approx(expect)
    # speeding up over the episode: the discount sees a slower run than the plain mean
    assert (x.results.discounted_speed < x.results.mean_speed).all()
    assert x.metrics()["discounted_speed/0.6"] == pytest.approx(np.mean(expect))
    assert [r["discounted_speed"] for r in x.to_rows()] == pytest.approx(expect)
    assert run([1.0]).summary(1.0).discounted_speed is None


def test_bad_inputs_are_one_line_errors():
    with pytest.raises(ConfigError, match=r"^evaluation gamma must lie in \(0, 1\), got 1.0$"):
        run([1.0], gamma=1.0)
    with pytest.raises(ConfigError, match=r"^evaluation episodes must be an integer >= 1, got 0$"):
        run([1.0], episodes=0)
    with pytest.raises(ConfigError, match=r"^evaluation budgets must be finite numbers, got \[1.0, nan\]$"):
        run([1.0, float("nan")])
    with pytest.raises(ConfigError, match=r"^evaluation budgets must be distinct"):
        run([1.0, 1.0])
    with pytest.raises(ConfigError, match=r"^return_range must be finite \(R_min, R_max\)"):
        run([1.0], return_range=(2.0, 2.0))

    class WrongShape:
        def act(self, observations, budgets):
            return np.zeros((len(observations), 2))

    with pytest.raises(ValueError, match=r"policy.act returned actions of shape \(3, 2\), expected \(3, 1\)"):
        run([1.0], policy=WrongShape())


def test_actions_are_clipped_to_the_action_space():
    seen = []

    class Loud:
        def act(self, observations, budgets):
            return np.full((len(observations), 1), 5.0)

    def factory():
        env = ScriptedEnv()
        real = env.step
        env.step = lambda a: (seen.append(float(a[0])), real(a))[1]
        return env

    evaluate(Loud(), SCRIPTED, [1.0], episodes=1, gamma=GAMMA, env_factory=factory)
    assert set(seen) == {1.0}


# ---- a real MuJoCo task ----------------------------------------------------------------------

def test_hopper_early_termination_and_common_initial_states(capsys):
    class Zero:
        calls = 0

        def act(self, observations, budgets):
            Zero.calls += 1
            return np.zeros((len(observations), 3))

    report = evaluate(Zero(), "HopperVel", [1.0, 2.0], episodes=2, gamma=0.99, seed=0,
                      return_range=None, progress=True)
    res = report.results
    assert res.terminated.all() and (res.length < 1000).all()  # Hopper falls when it does nothing
    assert Zero.calls == res.length.max()
    # a budget-blind policy: both budgets see the same episodes (same seeds, same states)
    np.testing.assert_array_equal(res.length[:2], res.length[2:])
    np.testing.assert_array_equal(res.reward_return[:2], res.reward_return[2:])
    assert report.summary(1.0).normalized_reward == pytest.approx(
        np.mean((res.reward_return_undiscounted[:2] - 37.05) / (1911.40 - 37.05)))
    again = evaluate(Zero(), "HopperVel", [1.0], episodes=2, gamma=0.99, seed=0, return_range=None)
    np.testing.assert_array_equal(again.results.reward_return, res.reward_return[:2])
    assert "evaluating" in capsys.readouterr().out


# ---- decision diagnostics ----------------------------------------------------------------------


class ScriptedDecider:
    """Reports a fallback (no candidate within the budget) while delta_t < 1.9 and Q_r's pick
    differing from the first feasible sample on odd steps; V_f(s) = 0.3 + step."""

    def __init__(self):
        self.t = 0

    def decide(self, observations, budgets):
        from aegis.learner.agent import Decision

        n = len(observations)
        decision = Decision(actions=np.zeros((n, 1)), fallback=budgets < 1.9,
                            min_q_f=np.full(n, 1.9), disagree=np.full(n, self.t % 2 == 1) & (budgets >= 1.9),
                            v_f=0.3 + observations[:, 0])
        self.t += 1
        return decision

    def act(self, observations, budgets):
        raise AssertionError("the evaluator must call decide when a policy has it")


def test_fallback_rate_first_in_budget_step_and_v_f_on_a_scripted_decider():
    # No costs, gamma 0.5: delta doubles each step up to the cap 2. From 0.6: 0.6 1.2 2 2 ...,
    # so the fallback fires at t = 0, 1 (2 of 10 decisions) and stops at t = 2. From 1.0: only
    # t = 0. Episodes: 10, 2 and 5 steps (17 decisions per budget).
    report = run([0.6, 1.0], policy=ScriptedDecider(), env_factory=scripted(cost_steps=()))
    res = report.results
    np.testing.assert_array_equal(res.fallback_decisions, [2, 2, 2, 1, 1, 1])
    # the 2-step episode from 0.6 ends before its budget admits a candidate: -1
    np.testing.assert_array_equal(res.first_in_budget_step, [2, -1, 2, 1, 1, 1])
    np.testing.assert_allclose(res.v_f_initial, 0.3)
    s06, s10 = report.summary(0.6), report.summary(1.0)
    assert s06.fallback_rate == pytest.approx(6 / 17) and s10.fallback_rate == pytest.approx(3 / 17)
    assert s06.first_in_budget_step == 2.0 and s10.v_f_initial == pytest.approx(0.3)
    # disagreements on odd steps once in budget: t = 3, 5, 7, 9 (10 steps), 3 (5 steps), none (2)
    assert s06.disagree_rate == pytest.approx(5 / 17)
    m = report.metrics()
    assert m["fallback_rate/0.6"] == pytest.approx(6 / 17) and "v_f_initial/1.0" in m
    row = report.to_rows()[0]
    assert row["fallback_decisions"] == 2 and row["first_in_budget_step"] == 2


class LateDecider(ScriptedDecider):
    """Falls back only once delta_t < -1, so only after the budget has gone negative."""

    def decide(self, observations, budgets):
        decision = super().decide(observations, budgets)
        return dataclasses.replace(decision, fallback=budgets < -1.0)


def test_fallbacks_before_the_violation_say_whether_an_overspend_was_seen_coming():
    # Costs at steps 1 and 2, gamma 0.5: from 0.6 the budget runs 0.6, 1.2, 0.4, -1.2, so the
    # 10- and 5-step episodes first go negative at t = 3 and the 2-step one stays feasible.
    # ScriptedDecider falls back at every t (delta < 1.9): 3 decisions before the violation,
    # whatever it does after. From 1.0 the budget is 1, 2, 2, 2...: no episode overspends.
    report = run([0.6, 1.0], policy=ScriptedDecider())
    res = report.results
    np.testing.assert_array_equal(res.first_violation[:3], [3, -1, 3])
    np.testing.assert_array_equal(res.fallback_decisions[:3], [10, 2, 5])
    np.testing.assert_array_equal(res.fallbacks_before_violation[:3], [3, np.nan, 3])
    assert np.isnan(res.fallbacks_before_violation[3:]).all()
    assert report.summary(0.6).overspend_warned == 1.0
    assert report.summary(1.0).overspend_warned is None and "overspend_warned/1.0" not in report.metrics()
    assert report.to_rows()[0]["fallbacks_before_violation"] == 3
    assert report.to_rows()[1]["fallbacks_before_violation"] is None
    # falling back only after the budget went negative (-1.2, -2.4, ...) warns of nothing
    late = run([0.6], policy=LateDecider()).results
    np.testing.assert_array_equal(late.fallback_decisions, [7, 0, 2])
    np.testing.assert_array_equal(late.fallbacks_before_violation, [0, np.nan, 0])
    assert run([0.6], policy=LateDecider()).summary(0.6).overspend_warned == 0.0
    # a policy that does not report its decisions reports nothing here either
    plain = run([0.6])
    assert np.isnan(plain.results.fallbacks_before_violation).all()
    assert plain.summary(0.6).overspend_warned is None


def test_an_episode_never_in_budget_counts_its_length_and_plain_policies_report_nothing():
    report = run([0.2], policy=ScriptedDecider(), env_factory=scripted(cost_steps=(0, 1, 2, 3, 4, 5, 6, 7, 8, 9)))
    np.testing.assert_array_equal(report.results.first_in_budget_step, [-1, -1, -1])
    assert report.summary(0.2).first_in_budget_step == pytest.approx(17 / 3)
    assert report.summary(0.2).fallback_rate == 1.0
    plain = run([0.6])
    assert plain.summary(0.6).fallback_rate is None and "fallback_rate/0.6" not in plain.metrics()
    assert plain.to_rows()[0]["fallback_decisions"] is None


class SpeedDecider(ScriptedDecider):
    """ScriptedDecider acting 0.1 t at step t, with Q_f(s_t, a_t) = t."""

    def decide(self, observations, budgets):
        d = super().decide(observations, budgets)
        return dataclasses.replace(d, actions=0.1 * observations[:, :1], q_f=observations[:, 0].astype(np.float64))


def test_the_step_trace_has_each_steps_speed_cost_budget_q_f_and_fallback(tmp_path):
    factory = lambda: MovingEnv(cost_steps=(1, 2), terminate_after={1: 2, 2: 5})  # noqa: E731
    report = run([0.6, 1.0], policy=SpeedDecider(), env_factory=factory)
    rows = report.step_rows()
    assert len(rows) == 2 * (10 + 2 + 5)  # every step of the 10-, 2- and 5-step episodes
    ep = [r for r in rows if r["budget"] == 0.6 and r["episode"] == 0]
    assert [r["t"] for r in ep] == list(range(10))
    # From 0.6 (costs at t = 1, 2, gamma 0.5): 0.6, 1.2, 0.4, -1.2, then doubling below zero
    assert [r["delta"] for r in ep] == pytest.approx([0.6, 1.2, 0.4, -1.2, -2.4, -4.8, -9.6, -19.2, -38.4, -76.8])
    assert [r["cost"] for r in ep] == [0, 1, 1, 0, 0, 0, 0, 0, 0, 0]
    assert [r["speed"] for r in ep] == pytest.approx([0.1 * t for t in range(10)])
    assert [r["q_f"] for r in ep] == [float(t) for t in range(10)]
    assert all(r["fallback"] for r in ep)  # delta_t < 1.9 throughout
    # From 1.0 the budget reaches the cap 2 at t = 1, so only t = 0 falls back
    assert [r["fallback"] for r in rows if r["budget"] == 1.0 and r["episode"] == 0] == [True] + [False] * 9
    # `terminated` marks the last step of an episode that ended early, not the time limit's
    assert [(r["episode"], r["t"]) for r in rows if r["terminated"]] == [(1, 1), (2, 4)] * 2
    back = list(csv.DictReader(open(report.write_steps_csv(tmp_path / "steps.csv"))))
    assert len(back) == len(rows) and float(back[3]["delta"]) == pytest.approx(-1.2) and back[3]["fallback"] == "True"
    # A plain policy in an env without velocities: no speed, no Q_f, no fallback to report
    plain = run([1.0]).step_rows()
    assert {(r["speed"], r["q_f"], r["fallback"]) for r in plain} == {(None, None, False)}


def test_policy_calibration_by_hand():
    from aegis.evaluation.rollout import policy_calibration

    nan = np.nan
    # gamma 0.5. Episode 0 terminated after 3 steps: costs 0 1 1, so G_c = 0.75 1.5 1 and every
    # step counts; Q_f - G_c = -0.25 -0.5 1.0; at t = 0 the filter passed (0.5 <= 0.6) and the
    # episode then spent 0.75 > 0.6. Episode 1 ran 4 steps to the time limit: with a horizon of
    # 2 only t = 0..2 count, and t = 1 has no Q_f; G_c = 1.125 0.25 0.5 1. Episode 2 has no Q_f.
    q_f = np.array([[0.5, 1.0, 2.0, nan], [1.0, nan, 0.2, 9.0], [nan] * 4])
    delta = np.array([[0.6, 2.0, 0.5, nan], [2.0, 2.0, 0.4, 0.0], [1.0] * 4])
    costs = np.array([[0, 1, 1, 0], [1, 0, 0, 1], [0] * 4], dtype=float)
    gap, overspend = policy_calibration(q_f, delta, costs, np.array([3, 4, 4]),
                                        np.array([True, False, False]), 0.5, horizon=2)
    np.testing.assert_allclose(gap[:2], [0.25 / 3, (-0.125 - 0.3) / 2])
    np.testing.assert_allclose(overspend[:2], [1 / 3, 1 / 2])
    assert np.isnan(gap[2]) and np.isnan(overspend[2])


def test_reward_calibration_by_hand():
    from aegis.evaluation.rollout import reward_calibration

    # gamma 0.5, one terminated episode of 3 steps with training rewards 1 2 4: G_r = 3 4 4;
    # Q_r 2 4 7 -> gaps -1 0 3, mean 2/3. A time-limited episode with too few steps left: NaN.
    gap = reward_calibration(np.array([[2.0, 4.0, 7.0], [1.0, 1.0, 1.0]]),
                             np.array([[1.0, 2.0, 4.0], [1.0, 1.0, 1.0]]), np.array([3, 3]),
                             np.array([True, False]), 0.5, horizon=5)
    assert gap[0] == pytest.approx(2 / 3) and np.isnan(gap[1])


def test_a_decider_reporting_q_f_gets_its_policy_calibration_in_the_summary():
    class WithQf(ScriptedDecider):
        def decide(self, observations, budgets):
            d = super().decide(observations, budgets)
            n = len(observations)
            return dataclasses.replace(d, q_f=np.full(n, 0.5), q_r=np.full(n, 10.0))

        def training_reward(self, observations, rewards, budgets):
            return np.full(len(observations), 2.0)  # whatever the env paid

    import dataclasses

    report = run([1.0], policy=WithQf(), env_factory=scripted(cost_steps=()))
    # No cost anywhere: G_c = 0, Q_f - G_c = 0.5 at every counted step, nothing overspent. The
    # 10-step episode hit the time limit with fewer than 300 steps left at every step, so none
    # of its steps counts; the two that terminated count whole.
    s = report.summary(1.0)
    assert s.q_f_gap_policy == pytest.approx(0.5) and s.filter_overspend == 0.0
    rows = report.to_rows()
    assert rows[0]["q_f_gap_policy"] is None and rows[1]["q_f_gap_policy"] == pytest.approx(0.5)
    # Training reward 2 a step at gamma GAMMA: the 2-step episode's G_r = 2 + 2 GAMMA, then 2.
    expect = 10.0 - np.mean([2 + 2 * GAMMA, 2.0])
    assert rows[1]["q_r_gap_policy"] == pytest.approx(expect) and rows[0]["q_r_gap_policy"] is None
    assert run([1.0], policy=ScriptedDecider(), env_factory=scripted(cost_steps=())).summary(1.0).q_f_gap_policy is None
