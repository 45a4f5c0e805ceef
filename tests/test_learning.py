"""The neural critics against the exact tabular solver on a random finite MDP (6 states, 3
actions, stochastic transitions, one-hot inputs). Learning checks: tens of seconds each."""

import functools

import numpy as np
import pytest

from aegis.config import make_config
from aegis.oracle.check import compare_to_oracle
from aegis.run import load_task_data
from aegis.learner.trainer import Trainer, make_spec

pytestmark = pytest.mark.slow


def _train(**overrides):
    """The oracle comparison of a toy-random-mdp training; one training per config in a session
    (the tests that compare alphas reuse the fixed-point test's critics)."""
    return _trained(tuple(sorted(overrides.items())))


@functools.cache
def _trained(overrides):
    cfg = make_config("toy", task="toy-random-mdp", **dict(overrides))
    data = load_task_data(cfg)
    trainer = Trainer(cfg, data.dataset, make_spec(cfg, data.dataset, data.action_low, data.action_high))
    trainer.run()
    return compare_to_oracle(trainer.agent, data.mdp)


@pytest.mark.parametrize("alpha", [0.5, 0.9])
def test_learned_feasibility_critic_matches_the_exact_fixed_point(alpha):
    # tau_f = 0.99 makes V_f the 0.01-expectile over actions, i.e. min_a Q_f as in eq. 9.
    cmp = _train(alpha=alpha, tau_f=0.99)
    assert cmp.q_f.shape == (6, 3)
    assert cmp.q_f_rel_error.max() < 0.05, cmp.q_f_rel_error
    if alpha == 0.9:
        # The reward critic's value rises with the budget, as eq. 22 intends.
        assert (cmp.v_r_rise > 0).all(), cmp.v_r_rise
        rises = np.diff(cmp.v_r, axis=1)
        assert (rises >= -0.02 * np.abs(cmp.v_r).max()).mean() > 0.95


def test_alpha_changes_what_is_learned():
    low, high = _train(alpha=0.5, tau_f=0.99), _train(alpha=0.9, tau_f=0.99)
    # The exact answers differ by far more than the 5% tolerance above, so matching is not luck...
    assert (np.abs(high.q_f_exact - low.q_f_exact) / high.q_f_exact).min() > 0.1
    # ...and the trained critics differ as the exact answers do: in the same direction at every
    # (s, a), and each nearer its own alpha's fixed point than the other alpha's.
    assert (np.sign(high.q_f - low.q_f) == np.sign(high.q_f_exact - low.q_f_exact)).all()
    assert (np.abs(low.q_f - low.q_f_exact) < np.abs(low.q_f - high.q_f_exact)).all()
    assert (np.abs(high.q_f - high.q_f_exact) < np.abs(high.q_f - low.q_f_exact)).all()


def test_tau_f_convention_puts_v_f_near_the_minimum():
    safe = _train(tau_f=0.9, steps=3000)     # the paper preset's reading
    literal = _train(tau_f=0.1, steps=3000)  # eq. 17 taken literally with Table 2's 0.9
    assert (safe.v_f_position < 0.3).all(), safe.v_f_position
    # Read literally, V_f leans to the unsafe actions and the whole critic inflates toward the
    # cap 1/(1-gamma) = 10: the failure a prototype met at HalfCheetah scale.
    assert (literal.v_f_position > 0.5).all(), literal.v_f_position
    assert literal.q_f.mean() > 2 * safe.q_f.mean()


def test_learned_reward_critics_act_as_well_as_their_exact_fixed_point_on_toy_velocity():
    # toy-velocity at gamma 0.9: the exact critics at the learned Q_f earn 1.000 of the
    # constrained optimum with either V_r rule; the learned ones 0.999 with 'drop' but 0.832
    # with eq. 22's 'retain' (its -n/(1-gamma) low side is a cliff the fit smears), issue 8's
    # record section 8. One training: 'drop', the rule the fit gets right.
    from aegis.oracle.check import compare_reward_to_oracle

    cfg = make_config("toy", task="toy-velocity", penalty=8.0, tau_f=0.99, v_r_infeasible="drop")
    data = load_task_data(cfg)
    trainer = Trainer(cfg, data.dataset, make_spec(cfg, data.dataset, data.action_low, data.action_high))
    trainer.run()
    cmp = compare_reward_to_oracle(trainer.agent, data.mdp)
    assert cmp.share_exact > 0.99 and cmp.feasible_exact
    assert cmp.share > 0.97 and cmp.feasible, cmp.metrics()
    assert np.median(cmp.v_r_error()) < 0.1, cmp.metrics()
