"""Which speeds each task's behavior agent learns to hold, and where its weights live."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from aegis.envs.tasks import TaskSpec, get_task
from aegis.errors import DataError

WEIGHTS_DIR = Path(__file__).parent / "weights"

# Training steps measured to be enough for each task's agent to track its speed range; tasks
# without an entry get DEFAULT_STEPS (untested there).
_STEPS = {"HalfCheetahVel": 100_000, "HopperVel": 300_000}
DEFAULT_STEPS = 200_000


@dataclass(frozen=True)
class BehaviorSpec:
    task: TaskSpec
    speed_low: float
    """Lowest target speed v* (m/s) trained for."""
    speed_high: float
    """Highest target speed v* (m/s) trained for."""
    steps: int
    """Environment steps (= SAC updates after the random warm-up)."""
    checkpoints: tuple[float, ...] = (0.4, 0.7, 1.0)
    """Fractions of training at which the actor is saved: earlier ones move less cleanly,
    which widens the data's state distribution."""
    start_steps: int = 5_000
    """Uniformly random actions before the first update."""
    switch_every: float = 300.0
    """Mean steps between target-speed changes within a training episode, so the agent
    can follow the switching schedules the datasets use."""

    @property
    def threshold(self) -> float:
        return self.task.threshold

    @property
    def weights_path(self) -> Path:
        return WEIGHTS_DIR / f"{self.task.short}.pt"


def behavior_spec(task: str | TaskSpec) -> BehaviorSpec:
    """The task's spec; speeds span 0.15 to 1.8 times its cost threshold."""
    spec = task if isinstance(task, TaskSpec) else get_task(task)
    if spec.velocity not in ("x", "planar"):
        raise DataError(f"task '{spec.name}' has no velocity threshold, so it has no "
                        f"behavior policies or built-in dataset")
    thr = spec.threshold
    return BehaviorSpec(spec, 0.15 * thr, 1.8 * thr, _STEPS.get(spec.short, DEFAULT_STEPS))


def speed_of(spec: TaskSpec, info: dict) -> float:
    """The velocity the task's cost thresholds: signed x-velocity or planar speed."""
    vx = float(info["x_velocity"])
    if spec.velocity == "x":
        return vx
    return float((vx * vx + float(info["y_velocity"]) ** 2) ** 0.5)
