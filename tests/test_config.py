"""The config: the paper preset is Table 2, and every bad field gets a one-line error."""

import subprocess
import sys

import pytest

from aegis.config import PRESETS, AegisConfig, config_from_dict, field_docs, make_config
from aegis.errors import ConfigError
from aegis.reference import read_csv

TABLE2 = {row["parameter"]: row["value"] for row in read_csv("hyperparameters.csv")}


def test_paper_preset_is_table_2():
    cfg = make_config("paper")
    assert cfg.gamma == float(TABLE2["discount_gamma"])
    assert cfg.steps == int(TABLE2["training_steps"])
    assert cfg.learning_rate == float(TABLE2["learning_rate"])
    assert cfg.critic_batch_size == int(TABLE2["critic_batch_size"])
    assert cfg.actor_batch_size == int(TABLE2["actor_batch_size"])
    assert cfg.penalty == float(TABLE2["reward_penalty_n"])
    assert cfg.alpha == float(TABLE2["expectile_alpha_operator"])
    assert cfg.tau_f == float(TABLE2["expectile_tau_f"])
    assert cfg.tau_r == float(TABLE2["expectile_tau_r"])
    assert cfg.beta == float(TABLE2["actor_temperature_beta"])
    assert cfg.diffusion_steps == int(TABLE2["diffusion_steps_T"])
    assert cfg.num_candidates == int(TABLE2["action_candidates_N"])
    layers, width = TABLE2["critic_layers"].split(" x ")
    assert (cfg.critic_layers, cfg.critic_hidden) == (int(layers), int(width))
    assert cfg.eval_budgets == ()  # means 20 / (L (1 - gamma)) = 2.0 at L = 1000
    assert cfg.method == "aegis"


def test_tau_f_convention_is_documented():
    assert "1 - tau_f" in AegisConfig.__doc__
    assert "safe" in field_docs()["tau_f"].lower()


@pytest.mark.parametrize("field,value,message", [
    ("alpha", 1.0, "'alpha' must lie in (0, 1)"),
    ("alpha", 0.0, "'alpha' must lie in (0, 1)"),
    ("tau_f", 1.5, "'tau_f' must lie in (0, 1)"),
    ("tau_r", -0.1, "'tau_r' must lie in (0, 1)"),
    ("gamma", 1.0, "'gamma' must lie in (0, 1)"),
    ("penalty", -1.0, "'penalty' must be >= 0"),
    ("num_candidates", 0, "'num_candidates' must be >= 1"),
    ("diffusion_steps", 0, "'diffusion_steps' must be >= 1"),
    ("critic_batch_size", 0, "'critic_batch_size' must be >= 1"),
    ("actor_batch_size", 0, "'actor_batch_size' must be >= 1"),
    ("method", "sac", "'method' must be one of aegis, idql-saute"),
    ("steps", "ten", "'steps' must be an integer"),
    ("steps", 1.5, "'steps' must be an integer"),
    ("learning_rate", 0.0, "'learning_rate' must be > 0"),
])
def test_bad_fields_are_named(field, value, message):
    with pytest.raises(ConfigError) as err:
        make_config("paper", **{field: value})
    assert message in str(err.value)
    assert "\n" not in str(err.value)


def test_unknown_field_and_preset():
    with pytest.raises(ConfigError, match="unknown config field 'alhpa'"):
        make_config("paper", alhpa=0.9)
    with pytest.raises(ConfigError, match="unknown preset 'fast'"):
        make_config("fast")


def test_strings_are_coerced_and_round_trip():
    cfg = make_config("smoke", alpha="0.7", steps="12", train_actor="false", eval_budgets="1, 2 4")
    assert (cfg.alpha, cfg.steps, cfg.train_actor, cfg.eval_budgets) == (0.7, 12, False, (1.0, 2.0, 4.0))
    assert config_from_dict(cfg.to_dict()) == cfg
    assert config_from_dict(cfg.to_dict()).digest() == cfg.digest()
    assert cfg.replace(alpha=0.8).digest() != cfg.digest()


def test_every_preset_is_valid_and_every_field_documented():
    for name in PRESETS:
        make_config(name)
    docs = field_docs()
    assert set(docs) == set(AegisConfig.__dataclass_fields__)
    assert all(docs.values())


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "aegis", *args], capture_output=True, text=True)


def test_cli_bad_field_is_one_line_and_exit_2():
    res = _cli("train", "--alpha", "1.5")
    assert res.returncode == 2
    assert res.stderr.strip() == "aegis train: error: config field 'alpha' must lie in (0, 1), got 1.5"
    res = _cli("train", "--num-candidates", "x")
    assert res.returncode == 2 and len(res.stderr.strip().splitlines()) == 1
    assert "'num_candidates' must be an integer" in res.stderr
    res = _cli("train", "--bogus", "1")
    assert res.returncode == 2 and len(res.stderr.strip().splitlines()) == 1


def test_cli_help():
    res = _cli("train", "--help")
    assert res.returncode == 0
    assert "--alpha" in res.stdout and "Expectile level alpha" in res.stdout
    assert "--preset" in res.stdout
    assert "under 2% of the" in res.stdout  # a docstring's % reaches the help as it reads


def test_a_closed_pipe_ends_the_cli_quietly(tmp_path):
    # `aegis sweep FILE --dry-run | head`: the reader leaves before the listing is written.
    sweep = tmp_path / "s.toml"
    sweep.write_text('name = "pipe"\n[base]\npreset = "smoke"\ntask = "toy-two-state"\n'
                     '[axes]\nseed = [0, 1, 2, 3, 4, 5, 6, 7]\n')
    proc = subprocess.Popen([sys.executable, "-m", "aegis", "sweep", str(sweep), "--dry-run",
                             "--out", str(tmp_path / "runs")],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, cwd=tmp_path)
    proc.stdout.close()
    err = proc.stderr.read().decode()
    assert proc.wait(timeout=120) == 141 and err == ""


def test_an_option_added_later_keeps_the_digests_of_runs_recorded_before_it():
    from aegis.config import make_config

    # the cpu (now cpu-5k) and paper presets' digests as recorded before budget_sampling existed
    assert make_config("cpu-5k").digest() == "3928bc02ed264d3c"
    assert make_config("paper").digest() == "dc587def663ea151"
    assert make_config("cpu-5k", budget_sampling="mixed").digest() != "3928bc02ed264d3c"


def test_the_cpu_presets_are_the_configs_issue_8s_curves_measured():
    from aegis.config import make_config

    # docs/curves/issue8-critics-long-cpu/ was recorded under this digest (HalfCheetahVel,
    # alpha 0.5, seed 0) with the long warmup spelled out in its sweep file: today's `cpu`.
    long = dict(task="OfflineHalfCheetahVelocityGymnasium-v1", alpha=0.5, penalty=8, seed=0)
    assert make_config("cpu-30k", steps=90_000, critic_warmup=80_000, **long).digest() \
        == "77d702fb0b7e4ada"
    assert make_config("cpu-90k", **long).digest() == "77d702fb0b7e4ada"
    # issue 8 moved S to 20k (docs/curves/issue8.md, section 27), then to 40k (section 30): the
    # same learner, more steps
    assert make_config("cpu-100k", **long).to_dict() == make_config("cpu-90k", steps=100_000, **long).to_dict()
    assert make_config("cpu", **long).to_dict() == make_config("cpu-90k", steps=120_000, **long).to_dict()
    # docs/curves/curves-cpu/ was recorded under this digest (HalfCheetahVel, alpha 0.9, seed 0),
    # with the fields the sweep file then spelled out; `cpu-30k` (then `cpu`) must still give it.
    measured = dict(steps=30_000, critic_warmup=20_000, tau_f=0.99, critic_ensemble=5,
                    reward_normalization="dsrl", v_r_infeasible="drop",
                    candidate_pick="weighted", eval_every=1250, checkpoint_every=1250)
    cheetah = dict(task="OfflineHalfCheetahVelocityGymnasium-v1", alpha=0.9, penalty=8, seed=0)
    assert make_config("cpu-5k", **measured, **cheetah).digest() == "5b4d1565486c89d8"
    assert make_config("cpu-30k", eval_every=1250, checkpoint_every=1250, **cheetah).digest() \
        == "5b4d1565486c89d8"
    # the superseded preset is the 5k-step learner without any of issue 8's choices
    old = make_config("cpu-5k")
    assert (old.steps, old.critic_warmup, old.critic_ensemble, old.candidate_pick) \
        == (5_000, 0, 2, "q_r")
