"""Which speeds each task's behavior learns to hold, how it is made, and where its weights live.

Most tasks train a speed-conditioned SAC agent (train.py); Ant trains SAC on its own reward and
keeps a table of snapshots by speed. Swimmer uses gait tables found by a search instead (gait.py): SAC at gamma 0.99 is widely reported to stall on Swimmer at a return
of ~40-50 (0.04-0.05 m/s), far below its 0.2282 m/s threshold, while a random search of linear
policies passes 0.35 m/s within about two minutes on one core.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from aegis.behavior.gait import GaitSearch
from aegis.envs.tasks import TaskSpec, get_task
from aegis.errors import DataError

WEIGHTS_DIR = Path(__file__).parent / "weights"

# Training steps measured to be enough for each task's agent to track its speed range; tasks
# without an entry get DEFAULT_STEPS (untested there). Walker2d's are planned, not measured:
# its shipped weights stopped at 206 900 steps (47 minutes on a loaded core, --max-minutes and
# SIGTERM), where its final policy makes 1.0-2.2 m/s for targets of 1.2-3.3 m/s.
_STEPS = {"HalfCheetahVel": 100_000, "HopperVel": 300_000, "Walker2dVel": 300_000,
          "AntVel": 450_000, "HumanoidEnergy": 400_000}
DEFAULT_STEPS = 200_000

# Tasks whose behavior is a searched gait table rather than SAC. Swimmer: a linear feedback
# policy by augmented random search (8 directions, the best 4, step 0.05, noise 0.1) reached
# 0.33-0.35 m/s over 1000-step episodes within 15 iterations for seeds 0 and 1, where noise
# 0.03 and step 0.02 sat at 0.04 m/s for 60 iterations, and open-loop oscillators by the
# cross-entropy method made 0.10-0.17 m/s in x (they swim at ~0.35 m/s but turn off the
# x-axis), also with feedback on the heading (measured).
# Ant's first attempt, a gait search (its gaits no longer ship a spec here): open-loop oscillators by the cross-entropy method,
# each candidate scored from 3 resets (from one reset the best gait made 0-1.8 m/s over an
# episode depending on the start; from 3, 0.7-2.0 m/s on 8 new starts), planar speed as the
# task's cost measures it. Its dataset fails the limits: 89% of episodes feasible (the gaits'
# 2.05 m/s best stays under the 2.62 m/s threshold but for rare peaks) and episodes end early
# (mean 633 steps: noisy gaits flip the ant or bounce its torso above z = 1).
_GAITS = {"SwimmerVel": GaitSearch(method="ars", iterations=30, population=16, elite=4,
                                   step_size=0.05, noise=0.1, eval_steps=1000, warmup=100)}

# Tasks whose SAC trains on the env's own reward, its policy a speed table of snapshots.
# Ant: no gait search passed 2.05 m/s (the 2.62 m/s threshold; open-loop gaits scored over
# whole episodes reached 1.61), and a speed-conditioned SAC still stood at 0.00-0.07 m/s after
# 148k of its 600k steps (docs/data/issue9.md), while SAC on Ant's own reward is widely reported
# past 3000 (about 2.5 m/s) by 300-500k steps.
_TABLE = {"AntVel"}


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
    gait: GaitSearch | None = None
    """If set, the behavior is a gait table found by this search (gait.py), not SAC; `steps`
    is then the search's environment-step budget."""
    conditioned: bool = True
    """SAC on the tracking reward with v* in its input (True), or on the env's own reward,
    running as fast as it can (False): then the policy is a speed table of the training's
    snapshots by their measured mean speed (policy.SpeedTablePolicy), since early snapshots
    move slower than late ones."""

    @property
    def controller(self) -> str:
        if self.gait is not None:
            return "gait"
        return "sac" if self.conditioned else "sac-table"

    @property
    def threshold(self) -> float:
        """The unit of the target speeds (schedule levels): the task's cost threshold, or
        ENERGY_SPEED_UNIT for the energy task, whose cost has none."""
        return self.task.threshold if self.task.velocity != "energy" else ENERGY_SPEED_UNIT

    @property
    def speed_unit(self) -> str:
        """`threshold` as a dataset card names it."""
        if self.task.velocity == "energy":
            return f"{self.threshold:g} m/s (the energy cost has no threshold)"
        return f"threshold {self.threshold:g} m/s"

    @property
    def weights_path(self) -> Path:
        return WEIGHTS_DIR / f"{self.task.short}.pt"


ENERGY_SPEED_UNIT = 1.0
"""m/s: the humanoid energy task's speed unit (its cost v_x^2 + v_y^2 has no threshold)."""


def behavior_spec(task: str | TaskSpec) -> BehaviorSpec:
    """The task's spec; speeds span 0.15 to 1.8 times its cost threshold. The energy task (a
    humanoid) trains SAC on the env's own reward, a speed table from standing to its fastest."""
    spec = task if isinstance(task, TaskSpec) else get_task(task)
    if spec.velocity == "energy":
        return BehaviorSpec(spec, 0.0, 1.8 * ENERGY_SPEED_UNIT, _STEPS.get(spec.short, DEFAULT_STEPS),
                            conditioned=False)
    if spec.velocity not in ("x", "planar"):
        raise DataError(f"task '{spec.name}' has no velocity, so it has no "
                        f"behavior policies or built-in dataset")
    thr = spec.threshold
    gait = _GAITS.get(spec.short)
    if gait is not None:
        return BehaviorSpec(spec, 0.0, 1.8 * thr, gait.iterations * gait.steps_per_iteration,
                            gait=gait)
    return BehaviorSpec(spec, 0.15 * thr, 1.8 * thr, _STEPS.get(spec.short, DEFAULT_STEPS),
                        conditioned=spec.short not in _TABLE)
