"""The training loop: resume reproduces the uninterrupted run, NaN stops it, hooks see it."""

import dataclasses

import numpy as np
import pytest
import torch

from aegis.config import make_config
from aegis.data.dataset import OfflineDataset
from aegis.errors import ConfigError, NonFiniteLossError
from aegis.learner.hooks import Hook, PeriodicHook
from aegis.learner.trainer import Trainer, make_spec
from conftest import synthetic_arrays


def _data(seed=0):
    return OfflineDataset.from_arrays(synthetic_arrays(lengths=(40, 30, 50), obs_dim=5, act_dim=2, seed=seed))


class Recorder(Hook):
    def __init__(self):
        self.rows = []
        self.started = self.ended = 0

    def on_train_start(self, trainer):
        self.started += 1

    def on_metrics(self, trainer, step, metrics):
        self.rows.append((step, dict(metrics)))

    def on_train_end(self, trainer):
        self.ended += 1


def _losses(rec):
    """The losses of each published set that has any (the last set, train/wall_seconds alone,
    has none)."""
    rows = [(s, {k: v for k, v in m.items() if k.startswith("loss/")}) for s, m in rec.rows]
    return [(s, m) for s, m in rows if m]


def _cfg(**kw):
    return make_config("smoke", **{"steps": 40, "log_every": 5, "eval_every": 0, **kw})


@pytest.mark.parametrize("method", ["aegis", "idql-saute"])
def test_resume_reproduces_the_uninterrupted_run(tmp_path, method):
    data = _data()
    cfg = _cfg(method=method)
    spec = make_spec(cfg, data, -1.0, 1.0)
    full = Recorder()
    Trainer(cfg, data, spec, [full]).run()

    first = Recorder()
    ckpt = tmp_path / "ckpt.pt"
    half = Trainer(dataclasses.replace(cfg, steps=20), data, spec, [first], checkpoint_path=ckpt)
    half.run()
    state = torch.load(ckpt, weights_only=True)
    assert state["step"] == 20 and "optimizers" in state["agent"]
    # A fresh process would continue the longer run from the same checkpoint.
    state["config"]["steps"] = 40
    torch.save(state, ckpt)
    torch.manual_seed(12345)  # whatever the RNG did since, the checkpoint restores it
    second = Recorder()
    resumed = Trainer.resume(ckpt, data, [second])
    assert resumed.step == 20
    resumed.run()
    assert _losses(first) + _losses(second) == _losses(full)
    assert len(_losses(full)) == 8


def test_nan_loss_stops_with_the_loss_and_step_named():
    arrays = synthetic_arrays(lengths=(40, 30), obs_dim=5, act_dim=2)
    data = OfflineDataset.from_arrays(arrays)
    bad = dataclasses.replace(data, costs=np.full_like(data.costs, np.nan))  # bypasses validation
    cfg = _cfg()
    trainer = Trainer(cfg, bad, make_spec(cfg, data, -1.0, 1.0))
    with pytest.raises(NonFiniteLossError, match=r"loss 'loss/q_f' became nan at step 1$"):
        trainer.run()


def test_nan_reward_is_named_too():
    data = _data()
    bad = dataclasses.replace(data, rewards=np.full_like(data.rewards, np.nan))
    cfg = _cfg(method="idql-saute")
    with pytest.raises(NonFiniteLossError, match=r"loss 'loss/q_r' became nan at step 1$"):
        Trainer(cfg, bad, make_spec(cfg, data, -1.0, 1.0)).run()


def test_hooks_see_start_metrics_and_end():
    data = _data()
    cfg = _cfg(steps=12, log_every=4)
    rec = Recorder()
    result = Trainer(cfg, data, make_spec(cfg, data, -1.0, 1.0), [rec]).run()
    assert rec.started == 1 and rec.ended == 1
    # Every log step, then the run's wall time alone once training has ended.
    assert [s for s, _ in rec.rows] == [4, 8, 12, 12] and list(rec.rows[-1][1]) == ["train/wall_seconds"]
    assert {"loss/q_f", "loss/v_f", "loss/q_r", "loss/v_r", "loss/actor", "actor/ess_frac"} <= set(rec.rows[0][1])
    assert 0 < rec.rows[-2][1]["actor/ess_frac"] <= 1
    assert result.step == 12 and result.metrics["loss/actor"] == rec.rows[-2][1]["loss/actor"]


@pytest.mark.parametrize("every, steps, expected", [(4, 12, [4, 8, 12]), (5, 12, [5, 10, 12]),
                                                    (0, 7, [7]), (20, 12, [12])])
def test_a_periodic_hook_calls_at_its_schedule_and_once_at_the_end(every, steps, expected):
    data = _data()
    cfg = _cfg(steps=steps)
    called = []
    hook = PeriodicHook(every, lambda trainer: called.append(trainer.step))
    Trainer(cfg, data, make_spec(cfg, data, -1.0, 1.0), [hook]).run()
    assert called == expected == PeriodicHook.schedule(every, steps)


def test_the_policy_is_read_after_the_critic_warmup_alone():
    from aegis.run import policy_reads

    # evaluations at 1.25k, ..., 10k; the policy exists from step 6k on
    assert policy_reads(_cfg(steps=10_000, critic_warmup=6_000, eval_every=1_250)) == \
        [6_250, 7_500, 8_750, 10_000]


def test_print_hook_writes_a_line_per_log_step_and_none_for_the_wall_time_alone():
    import io

    from aegis.learner.hooks import PrintHook

    data = _data()
    cfg = _cfg(steps=8, log_every=4)
    out = io.StringIO()
    Trainer(cfg, data, make_spec(cfg, data, -1.0, 1.0), [PrintHook(out)]).run()
    lines = out.getvalue().splitlines()
    assert [line.split()[1] for line in lines] == ["4/8", "8/8"]
    assert all("loss/q_f=" in line and "wall_seconds" not in line for line in lines)


def test_reward_normalization_uses_episode_return_range():
    data = _data()  # episodes of 40, 30 and 50 steps with rewards 1, 2 and 3 per step
    spec = make_spec(_cfg(), data, -1.0, 1.0)
    returns = np.array([40.0, 60.0, 150.0])
    assert spec.reward_scale == pytest.approx(50 / (returns.max() - returns.min()))
    assert spec.reward_high == pytest.approx(3 * spec.reward_scale)
    assert spec.budget_cap == pytest.approx(100.0)
    raw = make_spec(_cfg(reward_normalization="none"), data, -1.0, 1.0)
    assert raw.reward_scale == 1.0 and raw.reward_low == 1.0
    # 'dsrl': the task's DSRL return range (HalfCheetahVel's 2806.93 and 5.75), not the data's
    dsrl = make_spec(_cfg(reward_normalization="dsrl"), data, -1.0, 1.0, reward_range=(2806.93, 5.75))
    assert dsrl.reward_scale == pytest.approx(50 / (2806.93 - 5.75))
    with pytest.raises(ConfigError, match="'reward_normalization' is 'dsrl', but task 'toy-two-state' "
                                          "has no DSRL reward-return range"):
        make_spec(_cfg(reward_normalization="dsrl", task="toy-two-state"), data, -1.0, 1.0)


def test_the_training_loop_makes_its_tensors_on_the_trainer_device():
    # see test_agent's device test: tensors made without device= would land on meta and fail
    trainer = Trainer(_cfg(steps=30), _data(), make_spec(_cfg(), _data(), -1.0, 1.0))
    with torch.device("meta"):
        result = trainer.run()
    assert result.step == 30 and np.isfinite(result.metrics["loss/q_r"])


def test_a_longer_run_trains_on_from_the_shorter_one_without_touching_it(tmp_path):
    data = _data()
    cfg = _cfg()
    spec = make_spec(cfg, data, -1.0, 1.0)
    full = Recorder()
    Trainer(cfg, data, spec, [full]).run()
    short = tmp_path / "short.pt"
    Trainer(dataclasses.replace(cfg, steps=20), data, spec, [Recorder()], checkpoint_path=short).run()
    before = short.read_bytes()
    second = Recorder()
    longer = Trainer.resume(short, data, [second], cfg=cfg)
    longer.checkpoint_path = tmp_path / "long.pt"
    longer.run()
    assert _losses(second) == _losses(full)[4:]
    assert short.read_bytes() == before and torch.load(tmp_path / "long.pt", weights_only=True)["step"] == 40
    with pytest.raises(ValueError, match="another config"):
        Trainer.resume(short, data, cfg=dataclasses.replace(cfg, alpha=0.7))
    with pytest.raises(ValueError, match="another config"):
        Trainer.resume(tmp_path / "long.pt", data, cfg=dataclasses.replace(cfg, steps=30))


class SourceRecorder:
    """A tracker that keeps the sources it is told of and drops the rest."""

    def __init__(self):
        self.sources = []

    def log_params(self, params): ...

    def log_metrics(self, metrics, step): ...

    def log_artifact(self, path, artifact_path=None): ...

    def log_source(self, digest, step):
        self.sources.append((digest, step))


def test_run_job_finds_the_shorter_sibling_run(tmp_path):
    from aegis.run import run_job, shorter_run

    cfg = make_config("smoke", task="toy-random-mdp", steps=40, eval_every=0, log_every=10)
    job = tmp_path / "job"
    run_job(dataclasses.replace(cfg, steps=20), job / "a", progress=False)
    run_job(dataclasses.replace(cfg, steps=10, alpha=0.7), job / "b", progress=False)
    assert shorter_run(job / "c", cfg) == (job / "a" / "checkpoint.pt", 20)
    assert shorter_run(job / "c", dataclasses.replace(cfg, steps=20)) is None  # not fewer steps
    assert shorter_run(job / "c", dataclasses.replace(cfg, seed=1)) is None
    (job / "d").mkdir()
    (job / "d" / "config.json").write_text((job / "a" / "config.json").read_text().replace('"steps": 20', '"steps": 30'))
    (job / "d" / "checkpoint.pt").write_bytes(b"damaged")
    assert shorter_run(job / "c", cfg) == (job / "a" / "checkpoint.pt", 20)  # the damaged one is passed over
    told = SourceRecorder()
    result = run_job(cfg, job / "c", tracker=told, progress=False)
    assert result.steps == 40 and (job / "c" / "continued_from.txt").read_text().strip() == str(job / "a" / "checkpoint.pt")
    # the store learns where the curve's first 20 steps are: the shorter config's run, to step 20
    assert told.sources == [(dataclasses.replace(cfg, steps=20).digest(), 20)]
    run_job(cfg, job / "c", tracker=(again := SourceRecorder()), progress=False)  # its own checkpoint
    assert again.sources == []
    assert torch.load(job / "a" / "checkpoint.pt", weights_only=True)["step"] == 20


def test_a_job_does_not_resume_on_other_data_than_its_checkpoint_was_trained_on(tmp_path):
    import json

    from aegis.data.dsrl import write_dsrl
    from aegis.run import run_job

    path = tmp_path / "cheetah.hdf5"
    write_dsrl(path, OfflineDataset.from_arrays(synthetic_arrays((40, 30))))
    cfg = make_config("smoke", task="HalfCheetahVel", dataset=str(path), steps=20, eval_every=0,
                      eval_episodes=1)
    run_job(cfg, tmp_path / "a", progress=False)
    record = json.loads((tmp_path / "a" / "dataset.json").read_text())
    assert record["source"] == str(path.resolve()) and len(record["digest"]) == 16
    run_job(dataclasses.replace(cfg, steps=30), tmp_path / "b", progress=False)  # the same data: on
    write_dsrl(path, OfflineDataset.from_arrays(synthetic_arrays((40, 30), seed=1)))  # rebuilt
    for out, steps in ((tmp_path / "a", 20), (tmp_path / "c", 40)):  # resume; train on from a
        with pytest.raises(ConfigError, match=r"checkpoint.pt' was trained on .* digest "
                           rf"{record['digest']}, and the task's data is now .*\(rebuilt or replaced\)"):
            run_job(dataclasses.replace(cfg, steps=steps), out, progress=False)
    assert json.loads((tmp_path / "a" / "dataset.json").read_text()) == record  # left as it was


class ParamsAt(Hook):
    """Each network's parameters after every step."""

    def __init__(self):
        self.rows = {}

    def after_step(self, trainer, step):
        agent = trainer.agent
        self.rows[step] = {name: torch.cat([p.detach().flatten().clone() for p in net.parameters()])
                           for name, net in (("actor", agent.actor), ("ema", agent.actor_ema),
                                             ("q_r", agent.q_r), ("v_r", agent.v_r), ("q_f", agent.q_f),
                                             ("v_f", agent.v_f), ("q_r_target", agent.q_r_target),
                                             ("q_f_target", agent.q_f_target))}


def test_critic_warmup_trains_the_critics_alone_then_the_actor():
    data = _data()
    cfg = _cfg(steps=6, log_every=1, critic_warmup=3)
    trainer = Trainer(cfg, data, make_spec(cfg, data, -1.0, 1.0), [seen := ParamsAt(), rec := Recorder()])
    before = {name: torch.cat([p.detach().flatten().clone() for p in net.parameters()])
              for name, net in (("actor", trainer.agent.actor), ("ema", trainer.agent.actor_ema))}
    trainer.run()
    for step in (1, 2, 3):
        assert torch.equal(seen.rows[step]["actor"], before["actor"])
        assert torch.equal(seen.rows[step]["ema"], before["ema"])
    assert not torch.equal(seen.rows[4]["actor"], before["actor"])
    assert not torch.equal(seen.rows[4]["ema"], before["ema"])
    assert not torch.equal(seen.rows[1]["q_r"], seen.rows[2]["q_r"])  # the critics train from step 1
    logged = {step: set(m) for step, m in rec.rows}
    assert "loss/actor" not in logged[3] and "loss/q_r" in logged[3] and "loss/actor" in logged[4]


def test_critic_warmup_must_leave_steps_for_the_actor():
    with pytest.raises(ConfigError, match=r"^config field 'critic_warmup' must be below steps \(40\), got 40"):
        _cfg(critic_warmup=40)
    with pytest.raises(ConfigError, match=r"^config field 'critic_warmup' must be >= 0, got -1$"):
        _cfg(critic_warmup=-1)


def test_critic_steps_freezes_the_critics_and_their_targets_and_the_actor_trains_on():
    data = _data()
    cfg = _cfg(steps=7, log_every=1, critic_warmup=2, critic_steps=4)
    trainer = Trainer(cfg, data, make_spec(cfg, data, -1.0, 1.0), [seen := ParamsAt(), rec := Recorder()])
    trainer.run()
    critics = ("q_r", "v_r", "q_f", "v_f", "q_r_target", "q_f_target")
    for name in critics:
        assert not torch.equal(seen.rows[3][name], seen.rows[4][name]), name  # trained through step 4
        assert torch.equal(seen.rows[4][name], seen.rows[7][name]), name  # then left as they are
    assert not torch.equal(seen.rows[5]["actor"], seen.rows[7]["actor"])
    logged = {step: set(m) for step, m in rec.rows}
    assert "loss/q_r" in logged[4] and "loss/q_r" not in logged[5] and "loss/actor" in logged[5]
    # Up to critic_steps it is the run without it, weight for weight.
    plain = Trainer(_cfg(steps=4, critic_warmup=2), data, make_spec(cfg, data, -1.0, 1.0), [ref := ParamsAt()])
    plain.run()
    for name in (*critics, "actor", "ema"):
        assert torch.equal(ref.rows[4][name], seen.rows[4][name]), name
    # 0, its default, trains the critics every step and leaves the digest of older runs alone;
    # so does any value from `steps` on, and a run to 30k is the same experiment with either.
    assert _cfg().critic_steps == 0 and _cfg(critic_steps=0).digest() == _cfg().digest()
    assert _cfg(steps=30, critic_steps=30).digest() == _cfg(steps=30, critic_steps=90).digest() == _cfg(steps=30).digest()
    assert _cfg(steps=30, critic_steps=29).digest() != _cfg(steps=30).digest()


def test_critic_steps_must_leave_the_warmup_and_the_critics_something():
    with pytest.raises(ConfigError, match=r"^config field 'critic_steps' must be 0 or above critic_warmup \(3\), got 3"):
        _cfg(critic_warmup=3, critic_steps=3)
    with pytest.raises(ConfigError, match=r"^config field 'critic_steps' must be >= 0, got -1$"):
        _cfg(critic_steps=-1)
    with pytest.raises(ConfigError, match=r"^config field 'critic_steps' \(5\) must not stop the critics before steps"):
        _cfg(critic_steps=5, train_actor=False)


def test_keep_checkpoints_keeps_each_periodic_one_and_the_last_and_a_resume_adds_on(tmp_path):
    data = _data()
    cfg = _cfg(steps=25, checkpoint_every=10, keep_checkpoints=True)
    spec = make_spec(cfg, data, -1.0, 1.0)
    ckpt = tmp_path / "checkpoint.pt"
    Trainer(cfg, data, spec, checkpoint_path=ckpt).run()
    kept = tmp_path / "checkpoints"
    assert sorted(p.name for p in kept.iterdir()) == ["step-0000010.pt", "step-0000020.pt",
                                                      "step-0000025.pt"]
    # Each is that step's checkpoint, not the last one written.
    assert [torch.load(kept / f"step-00000{s}.pt", weights_only=True)["step"] for s in (10, 20, 25)] == [10, 20, 25]
    assert torch.load(ckpt, weights_only=True)["step"] == 25
    # Trained on to 40 from the last: 30 and 40 join; the kept 20 still holds step 20.
    longer = Trainer.resume(ckpt, data, cfg=dataclasses.replace(cfg, steps=40))
    longer.run()
    assert sorted(p.name for p in kept.iterdir())[-2:] == ["step-0000030.pt", "step-0000040.pt"]
    assert torch.load(kept / "step-0000020.pt", weights_only=True)["step"] == 20
    # Off by default, and not part of what the config computes.
    assert not _cfg().keep_checkpoints and cfg.digest() == _cfg(steps=25, checkpoint_every=10).digest()


def test_wall_seconds_sum_over_resumes_and_restart_for_a_longer_run(tmp_path, monkeypatch):
    import aegis.learner.trainer as T

    clock = iter(range(0, 10**6, 2))  # every perf_counter call advances 2 "seconds"
    monkeypatch.setattr(T.time, "perf_counter", lambda: float(next(clock)))
    data = _data()
    cfg = _cfg(steps=20, log_every=10)
    spec = make_spec(cfg, data, -1.0, 1.0)
    ckpt = tmp_path / "checkpoint.pt"
    first = Trainer(cfg, data, spec, [rec := Recorder()], checkpoint_path=ckpt)
    result = first.run()
    walls = [m["train/wall_seconds"] for _, m in rec.rows if "train/wall_seconds" in m]
    # Logged at steps 10 and 20, then once more after training ends; never falling.
    assert len(walls) == 3 and walls == sorted(walls) and walls[0] > 0
    assert result.metrics["train/wall_seconds"] == walls[-1] == first.elapsed
    saved = torch.load(ckpt, weights_only=True)["elapsed"]
    assert 0 < saved <= walls[-1]
    # The same run resumed (a finished one only re-evaluates) counts on from its checkpoint.
    again = Trainer.resume(ckpt, data)
    assert again.elapsed == saved
    assert again.run().metrics["train/wall_seconds"] > saved
    # A longer run trained on from this one starts its own clock at 0.
    longer = Trainer.resume(ckpt, data, cfg=dataclasses.replace(cfg, steps=30))
    assert longer.elapsed == 0.0
    # A checkpoint written before the clock existed resumes from 0 too.
    state = torch.load(ckpt, weights_only=True)
    del state["elapsed"]
    torch.save(state, ckpt)
    assert Trainer.resume(ckpt, data).elapsed == 0.0
