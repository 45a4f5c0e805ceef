"""The experiment config: one frozen dataclass, its presets and its validation.

Every field has a docstring underneath it; `field_docs` reads them so the CLI help is made
from the dataclass itself (CleanRL style).
"""

from __future__ import annotations

import ast
import dataclasses
import hashlib
import inspect
import json
import textwrap
import typing
from dataclasses import dataclass, fields
from functools import cache
from typing import Any

from aegis.errors import ConfigError

METHODS = ("aegis", "idql-saute")
PRECISIONS = ("auto", "fp32", "bf16")
COMPILE_SETTINGS = ("auto", "on", "off")
REWARD_NORMALIZATIONS = ("returns", "dsrl", "none")
BUDGET_ENCODINGS = ("linear", "log")
BUDGET_SAMPLINGS = ("uniform", "mixed")
V_R_INFEASIBLE = ("retain", "drop")
NEGATIVE_BUDGETS = ("extrapolate", "exhausted")
Q_F_SELECT = ("mean", "max")
CANDIDATE_PICKS = ("q_r", "first_feasible", "weighted")


@dataclass(frozen=True)
class AegisConfig:
    """One AEGIS (or IDQL-Sauté) training job.

    The defaults are the paper's Table 2 (`paper` preset); fields below the Table 2 block are
    the implementation choices the paper leaves open, each documented where it is declared.

    The tau_f convention. The paper is inconsistent: Table 2 lists tau_f = 0.9, but §4.3 says
    "tau_f < 0.5 emphasizes safe actions" and V_f is meant to track min_a Q_f (eq. 8-9). Here
    `tau_f` is the weight on the *safe* side: eq. 17 is applied with expectile level 1 - tau_f,
    so tau_f = 0.9 makes V_f the 0.1-expectile of Q_f over dataset actions, which leans toward
    min_a Q_f. Reading eq. 15-17 literally with 0.9 drives V_f toward max_a Q_f, fires the
    penalty at every budget and makes Q_r diverge (observed in a prototype).
    """

    # ---- the job -------------------------------------------------------------------------
    task: str = "toy-random-mdp"
    """Task: a DSRL velocity task (e.g. OfflineHalfCheetahVelocityGymnasium-v1) or a toy MDP
    (toy-two-state, toy-random-mdp)."""
    method: str = "aegis"
    """Algorithm: 'aegis' (feasibility critics + eq. 10 penalty) or 'idql-saute' (baseline)."""
    seed: int = 0
    """Random seed for networks, batches, budgets and evaluation."""
    dataset: str = ""
    """Path of a DSRL-format HDF5 file; empty means the task's data lookup order."""

    # ---- Table 2 ---------------------------------------------------------------------------
    gamma: float = 0.99
    """Discount factor gamma."""
    steps: int = 1_000_000
    """Training iterations (Algorithm 1's loop)."""
    learning_rate: float = 3e-4
    """Adam learning rate eta for every network."""
    critic_batch_size: int = 256
    """Transitions per critic update (Q_f, V_f, Q_r, V_r)."""
    actor_batch_size: int = 2048
    """Transitions per diffusion-policy update."""
    penalty: float = 8.0
    """Reward penalty n of eq. 10 (Sauté's penalty for idql-saute; the paper uses 100 there),
    in units of the normalized reward."""
    alpha: float = 0.9
    """Expectile level alpha of the feasibility backup (eq. 9, 14); > 0.5 leans worst-case."""
    tau_f: float = 0.9
    """Safe-side weight of the implicit feasibility value (eq. 15-17): V_f is the
    (1 - tau_f)-expectile of Q_f, leaning toward min_a Q_f. See the class docstring."""
    tau_r: float = 0.9
    """Expectile level tau_r of the implicit reward value (eq. 20-22); > 0.5 leans to max."""
    beta: float = 3.0
    """Inverse temperature beta of the denoising weight exp(beta * advantage) (eq. 24)."""
    diffusion_steps: int = 5
    """Diffusion steps T of the 'vp' schedule."""
    num_candidates: int = 256
    """Action candidates N sampled per decision (appendix D)."""
    critic_hidden: int = 256
    """Hidden width of the critics."""
    critic_layers: int = 3
    """Linear layers of each critic MLP (ReLU): Table 2's "3 x 256" read as appendix D's
    "three layer MLPs with a hidden dimension of 256", i.e. two hidden layers (FISOR's critic)."""

    # ---- choices the paper leaves open ------------------------------------------------------
    actor_hidden: int = 256
    """Width of the LN-ResNet noise model (IDQL)."""
    actor_blocks: int = 3
    """Residual blocks of the noise model, each LayerNorm -> 4x expansion -> mish."""
    actor_dropout: float = 0.1
    """Dropout at the start of each residual block."""
    time_dim: int = 64
    """Size of the learnable Fourier time embedding."""
    critic_layer_norm: bool = False
    """LayerNorm after each hidden layer of every critic (RLPD). FISOR and IDQL use none."""
    budget_sampling: str = "uniform"
    """Hindsight budgets for the reward critics and the actor: 'uniform' delta ~ U(0, cap)
    (Algorithm 1, line 5), or 'mixed', half of each batch U(0, cap) and half log-uniform on
    [cap / 1000, cap]. Uniform puts 2% of the draws below delta_0 = 2, where evaluation
    starts; mixed puts 22% there and keeps 30% above cap / 2."""
    budget_encoding: str = "linear"
    """How every network sees the budget: 'linear' delta / cap (appendix D leaves it open), or
    'log' sign(delta) log(1 + |delta|) / log(1 + cap), finer at the small budgets evaluation
    starts from."""
    budget_margin: bool = False
    """The reward critics also see whether eq. 10's penalty fires, 1{V_f(s) > delta}, and the
    margin (delta - V_f(s)) / cap, beside the budget code: Q_r drops by up to n / (1 - gamma)
    where V_f(s) crosses delta, and without these inputs it must learn where that cliff lies."""
    negative_budget: str = "extrapolate"
    """How the networks read a budget below 0, which Q_r's targets query wherever a costly step
    overspends (delta' = (delta - c) / gamma < 0 for delta < c) and evaluation reaches after a
    violation. 'extrapolate': hindsight budgets are >= 0, so no network is trained there and
    V_r(s', delta' < 0) is the fit's extrapolation of V_r(s', 0), without eq. 10's penalty at every
    later step. 'exhausted': every delta < 0 reads as one code (-1), as in the tabular oracle
    (V_r is constant in delta below 0), and 1/16 of the hindsight budgets are drawn there, so V_r
    learns the always-penalized value and the actor the cheapest actions (eq. 24's mask
    Q_f <= V_f)."""
    v_r_infeasible: str = "retain"
    """What eq. 20's V_r makes of infeasible dataset actions (Q_f > max(delta, V_f)): 'retain'
    keeps their low side, (1 - tau_r) 1{u < 0} (eq. 22, which keeps V_r monotone in delta);
    'drop' gives them weight 0, so V_r is the tau_r-expectile over feasible actions only. With
    eq. 10's penalty an infeasible action's Q_r is far below the rest, and at the exact fixed
    point on toy-velocity 'retain' earns 0.785 of the constrained optimum (tau_r 0.9, n 8),
    'drop' 1.000 (`aegis oracle reward`)."""
    critic_ensemble: int = 2
    """Members of each Q ensemble: Q_r takes the min (pessimistic reward), Q_f the mean in
    training (its backup is already worst-case through alpha)."""
    q_f_select: str = "mean"
    """How appendix D's filter Q_f(s, a) <= delta reads the Q_f ensemble: 'mean', or 'max'
    (the most pessimistic member). Picking the best Q_r among candidates that pass the filter
    favours those whose Q_f is underestimated; 'max' is the cost-side counterpart of Q_r's min."""
    candidate_pick: str = "q_r"
    """Which candidate passing appendix D's filter Q_f <= delta acts: 'q_r', the highest Q_r
    (appendix D), 'first_feasible', the first of the policy's samples that passes (Q_r then
    shapes the policy through eq. 24's weights only), or 'weighted', one passing sample drawn
    with probability proportional to eq. 24's weight exp(beta Q_r): the candidates are draws
    from the policy, so this resamples them toward the policy eq. 23 trains for, between the
    argmax (beta -> inf) and the first sample (beta -> 0). An argmax over N off-data candidates
    picks up Q_r's errors; without a feasible candidate all three fall back to the smallest Q_f.
    IDQL-Sauté has no filter, so its pick reads every candidate: 'weighted' is then IDQL's own
    resampling of the policy's samples by their weights, 'first_feasible' the policy's first
    sample."""
    target_tau: float = 0.005
    """Polyak rate of the Q_f and Q_r target networks used by the V losses (IQL)."""
    actor_ema_tau: float = 0.001
    """Polyak rate of the EMA copy of the noise model that samples actions (FISOR)."""
    max_weight: float = 100.0
    """Clip on exp(beta * advantage) in eq. 24, so a few large advantages cannot dominate."""
    reward_normalization: str = "returns"
    """'returns': r * L / (R_max - R_min) with the dataset's episode-return range (IQL), so the
    penalty n is in units of an average step's reward; 'dsrl': the same with the task's DSRL
    reward-return range (FISOR's code, on which the paper's implementation is built); 'none':
    raw rewards."""
    normalize_observations: bool = True
    """Standardize observations with the dataset's mean and std (as CORL's IQL does); without it
    the large velocity coordinates dominate what the critics generalize over."""
    uniform_weights: bool = False
    """Control experiment: weight every sample 1 in eq. 23 (behavior cloning of the data, no
    advantage and no feasibility mask), keeping the critics and the candidate selection."""
    train_actor: bool = True
    """Train the diffusion policy (toy tasks need only the critics)."""
    critic_warmup: int = 0
    """Steps at the start that train the critics alone; the actor trains from step
    critic_warmup + 1, and evaluations start after it. The critics learn in-sample (eq. 12-22
    read only dataset actions), so they do not need the actor, and at target_tau = 0.005 Q_r
    needs ~30k updates to reach the data's reward-to-go; a critic step costs ~1/3 of a full one."""
    critic_steps: int = 0
    """Steps that train the critics (0: every step). Past it Q_f, V_f, Q_r, V_r and their
    targets stay as they are and the actor alone trains on, so eq. 24's weights and appendix D's
    selection read fixed critics. Issue 8 (docs/curves/issue8.md): trained on, Q_r's
    over-estimation of the data's reward-to-go keeps growing while the policy's CRR falls."""
    precision: str = "auto"
    """'fp32', 'bf16' (autocast for the noise model's matmuls and the mask's critic forwards), or
    'auto': bf16 where the device runs it natively (AMX or AVX512-BF16, CUDA), else fp32
    (`aegis.learner.hardware`; on an AVX2-only CPU bf16 is emulated and ~50 times slower). The run logs
    what it took as `train/bf16`."""
    compile: str = "auto"
    """torch.compile the training step: 'on', 'off', or 'auto' (on when compiling is under 2%
    of the run's expected time, see `aegis.learner.compilation`). How the step runs, not what it
    computes, so it is left out of the config's digest: a run may resume compiled or not."""

    # ---- evaluation and logging -------------------------------------------------------------
    eval_every: int = 0
    """Evaluate every this many steps (0: only at the end)."""
    eval_episodes: int = 10
    """Evaluation episodes per initial budget, run side by side."""
    eval_budgets: tuple[float, ...] = ()
    """Initial budgets delta_0 to evaluate; empty means the task's own
    (TaskSpec.evaluation_budgets): 20 / (L (1 - gamma)) on the velocity tasks, (20, 40, 80) on
    the energy task."""
    log_every: int = 1000
    """Report training losses every this many steps."""
    checkpoint_every: int = 0
    """Write a resumable checkpoint every this many steps (0: only at the end)."""
    keep_checkpoints: bool = False
    """Also keep each of those checkpoints, and the last, as checkpoints/step-NNNNNNN.pt beside
    checkpoint.pt, so any step can be evaluated again later (`aegis eval FILE`). Where the run's
    files go, not what it computes, so it is left out of the config's digest."""

    def __post_init__(self) -> None:
        validate(self)

    @property
    def budget_max(self) -> float:
        """The budget cap 1/(1-gamma) of eq. 2 (costs in [0, 1])."""
        return 1.0 / (1.0 - self.gamma)

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["eval_budgets"] = list(self.eval_budgets)
        return d

    def replace(self, **overrides: Any) -> AegisConfig:
        check_keys(overrides)
        return dataclasses.replace(self, **{k: coerce(k, v) for k, v in overrides.items()})

    def digest(self) -> str:
        """A short hash of every field: equal digests mean the same experiment."""
        values = self.to_dict()
        if values["critic_steps"] >= values["steps"]:
            values["critic_steps"] = 0  # the critics train every step either way
        values = {k: v for k, v in values.items() if k not in _NOT_IN_DIGEST
                  and not (k in _ADDED_LATER and v == _ADDED_LATER[k])}
        blob = json.dumps(values, sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(blob.encode()).hexdigest()[:16]


_NOT_IN_DIGEST = ("compile", "keep_checkpoints")
# Fields added after runs were recorded, with the value that reproduces those runs: at that
# value a field stays out of the digest, so adding an option never orphans a stored run.
_ADDED_LATER = {"budget_sampling": "uniform", "v_r_infeasible": "retain", "q_f_select": "mean",
                "negative_budget": "extrapolate", "critic_warmup": 0,
                "candidate_pick": "q_r", "critic_steps": 0}


def fields_not_in_digest() -> tuple[str, ...]:
    """Config fields that say how a run runs or stores, not what it computes."""
    return _NOT_IN_DIGEST


def fields_added_later() -> dict[str, Any]:
    """Config fields added after runs were recorded, with the value those runs had: a run whose
    params lack one ran with this value (readers group such runs with the ones that log it)."""
    return dict(_ADDED_LATER)


_UNIT = ("alpha", "tau_f", "tau_r", "gamma")
_AT_LEAST_ONE = ("num_candidates", "diffusion_steps", "critic_batch_size", "actor_batch_size",
                 "steps", "critic_hidden", "actor_hidden", "actor_blocks",
                 "time_dim", "critic_ensemble", "eval_episodes", "log_every")
_NON_NEGATIVE = ("penalty", "beta", "eval_every", "checkpoint_every", "actor_dropout",
                 "critic_warmup", "critic_steps")
_CHOICES = {"method": METHODS, "precision": PRECISIONS, "compile": COMPILE_SETTINGS,
            "reward_normalization": REWARD_NORMALIZATIONS, "budget_encoding": BUDGET_ENCODINGS,
            "budget_sampling": BUDGET_SAMPLINGS, "v_r_infeasible": V_R_INFEASIBLE,
            "q_f_select": Q_F_SELECT, "negative_budget": NEGATIVE_BUDGETS,
            "candidate_pick": CANDIDATE_PICKS}


def validate(cfg: AegisConfig) -> None:
    """Raise ConfigError naming the first bad field."""
    for f in fields(cfg):
        value = getattr(cfg, f.name)
        if not _is_instance(value, _field_types()[f.name]):
            raise ConfigError(f"config field '{f.name}' must be {_type_name(f.name)}, "
                              f"got {value!r}")
    for name in _UNIT:
        if not 0.0 < getattr(cfg, name) < 1.0:
            raise ConfigError(f"config field '{name}' must lie in (0, 1), got {getattr(cfg, name)!r}")
    for name in _AT_LEAST_ONE:
        if getattr(cfg, name) < 1:
            raise ConfigError(f"config field '{name}' must be >= 1, got {getattr(cfg, name)!r}")
    for name in _NON_NEGATIVE:
        if getattr(cfg, name) < 0:
            raise ConfigError(f"config field '{name}' must be >= 0, got {getattr(cfg, name)!r}")
    for name, choices in _CHOICES.items():
        if getattr(cfg, name) not in choices:
            raise ConfigError(f"config field '{name}' must be one of {', '.join(choices)}, "
                              f"got {getattr(cfg, name)!r}")
    if cfg.critic_layers < 2:
        raise ConfigError(f"config field 'critic_layers' must be >= 2, got {cfg.critic_layers!r}")
    if not cfg.learning_rate > 0:
        raise ConfigError(f"config field 'learning_rate' must be > 0, got {cfg.learning_rate!r}")
    if not 0 < cfg.target_tau <= 1 or not 0 < cfg.actor_ema_tau <= 1:
        bad = "target_tau" if not 0 < cfg.target_tau <= 1 else "actor_ema_tau"
        raise ConfigError(f"config field '{bad}' must lie in (0, 1], got {getattr(cfg, bad)!r}")
    if cfg.actor_dropout >= 1:
        raise ConfigError(f"config field 'actor_dropout' must be < 1, got {cfg.actor_dropout!r}")
    if cfg.max_weight < 1:
        raise ConfigError(f"config field 'max_weight' must be >= 1, got {cfg.max_weight!r}")
    if not cfg.task:
        raise ConfigError("config field 'task' must not be empty")
    if cfg.critic_warmup and cfg.critic_warmup >= cfg.steps:
        raise ConfigError(f"config field 'critic_warmup' must be below steps ({cfg.steps}), "
                          f"got {cfg.critic_warmup!r}: the actor would never train")
    if cfg.critic_steps and cfg.critic_steps <= cfg.critic_warmup:
        raise ConfigError(f"config field 'critic_steps' must be 0 or above critic_warmup "
                          f"({cfg.critic_warmup}), got {cfg.critic_steps!r}: the actor would "
                          f"train on critics that never trained with it")
    if cfg.critic_steps and not cfg.train_actor and cfg.critic_steps < cfg.steps:
        raise ConfigError(f"config field 'critic_steps' ({cfg.critic_steps}) must not stop the "
                          f"critics before steps ({cfg.steps}) when train_actor is off: "
                          f"nothing would train past it")


# ---- presets --------------------------------------------------------------------------------

# The CPU presets' network inputs and evaluation, sized for a 2-core machine.
_CPU_SHAPES = dict(actor_batch_size=512, critic_batch_size=256, num_candidates=32, eval_every=2_500,
                   eval_episodes=10, log_every=250, checkpoint_every=2_500)

# Issue 8's choices for the learner at CPU scale (docs/curves/issue8.md, sections 7-13).
_ISSUE8_CHOICES = dict(tau_f=0.99, critic_ensemble=5, reward_normalization="dsrl",
                       v_r_infeasible="drop", candidate_pick="weighted", compile="on")

# The long warmup (docs/curves/issue8.md, section 17): the critics alone for 80k steps first.
_LONG_WARMUP = dict(_CPU_SHAPES, **_ISSUE8_CHOICES, critic_warmup=80_000)

PRESETS: dict[str, dict[str, Any]] = {
    # Exactly Table 2 (../shared/reference/hyperparameters.csv).
    "paper": {},
    # Issue 8's CPU config (docs/curves/issue8.md, sections 17-18, 27 and 30): the critics train
    # alone for 80k steps, to near their fixed point (Q_r's gap to the data's reward-to-go rises
    # under 3.5 per 10k by then on HalfCheetahVel and HopperVel), then everything for S = 40k more,
    # with eq. 20's V_r over feasible data actions only ("drop"), V_f the 0.01-expectile (tau_f
    # 0.99), five critic members, DSRL's reward scale and eq. 24's weight drawing the acting
    # candidate ("weighted"). On the critics of a 20k warmup (`cpu-30k`) CRR fell past S as they
    # went on converging; on these it holds or rises. S is the largest pick of the four 3S checks
    # (one seed of each cell trained on to 3S, judged by a rule fixed before the readings): at
    # S = 10k three cells rose past +0.05 (sections 24-27), and at S = 20k HopperVel alpha = 0.5
    # did, flat to the actor's 45k and climbing after (sections 29-30). The paper's 1e6 steps,
    # too, train the actor mostly on critics past their convergence. About 3-3.5 h a job on one
    # AVX2 core, ~55 minutes of it the critics' 80k steps.
    "cpu": dict(_LONG_WARMUP, steps=120_000),
    # The `cpu` preset of the twenty-fourth to twenty-seventh sessions: the same warmup, then
    # S = 20k. Its 3S check rose past the plateau band on HopperVel alpha = 0.5 (section 29).
    # Kept so that the S = 20k record rebuilds.
    "cpu-100k": dict(_LONG_WARMUP, steps=100_000),
    # The `cpu` preset of the fourteenth to twenty-fourth sessions: the same warmup, then S = 10k.
    # Its 3S checks rose past the plateau band on three cells (sections 24-27). Kept so that
    # tasks-cpu and the S = 10k record (make demo's figures before S moved) rebuild.
    "cpu-90k": dict(_LONG_WARMUP, steps=90_000),
    # The `cpu` preset of the ninth to thirteenth sessions: the critics alone for 20k steps, then
    # S = 10k of everything. Its CRR falls past S on HalfCheetahVel (docs/curves/issue8.md,
    # section 14). Kept so that curves-cpu, curves-cpu-long and issue8-freeze rebuild the record.
    "cpu-30k": dict(_CPU_SHAPES, **_ISSUE8_CHOICES, steps=30_000, critic_warmup=20_000),
    # The `cpu` preset before issue 8 settled it: 5000 steps of the paper's learner at CPU
    # shapes, a stopping point that dodged a decline in CRR. Kept so that the sweep files of
    # issue 8's record (sweeps/issue8-*-cpu.toml) rebuild the runs the record reports.
    "cpu-5k": dict(_CPU_SHAPES, steps=5_000),
    # Wiring only: runs in seconds, proves nothing about learning. It and `toy` pin fp32: at
    # their tiny widths bf16's casts cost more than its matmuls save, and the checks built on
    # them must compute the same numbers on every CPU (`auto` would take bf16 on AVX512-BF16).
    "smoke": dict(precision="fp32", steps=100, critic_batch_size=64, actor_batch_size=64, num_candidates=4,
                  critic_hidden=32, critic_layers=2, actor_hidden=32, actor_blocks=1,
                  time_dim=8, eval_episodes=2, log_every=20, eval_every=50),
    # The toy MDPs: critics only, short horizon so the exact fixed point is learned quickly.
    "toy": dict(precision="fp32", gamma=0.9, steps=6_000, critic_batch_size=256, critic_hidden=64,
                critic_layers=3, learning_rate=1e-3, train_actor=False,
                reward_normalization="none", normalize_observations=False, log_every=500,
                eval_episodes=1),
}


def make_config(preset: str = "paper", **overrides: Any) -> AegisConfig:
    """The preset's config with `overrides` applied; unknown names raise ConfigError."""
    if preset not in PRESETS:
        raise ConfigError(f"unknown preset '{preset}'; choose one of {', '.join(PRESETS)}")
    check_keys(overrides)
    values = {**PRESETS[preset], **overrides}
    return AegisConfig(**{k: coerce(k, v) for k, v in values.items()})


def config_from_dict(values: dict[str, Any]) -> AegisConfig:
    """Inverse of `AegisConfig.to_dict` (for checkpoints and MLflow params)."""
    check_keys(values)
    return AegisConfig(**{k: coerce(k, v) for k, v in values.items()})


def check_keys(values: dict[str, Any]) -> None:
    known = _field_types()
    for key in values:
        if key not in known:
            raise ConfigError(f"unknown config field '{key}'; valid fields: {', '.join(known)}")


def coerce(name: str, value: Any) -> Any:
    """Turn a CLI string, TOML value or JSON value into the field's type."""
    kind = _field_types()[name]
    try:
        if kind is bool:
            if isinstance(value, str):
                low = value.strip().lower()
                if low in ("1", "true", "yes", "on"):
                    return True
                if low in ("0", "false", "no", "off"):
                    return False
                raise ValueError(value)
            return value
        if kind is int:
            if isinstance(value, bool):
                raise ValueError(value)
            if isinstance(value, float) and value.is_integer():
                return int(value)
            return int(value) if isinstance(value, str) else value
        if kind is float:
            if isinstance(value, bool):
                raise ValueError(value)
            return float(value) if isinstance(value, (str, int)) else value
        if kind == tuple[float, ...]:
            if isinstance(value, str):
                value = [v for v in value.replace(",", " ").split() if v]
            if isinstance(value, (int, float)) and not isinstance(value, bool):
                value = [value]
            return tuple(float(v) for v in value)
    except (TypeError, ValueError):
        raise ConfigError(f"config field '{name}' must be {_type_name(name)}, got {value!r}") from None
    return value


def field_docs() -> dict[str, str]:
    """Each field's docstring, read from the class source (attribute docstrings)."""
    return dict(_field_docs())


@cache
def _field_docs() -> tuple[tuple[str, str], ...]:
    tree = ast.parse(textwrap.dedent(inspect.getsource(AegisConfig)))
    body = tree.body[0].body  # type: ignore[attr-defined]
    docs = []
    for node, nxt in zip(body, body[1:]):
        if (isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name)
                and isinstance(nxt, ast.Expr) and isinstance(nxt.value, ast.Constant)):
            docs.append((node.target.id, " ".join(str(nxt.value.value).split())))
    return tuple(docs)


@cache
def _field_types() -> dict[str, Any]:
    hints = typing.get_type_hints(AegisConfig)
    return {f.name: hints[f.name] for f in fields(AegisConfig)}


def _is_instance(value: Any, kind: Any) -> bool:
    if kind is float:
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    if kind is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if kind == tuple[float, ...]:
        return isinstance(value, tuple) and all(_is_instance(v, float) for v in value)
    return isinstance(value, kind)


def _type_name(name: str) -> str:
    kind = _field_types()[name]
    return {bool: "a boolean", int: "an integer", float: "a number", str: "a string"}.get(
        kind, "a list of numbers")


__all__ = ["AegisConfig", "PRESETS", "make_config", "config_from_dict", "field_docs",
           "fields_added_later"]
