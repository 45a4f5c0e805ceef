"""Checkpoints outlive the code's layout: they hold plain dicts of tensors, no aegis class, so a
module move (the learner into `aegis.learner`) leaves the ones on disk loadable."""

import io
import pickletools
import shutil
import zipfile
from pathlib import Path

from aegis.config import make_config
from aegis.data.dataset import OfflineDataset
from aegis.learner.checkpoint import load_checkpoint
from aegis.learner.trainer import Trainer, make_spec
from conftest import synthetic_arrays

OLD = Path(__file__).parent / "data" / "checkpoint-before-learner-package.pt"
"""Written by 7446daf's code (`git archive`; the trainer still `aegis.trainer`): smoke preset,
seed 3, 4 of 4 steps, critic_hidden=8, actor_hidden=8, time_dim=4, critic_layers=2,
actor_blocks=1."""


def _data():
    return OfflineDataset.from_arrays(synthetic_arrays(lengths=(40, 30, 50), obs_dim=5, act_dim=2, seed=0))


def _cfg(steps, **kw):
    return make_config("smoke", steps=steps, log_every=2, eval_every=0, critic_hidden=8,
                       actor_hidden=8, time_dim=4, critic_layers=2, actor_blocks=1, seed=3, **kw)


def pickled_globals(path: Path) -> set[str]:
    """Every module-level name the checkpoint's pickle asks the unpickler for."""
    found = set()
    with zipfile.ZipFile(path) as z:
        for name in z.namelist():
            if name.endswith(".pkl"):
                strings = []
                for op, arg, _ in pickletools.genops(io.BytesIO(z.read(name))):
                    if op.name == "GLOBAL":
                        found.add(arg.replace(" ", "."))
                    elif op.name == "STACK_GLOBAL":
                        found.add(".".join(strings[-2:]))
                    elif isinstance(arg, str):
                        strings.append(arg)
    return found


def test_a_checkpoint_written_before_the_learner_moved_resumes(tmp_path):
    old = tmp_path / "checkpoint.pt"
    shutil.copyfile(OLD, old)  # training on saves to it: keep the fixture as written
    state = load_checkpoint(old)
    assert state["step"] == 4 and state["config"]["seed"] == 3
    # written when the smoke preset left precision at 'auto'
    trainer = Trainer.resume(old, _data(), cfg=_cfg(6, precision="auto"))
    assert trainer.step == 4
    trainer.run()
    assert trainer.step == 6 and load_checkpoint(old)["step"] == 6
    assert load_checkpoint(OLD)["step"] == 4


def test_a_checkpoint_names_no_aegis_module(tmp_path):
    cfg = _cfg(2)
    data = _data()
    Trainer(cfg, data, make_spec(cfg, data, -1.0, 1.0), checkpoint_path=tmp_path / "c.pt").run()
    for path in (tmp_path / "c.pt", OLD):
        names = pickled_globals(path)
        assert names and not {n for n in names if n.startswith("aegis")}, names
