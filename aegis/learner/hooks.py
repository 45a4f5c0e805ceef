"""Hooks: how evaluation, tracking and tuning attach to the training loop without the loop
knowing of them.

The trainer calls `after_step` after every update and `on_metrics` whenever metrics are
published (training losses every `log_every` steps, and whatever a hook publishes, such as
evaluation results). A hook may raise to stop training (an Optuna pruner does).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Protocol

if TYPE_CHECKING:
    from aegis.learner.trainer import Trainer


class Hook:
    """Base hook: every method is a no-op."""

    def on_train_start(self, trainer: Trainer) -> None: ...

    def after_step(self, trainer: Trainer, step: int) -> None: ...

    def on_metrics(self, trainer: Trainer, step: int, metrics: dict[str, float]) -> None: ...

    def on_train_end(self, trainer: Trainer) -> None: ...


class Tracker(Protocol):
    """What training reports to an experiment store. `aegis.tracking` has an MLflow one; the
    trainer only ever sees this interface."""

    def log_params(self, params: dict[str, object]) -> None: ...

    def log_metrics(self, metrics: dict[str, float], step: int) -> None: ...

    def log_artifact(self, path: str, artifact_path: str | None = None) -> None: ...


class NullTracker:
    """Records nothing; serves the tests and plain `aegis train`."""

    def log_params(self, params: dict[str, object]) -> None:
        pass

    def log_metrics(self, metrics: dict[str, float], step: int) -> None:
        pass

    def log_artifact(self, path: str, artifact_path: str | None = None) -> None:
        pass


class TrackingHook(Hook):
    """Forwards every published metric to a Tracker."""

    def __init__(self, tracker: Tracker):
        self.tracker = tracker

    def on_metrics(self, trainer: Trainer, step: int, metrics: dict[str, float]) -> None:
        self.tracker.log_metrics(metrics, step)


class PeriodicHook(Hook):
    """Calls `fn(trainer)` every `every` steps (0: never) and once when training ends, and
    publishes the metrics it returns (used for evaluation)."""

    def __init__(self, every: int, fn):
        self.every, self.fn = every, fn
        self._last = -1

    @staticmethod
    def schedule(every: int, steps: int) -> list[int]:
        """The steps at which a run of `steps` steps calls `fn`, from scratch."""
        return [k * every for k in range(1, (steps - 1) // every + 1)] + [steps] if every else [steps]

    def after_step(self, trainer: Trainer, step: int) -> None:
        if self.every and step % self.every == 0 and step < trainer.cfg.steps:
            self._call(trainer, step)

    def on_train_end(self, trainer: Trainer) -> None:
        if self._last != trainer.step:
            self._call(trainer, trainer.step)

    def _call(self, trainer: Trainer, step: int) -> None:
        self._last = step
        metrics = self.fn(trainer)
        if metrics:
            trainer.publish(step, metrics)


class PrintHook(Hook):
    """One line per published set of metrics, for logs where no progress bar is drawn."""

    KEYS = ("loss/q_f", "loss/v_f", "loss/q_r", "loss/v_r", "loss/actor", "actor/ess_frac",
            "train/steps_per_second")

    def __init__(self, stream=None):
        import sys

        self.stream = stream or sys.stdout

    def on_metrics(self, trainer: Trainer, step: int, metrics: dict[str, float]) -> None:
        shown = {k: v for k, v in metrics.items()
                 if k in self.KEYS or k.startswith(("eval/fr/", "eval/crr/", "eval/cost_return_undiscounted/", "oracle/"))}
        if not shown:  # such as train/wall_seconds alone at the end
            return
        text = "  ".join(f"{k}={v:.4g}" for k, v in shown.items())
        print(f"step {step}/{trainer.cfg.steps}  {text}", file=self.stream, flush=True)
