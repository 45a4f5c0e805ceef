"""The compiled training step: same losses as eager, an eager fallback that says why, and the
'auto' rule."""

import warnings

import pytest
import torch

from aegis.learner.compilation import AUTO_SHARE, COMPILE_SECONDS, FallbackCompiled, should_compile
from aegis.config import make_config
from aegis.data.dataset import OfflineDataset
from aegis.learner.trainer import Trainer, make_spec
from conftest import synthetic_arrays


def _trainer(**kw):
    data = OfflineDataset.from_arrays(synthetic_arrays(lengths=(40, 30, 50), obs_dim=5, act_dim=2, seed=0))
    cfg = make_config("smoke", task="OfflineHalfCheetahVelocityGymnasium-v1", **kw)
    return Trainer(cfg, data, make_spec(cfg, data, -1.0, 1.0))


def _losses(trainer, steps=3):
    torch.manual_seed(7)
    rows = []
    for _ in range(steps):
        m = trainer.agent.update(trainer.data.sample(64), trainer.data.sample(64))
        rows.append({k: float(v) for k, v in m.items() if k.startswith("loss/")})
    return rows


def test_compiled_step_gives_the_eager_losses():
    # The compiled step draws torch's own random numbers (fallback_random, and the dropout
    # mask is eager), so both paths see the same budgets, diffusion steps, noise and masks.
    eager = _losses(_trainer(compile="off"))
    compiled_trainer = _trainer(compile="on")
    compiled_trainer.agent.compile_step()
    compiled = _losses(compiled_trainer)
    assert compiled_trainer.agent.step_compiled
    for e, c in zip(eager, compiled):
        assert c.keys() == e.keys()
        for key in e:  # fp32 throughout; fused kernels reorder sums, so not bit for bit
            assert c[key] == pytest.approx(e[key], rel=1e-4, abs=1e-6), key


def _broken_compiler(fn):
    def compiled(*args):
        raise RuntimeError("InductorError: no C++ compiler found\nsecond line")
    return compiled


def test_a_failing_compiler_falls_back_to_eager_with_one_warning():
    eager = _losses(_trainer(compile="off"))
    trainer = _trainer(compile="on")
    trainer.agent.compile_step(_broken_compiler)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        fallen = _losses(trainer)
    messages = [str(w.message) for w in caught if issubclass(w.category, RuntimeWarning)]
    # one warning per loss block, once each, with the first line of the reason
    assert len(messages) == 3
    assert all("runs eager: compiling it failed (RuntimeError: InductorError: no C++ compiler found)"
               in m for m in messages)
    assert not trainer.agent.step_compiled
    assert fallen == eager  # the failed calls were redone eagerly, drawing the same numbers


def test_an_error_the_eager_call_repeats_propagates():
    def bad(x):
        raise ValueError(f"bad input {x}")

    wrapped = FallbackCompiled(bad, "test", compiler=lambda fn: fn)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a fallback warning would fail the test
        with pytest.raises(ValueError, match="bad input 3"):
            wrapped(3)


def test_auto_compiles_only_when_it_is_under_two_percent_of_the_run():
    cost = COMPILE_SECONDS["cpu"]
    on, why = should_compile("auto", cost / AUTO_SHARE * 1.5, "cpu")
    assert on and "1.3% of the" in why and "under 2%" in why
    off, why = should_compile("auto", cost / AUTO_SHARE / 2, "cpu")
    assert not off and "4.0% of the" in why and "over 2%" in why
    assert should_compile("on", None, "cpu") == (True, "compile = 'on'")
    assert should_compile("off", 1e9, "cpu") == (False, "compile = 'off'")
    assert should_compile("auto", 0.0, "cpu")[0] is False


def test_a_short_run_decides_eager_and_says_why():
    trainer = _trainer(steps=40, log_every=40)
    result = trainer.run()
    assert result.metrics["train/compiled"] == 0.0
    assert trainer.compile_reason.startswith("compile = 'auto' -> off: compiling (~")


def test_compile_is_not_part_of_the_experiment_digest():
    assert make_config("cpu", compile="on").digest() == make_config("cpu", compile="off").digest()
    assert make_config("cpu", compile="on").digest() != make_config("cpu", seed=1).digest()


def test_a_bad_compile_setting_names_the_field():
    from aegis.errors import ConfigError

    with pytest.raises(ConfigError, match="config field 'compile' must be one of auto, on, off, got 'yes'"):
        make_config("cpu", compile="yes")


def test_compiled_acting_gives_the_eager_actions_and_keeps_the_checkpoint_keys():
    import numpy as np

    # fp32 by name: in bf16 the compiled graph rounds at other points than eager does, and a
    # candidate pick can flip on the difference (seen on an AVX512-BF16 CI machine)
    agent = _trainer(compile="on", precision="fp32").agent.eval()
    keys = set(agent.state_dict())
    obs = np.random.default_rng(0).normal(size=(6, 5)).astype(np.float32)
    budgets = np.full(6, 2.0, np.float32)
    agent.sample_generator.manual_seed(3)
    eager = agent.act(obs, budgets)
    agent.compile_acting()
    agent.sample_generator.manual_seed(3)
    compiled = agent.act(obs, budgets)
    np.testing.assert_allclose(compiled, eager, rtol=1e-4, atol=1e-5)
    assert agent.compiled_sampler.active
    # fewer live episodes: the dynamic graph serves them without falling back
    assert agent.act(obs[:4], budgets[:4]).shape == (4, 2) and agent.compiled_sampler.active
    assert set(agent.state_dict()) == keys


def test_bf16_mask_flips_are_logged_and_do_not_touch_the_training_draws():
    trainer = _trainer(precision="bf16", compile="off")
    batch = trainer.data.sample(64)
    state = torch.get_rng_state()
    figures = trainer.agent.precision_figures(batch)
    assert torch.equal(state, torch.get_rng_state())
    assert set(figures) == {"check/bf16_mask_flips"} and 0.0 <= figures["check/bf16_mask_flips"] <= 1.0
    assert _trainer(precision="fp32").agent.precision_figures(batch) == {}


def test_the_flip_figures_on_hand_made_paths():
    from types import SimpleNamespace

    from aegis.learner.precision_check import denoising_weight_flips

    t = torch.tensor
    exact = (t([True, True, False, False]), t([1.0, -1.0, 2.0, -2.0]), t([1.0, 1.0, 2.0, 0.0]))
    paths = {(False, False): exact,
             (True, False): (t([True, False, False, False]),) + exact[1:],  # one mask flips
             (False, True): (exact[0], t([1.0, 1.0, 2.0, -2.0]), t([1.0, 3.0, 4.0, 0.0]))}

    class Fake:
        cfg = SimpleNamespace(max_weight=4.0)

        def denoising_weights(self, obs, act, delta, bf16_mask=False, bf16_advantage=False):
            return paths[(bf16_mask, bf16_advantage)]

    got = denoising_weight_flips(Fake(), None, None, None)
    assert got["mask_flip"] == 0.25 and got["sign_flip"] == 0.25 and got["clip_flip"] == 0.25
    # normalized weights (.25, .25, .5, 0) against (.125, .375, .5, 0): an eighth of the mass moves
    assert got["weight_moved"] == pytest.approx(0.125)
    # |w16 / w32 - 1| over w32 > 0: 0, 2, 1 -> median 1
    assert got["weight_rel_p50"] == pytest.approx(1.0)


def test_auto_compiles_a_run_whose_expected_time_repays_it(monkeypatch):
    import aegis.learner.compilation as compilation

    # a compile "costing" a microsecond is under 2% of any run: auto must turn it on after
    # its probe steps; an identity compiler keeps the test fast
    monkeypatch.setitem(compilation.COMPILE_SECONDS, "cpu", 1e-6)
    monkeypatch.setattr(compilation, "_torch_compile", lambda fn: fn)
    monkeypatch.setattr(compilation, "compile_dynamic", lambda fn: fn)
    trainer = _trainer(steps=60, log_every=60)
    result = trainer.run()
    assert result.metrics["train/compiled"] == 1.0
    assert trainer.compile_reason.startswith("compile = 'auto' -> on: compiling (~0 s) would be 0.0% of the")
    assert trainer.agent.compiled_sampler is not None  # evaluations inside the run compile too


def test_auto_times_full_steps_only_after_a_critic_warmup(monkeypatch):
    import aegis.learner.compilation as compilation
    from aegis.learner.compilation import PROBE_STEPS
    from aegis.learner.hooks import Hook

    monkeypatch.setitem(compilation.COMPILE_SECONDS, "cpu", 1e-6)
    monkeypatch.setattr(compilation, "_torch_compile", lambda fn: fn)
    monkeypatch.setattr(compilation, "compile_dynamic", lambda fn: fn)

    class Reasons(Hook):
        def __init__(self):
            self.at = {}

        def after_step(self, trainer, step):
            self.at[step] = trainer.compile_reason

    seen = Reasons()
    warmup = 30
    trainer = _trainer(steps=warmup + 2 + PROBE_STEPS + 10, log_every=100, critic_warmup=warmup)
    trainer.hooks.append(seen)
    trainer.run()
    # undecided (eager) through the warmup and the probe of full steps, decided right after
    assert all(seen.at[s] == "" for s in range(1, warmup + 3 + PROBE_STEPS))
    assert seen.at[warmup + 3 + PROBE_STEPS].startswith("compile = 'auto' -> on")
