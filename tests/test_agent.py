"""Diffusion schedule, action selection (appendix D) and the AEGIS / IDQL-Sauté switch."""

import numpy as np
import math

import pytest
import torch

from aegis.learner.agent import AegisAgent, AgentSpec
from aegis.config import make_config
from aegis.learner.diffusion import ddpm_sample, noise_actions, vp_beta_schedule
from aegis.learner.networks import NoiseModel
from aegis.errors import ConfigError
from aegis.learner.selection import select_feasible_highest_reward, select_highest_reward, selection_details

T = torch.tensor


def test_vp_schedule_matches_its_formula():
    s = vp_beta_schedule(5)
    k = np.arange(1, 6)
    alphas = np.exp(-0.1 / 5 - 0.5 * 9.9 * (2 * k - 1) / 25)
    assert s.alphas.numpy() == pytest.approx(alphas, rel=1e-6)
    assert s.alpha_bars.numpy() == pytest.approx(np.cumprod(alphas), rel=1e-5)
    assert (np.diff(s.alpha_bars.numpy()) < 0).all() and s.alpha_bars[-1] < 0.01


def test_noise_actions_is_eq_23s_input():
    s = vp_beta_schedule(5)
    a, eps, k = torch.ones(2, 3), torch.full((2, 3), 2.0), T([1, 5])
    out = noise_actions(a, k, eps, s)
    for row, kk in enumerate([1, 5]):
        abar = s.alpha_bars[kk - 1]
        assert out[row].numpy() == pytest.approx((abar.sqrt() + 2 * (1 - abar).sqrt()).item() * np.ones(3), rel=1e-6)


def test_ddpm_samples_are_clipped_and_seeded():
    torch.manual_seed(0)
    model = NoiseModel(3, 2, hidden=16, blocks=1, time_dim=8).eval()
    obs, code = torch.randn(7, 3), torch.zeros(7, 1)
    a = ddpm_sample(model, obs, code, 2, vp_beta_schedule(5), torch.Generator().manual_seed(1))
    b = ddpm_sample(model, obs, code, 2, vp_beta_schedule(5), torch.Generator().manual_seed(1))
    assert a.shape == (7, 2) and torch.equal(a, b) and a.abs().max() <= 1.0


def test_aegis_selection_prefers_feasible_reward_then_safety():
    q_r = T([[5.0, 9.0, 1.0], [5.0, 9.0, 1.0]])
    q_f = T([[1.0, 3.0, 0.5], [4.0, 6.0, 5.0]])
    delta = T([2.0, 2.0])
    # Row 0: candidates 0 and 2 are feasible; the best reward among them is 0 (not 1).
    # Row 1: none is feasible; take the smallest Q_f.
    assert select_feasible_highest_reward(q_r, q_f, delta).tolist() == [0, 0]
    assert select_feasible_highest_reward(q_r, q_f, T([3.0, 10.0])).tolist() == [1, 1]
    assert select_highest_reward(q_r).tolist() == [1, 1]


def test_selection_details_name_the_fallback_and_q_r_changing_the_first_feasible_sample():
    q_r = T([[5.0, 9.0, 1.0, 7.0], [5.0, 9.0, 1.0, 7.0], [1.0, 2.0, 3.0, 4.0]])
    q_f = T([[1.0, 3.0, 0.5, 0.1], [4.0, 6.0, 5.0, 7.0], [0.0, 9.0, 9.0, 9.0]])
    d = selection_details(q_r, q_f, T([2.0, 2.0, 2.0]))
    # Row 0: feasible 0, 2, 3; Q_r picks 3, not the first feasible (0). Row 1: nothing feasible,
    # smallest Q_f is candidate 0. Row 2: only candidate 0 is feasible, and Q_r picks it.
    assert d.index.tolist() == [3, 0, 0]
    assert d.fallback.tolist() == [False, True, False]
    assert d.disagree.tolist() == [True, False, False]
    assert d.min_q_f.tolist() == pytest.approx([0.1, 4.0, 0.0])


def test_first_feasible_pick_takes_the_policys_first_sample_within_budget():
    q_r = T([[5.0, 9.0, 1.0, 7.0], [5.0, 9.0, 1.0, 7.0], [1.0, 2.0, 3.0, 4.0]])
    q_f = T([[3.0, 1.0, 0.5, 0.1], [4.0, 6.0, 5.0, 7.0], [9.0, 9.0, 0.0, 9.0]])
    d = selection_details(q_r, q_f, T([2.0, 2.0, 2.0]), pick="first_feasible")
    # Row 0: feasible 1, 2, 3: the first is 1 (Q_r would take 1 too: 9 is the highest).
    # Row 1: nothing feasible, the smallest Q_f as with Q_r's pick. Row 2: only 2 is feasible.
    assert d.index.tolist() == [1, 0, 2]
    assert d.disagree.tolist() == [False, False, False]
    q_f = T([[1.0, 3.0, 0.5, 0.1]])
    assert selection_details(q_r[:1], q_f, T([2.0]), pick="first_feasible").index.tolist() == [0]
    assert selection_details(q_r[:1], q_f, T([2.0])).index.tolist() == [3]


def test_weighted_pick_draws_feasible_candidates_in_proportion_to_exp_beta_q_r():
    # Candidates 0, 2, 3 pass the filter, with Q_r chosen so that their weights exp(beta Q_r) at
    # beta = 2 are 1 : 2 : 3; candidate 1 is infeasible, however high its Q_r.
    beta = 2.0
    q_r = T([[0.0, 50.0, math.log(2.0) / beta, math.log(3.0) / beta]]).repeat(60000, 1)
    q_f = T([[1.0, 3.0, 0.5, 0.1]]).repeat(60000, 1)
    g = torch.Generator().manual_seed(0)
    d = selection_details(q_r, q_f, torch.full((60000,), 2.0), pick="weighted", beta=beta, generator=g)
    share = torch.bincount(d.index, minlength=4).double() / 60000
    assert share[1] == 0.0
    assert share.tolist() == pytest.approx([1 / 6, 0.0, 2 / 6, 3 / 6], abs=0.01)
    assert not d.fallback.any()
    assert torch.equal(d.disagree, d.index != 0)  # Q_r changed the action unless it drew the first sample


def test_weighted_pick_tends_to_the_argmax_and_to_a_uniform_feasible_draw():
    q_r = T([[5.0, 9.0, 1.0, 7.0], [5.0, 9.0, 1.0, 7.0]])
    q_f = T([[1.0, 3.0, 0.5, 0.1], [4.0, 6.0, 5.0, 7.0]])
    delta = T([2.0, 2.0])
    g = torch.Generator().manual_seed(0)
    d = selection_details(q_r, q_f, delta, pick="weighted", beta=1e4, generator=g)
    # Row 0: the highest feasible Q_r (7 at candidate 3), as appendix D; row 1: no candidate
    # is feasible, so the smallest Q_f, as with every pick.
    assert d.index.tolist() == [3, 0]
    assert d.fallback.tolist() == [False, True]
    draws = selection_details(q_r[:1].repeat(30000, 1), q_f[:1].repeat(30000, 1), torch.full((30000,), 2.0),
                              pick="weighted", beta=0.0, generator=g).index
    assert (torch.bincount(draws, minlength=4).double() / 30000).tolist() == pytest.approx(
        [1 / 3, 0.0, 1 / 3, 1 / 3], abs=0.01)


def test_weighted_pick_repeats_with_its_generator_and_needs_beta():
    q_r, q_f, delta = torch.randn(50, 8), torch.rand(50, 8), torch.full((50,), 0.5)
    first = selection_details(q_r, q_f, delta, "weighted", 3.0, torch.Generator().manual_seed(7)).index
    again = selection_details(q_r, q_f, delta, "weighted", 3.0, torch.Generator().manual_seed(7)).index
    assert torch.equal(first, again)
    with pytest.raises(ValueError, match="needs beta"):
        selection_details(q_r, q_f, delta, "weighted")


def test_idql_saute_picks_among_every_candidate_by_the_same_rule():
    cfg = dict(num_candidates=16, method="idql-saute", penalty=100.0)
    obs, budgets = np.random.randn(40, 4).astype(np.float32), np.full(40, -5.0, np.float32)
    agents = {pick: AegisAgent(make_config("smoke", candidate_pick=pick, **cfg), _spec())
              for pick in ("q_r", "weighted")}
    agents["weighted"].load_full_state(agents["q_r"].full_state())
    argmax, weighted = (agents[p].decide(obs, budgets) for p in ("q_r", "weighted"))
    # the same candidates (same sampler state), no filter whatever the budget: the argmax takes
    # the highest Q_r of each row, the weighted draw often another one
    assert not argmax.fallback.any() and np.isnan(argmax.q_f).all()
    assert (weighted.q_r <= argmax.q_r + 1e-6).all() and (weighted.q_r < argmax.q_r - 1e-6).any()
    assert make_config("smoke", method="idql-saute", candidate_pick="first_feasible").method == "idql-saute"


def test_candidate_pick_names_its_choices():
    with pytest.raises(ConfigError, match=r"^config field 'candidate_pick' must be one of q_r, first_feasible, weighted"):
        make_config("smoke", candidate_pick="best")


def _spec():
    return AgentSpec(obs_dim=4, act_dim=2, action_low=(-2.0, -1.0), action_high=(2.0, 1.0),
                     budget_cap=100.0, reward_low=-1.0, reward_high=1.0)


def test_adopt_actor_takes_the_other_agents_policy_and_keeps_its_own_critics():
    mine = AegisAgent(make_config("smoke", seed=0), _spec())
    other = AegisAgent(make_config("smoke", seed=1), _spec())
    q_f = {k: v.clone() for k, v in mine.q_f.state_dict().items()}
    assert not torch.equal(next(mine.actor_ema.parameters()), next(other.actor_ema.parameters()))
    mine.adopt_actor(other)
    for name in ("actor", "actor_ema"):
        for a, b in zip(getattr(mine, name).parameters(), getattr(other, name).parameters()):
            assert torch.equal(a, b)
    assert all(torch.equal(v, q_f[k]) for k, v in mine.q_f.state_dict().items())
    wider = AegisAgent(make_config("smoke", actor_hidden=64), _spec())  # smoke has 32
    with pytest.raises(ValueError, match="actors differ in shape"):
        mine.adopt_actor(wider)


def test_idql_saute_switch_drops_the_feasibility_critics():
    aegis = AegisAgent(make_config("smoke"), _spec())
    saute = AegisAgent(make_config("smoke", method="idql-saute", penalty=100.0), _spec())
    assert hasattr(aegis, "q_f") and not hasattr(saute, "q_f")
    assert set(saute.optimizers) == {"q_r", "v_r", "actor"}
    assert saute.q_r_low == pytest.approx((-1.0 - 100.0) * 100)
    obs, act = torch.randn(5, 4), torch.zeros(5, 2)
    assert saute.feasibility_of(obs, act, torch.zeros(5)).all()


def test_q_f_select_reads_the_ensemble_as_its_mean_or_its_most_pessimistic_member():
    obs, act = torch.randn(6, 4), torch.randn(6, 2).clamp(-1, 1)
    agents = {rule: AegisAgent(make_config("smoke", critic_ensemble=3, q_f_select=rule), _spec())
              for rule in ("mean", "max")}
    agents["max"].q_f.load_state_dict(agents["mean"].q_f.state_dict())
    members = agents["mean"].q_f(obs, act)
    assert members.shape[0] == 3 and not torch.allclose(members[0], members[1])
    assert torch.allclose(agents["mean"].selection_q_f(obs, act), members.mean(0))
    assert torch.allclose(agents["max"].selection_q_f(obs, act), members.max(0).values)
    # Added after runs were stored: the default keeps their digests, 'max' is another experiment.
    assert make_config("smoke").digest() == make_config("smoke", q_f_select="mean").digest()
    assert make_config("smoke").digest() != make_config("smoke", q_f_select="max").digest()
    with pytest.raises(Exception, match="q_f_select"):
        make_config("smoke", q_f_select="min")


def test_act_returns_actions_in_the_env_space():
    agent = AegisAgent(make_config("smoke", num_candidates=3), _spec())
    out = agent.act(np.random.randn(6, 4).astype(np.float32), np.full(6, 2.0, np.float32))
    assert out.shape == (6, 2)
    assert (np.abs(out[:, 0]) <= 2.0).all() and (np.abs(out[:, 1]) <= 1.0).all()
    x = torch.tensor([[-2.0, 1.0], [0.0, 0.0]])
    assert torch.allclose(agent.unnormalize_actions(agent.normalize_actions(x)), x)
    assert agent.normalize_actions(x).tolist() == [[-1.0, 1.0], [0.0, 0.0]]


def test_weighted_pick_continues_its_draws_across_a_checkpoint():
    cfg = make_config("smoke", num_candidates=8, candidate_pick="weighted")
    obs, budgets = np.random.randn(6, 4).astype(np.float32), np.full(6, 50.0, np.float32)
    agent = AegisAgent(cfg, _spec())
    agent.act(obs, budgets)
    state = agent.full_state()
    expected = agent.decide(obs, budgets)
    restored = AegisAgent(cfg, _spec())
    restored.load_full_state(state)
    again = restored.decide(obs, budgets)
    assert np.array_equal(again.actions, expected.actions)
    # The same candidates (the sample generator is restored) with the pick's generator from a
    # fresh seed, as an older checkpoint loads, draw other actions.
    fresh = AegisAgent(cfg, _spec())
    fresh.load_full_state({k: v for k, v in state.items() if k != "pick_generator"})
    assert not np.array_equal(fresh.decide(obs, budgets).actions, expected.actions)


def test_budget_code_is_clipped():
    agent = AegisAgent(make_config("smoke"), _spec())
    assert agent.budget_code(T([-500.0, 50.0, 100.0, 1e4])).squeeze(-1).tolist() == [-1.0, 0.5, 1.0, 1.0]


def test_bf16_mish_matches_torch_mish_and_its_gradient():
    from aegis.learner.networks import mish

    x = torch.linspace(-30, 30, 2001)
    xb = x.to(torch.bfloat16).requires_grad_(True)
    y = mish(xb)
    assert y.dtype == torch.bfloat16
    ref = torch.nn.functional.mish(xb.detach().float())
    assert torch.allclose(y.float(), ref, atol=0.02, rtol=0.01)
    y.float().sum().backward()
    xf = xb.detach().float().requires_grad_(True)
    torch.nn.functional.mish(xf).sum().backward()
    assert torch.allclose(xb.grad.float(), xf.grad, atol=0.03)


def test_budget_margin_inputs_name_the_penalty_and_the_margin():
    cfg = make_config("smoke", budget_margin=True)
    agent = AegisAgent(cfg, _spec())
    obs = torch.zeros(3, 4)
    with torch.no_grad():
        for p in agent.v_f.parameters():
            p.zero_()
        agent.v_f.net.out.bias.fill_(5.0)  # V_f(s) = 5 everywhere
    x = agent.reward_budget_inputs(obs, T([2.0, 5.0, 50.0]))
    # code delta / cap; 1{V_f > delta}; (delta - V_f) / cap
    assert torch.allclose(x, T([[0.02, 1.0, -0.03], [0.05, 0.0, 0.0], [0.5, 0.0, 0.45]]))
    assert agent.q_r.net.hidden[0].weight.shape[1] == 4 + 3 + 2  # obs + budget inputs + action
    plain = AegisAgent(make_config("smoke"), _spec())
    assert plain.reward_budget_inputs(obs, T([2.0, 5.0, 50.0])).shape == (3, 1)
    saute = AegisAgent(make_config("smoke", budget_margin=True, method="idql-saute"), _spec())
    assert saute.reward_budget_inputs(obs, T([-1.0, 0.0, 1.0]))[:, 1].tolist() == [1.0, 0.0, 0.0]


def test_critic_layer_norm_normalizes_each_members_hidden_features():
    from aegis.learner.networks import EnsembleMLP

    mlp = EnsembleMLP(2, 3, 8, 3, layer_norm=True)
    with torch.no_grad():
        mlp.norms[0].weight[1].fill_(2.0)  # member 1 scales its normalized features by 2
    h = mlp.hidden[0](torch.randn(5, 3).expand(2, -1, -1))
    y = mlp.norms[0](h)
    assert y[0].mean(-1).abs().max() < 1e-5 and y[0].std(-1, unbiased=False).sub(1).abs().max() < 1e-3
    assert torch.allclose(y[1], 2 * torch.nn.functional.layer_norm(h[1], (8,)), atol=1e-5)


def test_log_budget_encoding_spreads_small_budgets():
    lin = AegisAgent(make_config("smoke"), _spec())
    log = AegisAgent(make_config("smoke", budget_encoding="log"), _spec())
    d = T([2.0, 5.0, 100.0, -3.0, 500.0])
    assert torch.allclose(lin.budget_code(d)[:, 0], T([0.02, 0.05, 1.0, -0.03, 1.0]))
    expected = [math.log(3) / math.log(101), math.log(6) / math.log(101), 1.0, -math.log(4) / math.log(101), 1.0]
    assert torch.allclose(log.budget_code(d)[:, 0], T(expected))


def test_mixed_budget_sampling_covers_the_small_budgets():
    spec = AgentSpec(obs_dim=3, act_dim=2, action_low=(-1.0, -1.0), action_high=(1.0, 1.0),
                     budget_cap=100.0, reward_low=-1.0, reward_high=1.0)
    torch.manual_seed(0)
    uniform = AegisAgent(make_config("smoke", task="toy-two-state"), spec).sample_budgets(200_000)
    mixed = AegisAgent(make_config("smoke", task="toy-two-state", budget_sampling="mixed"), spec).sample_budgets(200_000)
    assert float((uniform < 2).float().mean()) == pytest.approx(0.02, abs=0.002)
    # half uniform (1%) plus half log-uniform on [0.1, 100]: ln(20) / ln(1000) / 2 = 21.7%
    expected = 0.5 * 0.02 + 0.5 * math.log(2 / 0.1) / math.log(1000)
    assert float((mixed < 2).float().mean()) == pytest.approx(expected, abs=0.004)
    log_half = mixed[100_000:]
    assert float(log_half.min()) >= 0.1 - 1e-5 and float(mixed.max()) <= 100.0 + 1e-4


def test_an_exhausted_budget_is_one_code_and_one_draw_in_sixteen():
    spec = AgentSpec(obs_dim=3, act_dim=2, action_low=(-1.0, -1.0), action_high=(1.0, 1.0),
                     budget_cap=100.0, reward_low=-1.0, reward_high=1.0)
    d = T([-50.0, -0.01, 0.0, 2.0])
    for encoding, at_two in (("linear", 0.02), ("log", math.log(3) / math.log(101))):
        before = AegisAgent(make_config("smoke", task="toy-two-state", budget_encoding=encoding), spec)
        after = AegisAgent(make_config("smoke", task="toy-two-state", budget_encoding=encoding,
                                       negative_budget="exhausted"), spec)
        # 'extrapolate' keeps the code's slope below 0; 'exhausted' reads every delta < 0 as -1
        assert before.budget_code(d)[0, 0] > -1.0 and before.budget_code(d)[1, 0] < 0.0
        assert torch.allclose(after.budget_code(d)[:, 0], T([-1.0, -1.0, 0.0, at_two]))
    for sampling in ("uniform", "mixed"):
        torch.manual_seed(0)
        agent = AegisAgent(make_config("smoke", task="toy-two-state", budget_sampling=sampling,
                                       negative_budget="exhausted"), spec)
        delta = agent.sample_budgets(1000)
        assert (delta[::16] == -1.0).all() and int((delta < 0).sum()) == 63  # ceil(1000 / 16)
        assert float(delta[delta >= 0].min()) >= 0.0 and float(delta.max()) <= 100.0 + 1e-4


def test_bulk_dropout_keeps_the_rate_scales_and_draws_fresh_masks():
    from aegis.learner.networks import BulkDropout

    drop = BulkDropout(0.1)
    assert drop.p == pytest.approx(6554 / 65536)  # the rate applied, within 2^-17 of 0.1
    x = torch.ones(400, 1000)
    torch.manual_seed(0)
    a, b = drop(x), drop(x)
    assert torch.unique(a).tolist() == [0.0, pytest.approx(1 / (1 - drop.p))]
    assert float((a == 0).float().mean()) == pytest.approx(0.1, abs=0.003)
    assert float(a.mean()) == pytest.approx(1.0, abs=0.01)  # unbiased
    assert float(((a == 0) & (b == 0)).float().mean()) == pytest.approx(0.01, abs=0.002)  # independent
    drop.eval()
    assert torch.equal(drop(x), x)
    with pytest.raises(ValueError, match="dropout rate must lie in"):
        BulkDropout(1.0)


@pytest.mark.parametrize("method", ["aegis", "idql-saute"])
def test_every_tensor_the_learner_makes_is_on_the_agent_device(method):
    """The CUDA path without a GPU: with torch's default device set to 'meta', any tensor made
    without `device=` lands on meta and the first op that meets the agent's CPU tensors fails,
    as a CPU tensor would on CUDA."""
    from aegis.learner.agent import Batch

    cfg = make_config("smoke", task="OfflineHalfCheetahVelocityGymnasium-v1", precision="bf16",
                      method=method, budget_margin=True, budget_sampling="mixed", budget_encoding="log")
    spec = AgentSpec(obs_dim=5, act_dim=2, action_low=(-1.0,) * 2, action_high=(1.0,) * 2,
                     budget_cap=100.0, reward_low=-1.0, reward_high=1.0)
    agent = AegisAgent(cfg, spec, device="cpu")
    b = Batch(torch.randn(8, 5), torch.randn(8, 2), torch.randn(8), torch.rand(8), torch.randn(8, 5), torch.zeros(8))
    obs, act, budgets = np.zeros((3, 5), np.float32), np.zeros((3, 2), np.float32), np.full(3, 2.0, np.float32)
    with torch.device("meta"):
        metrics = agent.update(b, b)
        agent.precision_figures(b)
        decision = agent.decide(obs, budgets)
        agent.critic_q_r(obs, budgets, act)
        agent.training_reward(obs, np.zeros(3, np.float32), budgets)
        if method == "aegis":
            agent.critic_q_f(obs, act)
    assert {v.device.type for v in metrics.values()} == {"cpu"}
    assert decision.actions.shape == (3, 2)


def test_action_scaling_maps_the_unit_box_onto_the_env_box_and_back():
    from aegis.action_scaling import to_bounds, to_unit

    low, high = np.array([-0.4, 0.0, -2.0]), np.array([0.4, 1.0, 6.0])
    unit = np.array([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0], [0.0, 0.5, -0.5]])
    np.testing.assert_allclose(to_bounds(unit, low, high),
                               [[-0.4, 0.0, -2.0], [0.4, 1.0, 6.0], [0.0, 0.75, 0.0]])
    np.testing.assert_allclose(to_unit(to_bounds(unit, low, high), low, high), unit)
    t = torch.tensor(unit, dtype=torch.float64)  # the learner's tensors take the same path
    torch.testing.assert_close(to_bounds(t, torch.tensor(low), torch.tensor(high)),
                               torch.tensor(to_bounds(unit, low, high)))
