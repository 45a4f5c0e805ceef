"""The AEGIS agent: critics, diffusion policy, and `update(batch)` = Algorithm 1's loop body.

IDQL-Sauté is a switch on the same agent: it trains no feasibility critics, penalizes negative
remaining budgets instead of V_f(s) > delta, weights every action (no feasibility mask) and picks
the highest-Q_r candidate. The switch is resolved once, in the constructor.

Documented choices beyond the paper:
- Q ensembles of `critic_ensemble` members: Q_r takes the min (clipped double Q, pessimistic in
  reward); Q_f takes the mean. Its backup already leans worst-case through alpha, and a max over
  members would add a bias that the backup compounds over 1/(1-gamma) steps (measured on
  HalfCheetah: V_f on zero-cost episodes 5.8 with max, 4.6 with mean, after 4k steps).
  The V losses read Polyak-averaged target copies of the Q networks, as IQL does; the Q losses
  bootstrap from the online V networks.
- The noise model is trained online and an EMA copy (rate `actor_ema_tau`) samples actions.
- Actions are scaled to [-1, 1]; the budget enters every network as delta / cap, clipped to
  [-1, 1] (budgets below -cap carry no extra information: every action is infeasible there).
"""

from __future__ import annotations

import contextlib
import copy
import logging
import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from aegis.action_scaling import to_bounds, to_unit
from aegis.learner import losses
from aegis.learner.budget import budget_transition
from aegis.config import AegisConfig
from aegis.learner.diffusion import ddpm_sample, noise_actions, vp_beta_schedule
from aegis.learner.hardware import resolve_precision
from aegis.learner.networks import NoiseModel, StateActionValue, StateValue, polyak_update
from aegis.learner.selection import selection_details

log = logging.getLogger(__name__)


LOG_BUDGET_RANGE = 1000.0
"""budget_sampling 'mixed': the log-uniform half spans [cap / LOG_BUDGET_RANGE, cap]."""
EXHAUSTED_SHARE = 16
"""negative_budget 'exhausted': one hindsight budget in EXHAUSTED_SHARE is drawn below 0."""
EXHAUSTED = -1.0
"""The budget code of every delta < 0 under negative_budget 'exhausted'."""


@dataclass(frozen=True)
class AgentSpec:
    """What the agent must know about its data, fixed when training starts."""

    obs_dim: int
    act_dim: int
    action_low: tuple[float, ...]
    action_high: tuple[float, ...]
    budget_cap: float
    """Cap of eq. 2 and upper bound of Q_f: cost_bound / (1 - gamma)."""
    reward_low: float
    """Smallest and largest per-step (normalized) reward in the data."""
    reward_high: float
    reward_scale: float = 1.0
    """Rewards were multiplied by this before training (see `reward_normalization`)."""
    obs_mean: tuple[float, ...] = ()
    """Observations are standardized as (obs - obs_mean) / obs_std; empty: left as they are."""
    obs_std: tuple[float, ...] = ()

    def to_dict(self) -> dict:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in self.__dict__.items()}

    @classmethod
    def from_dict(cls, d: dict) -> AgentSpec:
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})


@dataclass(frozen=True)
class Batch:
    """Transitions with normalized actions and rewards, all float32 tensors of B rows."""

    obs: torch.Tensor
    act: torch.Tensor
    reward: torch.Tensor
    cost: torch.Tensor
    next_obs: torch.Tensor
    terminal: torch.Tensor


@dataclass(frozen=True)
class Decision:
    """The actions `AegisAgent.decide` took for E rows, and how (numpy arrays of E rows)."""

    actions: np.ndarray
    fallback: np.ndarray
    """No candidate had Q_f <= delta: the smallest-Q_f one was taken (appendix D)."""
    min_q_f: np.ndarray
    """The smallest Q_f among the candidates (NaN for IDQL-Sauté)."""
    disagree: np.ndarray
    """Q_r's pick differs from the first feasible candidate (the policy's own sample)."""
    v_f: np.ndarray
    """V_f(s) of the row's state (NaN for IDQL-Sauté)."""
    q_f: np.ndarray | None = None
    """Q_f of the chosen candidate as the filter read it (NaN for IDQL-Sauté)."""
    q_r: np.ndarray | None = None
    """Q_r of the chosen candidate (ensemble min), in the training reward's units."""


class AegisAgent(nn.Module):
    def __init__(self, cfg: AegisConfig, spec: AgentSpec, device: str | torch.device = "cpu"):
        super().__init__()
        self.cfg, self.spec, self.device = cfg, spec, torch.device(device)
        self.feasibility = cfg.method == "aegis"
        obs, act, h, layers, k = spec.obs_dim, spec.act_dim, cfg.critic_hidden, cfg.critic_layers, cfg.critic_ensemble
        ln = cfg.critic_layer_norm
        if self.feasibility:
            self.q_f = StateActionValue(obs + act, h, layers, k, ln)
            self.q_f_target = copy.deepcopy(self.q_f).requires_grad_(False)
            self.v_f = StateValue(obs, h, layers, ln)
        budget_inputs = 3 if cfg.budget_margin else 1
        self.q_r = StateActionValue(obs + budget_inputs + act, h, layers, k, ln)
        self.q_r_target = copy.deepcopy(self.q_r).requires_grad_(False)
        self.v_r = StateValue(obs + budget_inputs, h, layers, ln)
        self.actor = NoiseModel(obs, act, cfg.actor_hidden, cfg.actor_blocks, cfg.actor_dropout, cfg.time_dim)
        self.actor_ema = copy.deepcopy(self.actor).requires_grad_(False).eval()
        self.schedule = vp_beta_schedule(cfg.diffusion_steps)
        self.to(self.device)
        trained = ["q_r", "v_r"] + (["q_f", "v_f"] if self.feasibility else []) + (["actor"] if cfg.train_actor else [])
        self.optimizers = {name: torch.optim.Adam(getattr(self, name).parameters(), lr=cfg.learning_rate, fused=True)
                           for name in trained}
        # Range of any discounted sum of augmented rewards: the bound of eq. 19's target.
        horizon = 1.0 / (1.0 - cfg.gamma)
        self.q_r_low = (spec.reward_low - cfg.penalty) * horizon
        self.q_r_high = spec.reward_high * horizon
        self._obs_mean = torch.tensor(spec.obs_mean or (0.0,) * obs, dtype=torch.float32, device=self.device)
        self._obs_std = torch.tensor(spec.obs_std or (1.0,) * obs, dtype=torch.float32, device=self.device)
        self._low = torch.tensor(spec.action_low, dtype=torch.float32, device=self.device)
        self._high = torch.tensor(spec.action_high, dtype=torch.float32, device=self.device)
        self.precision, why = resolve_precision(cfg.precision, self.device)
        log.info(why)
        self.bf16 = self.precision == "bf16"
        self._autocast = (lambda: torch.autocast(self.device.type, dtype=torch.bfloat16)) \
            if self.bf16 else contextlib.nullcontext
        self.sample_generator = torch.Generator(device=self.device).manual_seed(cfg.seed)
        self._check_generator = torch.Generator(device=self.device).manual_seed(cfg.seed)
        self.pick_generator = torch.Generator().manual_seed(cfg.seed)  # candidate_pick = 'weighted'
        self.eager_losses = {"reward": self._reward_losses, "actor": self._actor_loss}
        if self.feasibility:
            self.eager_losses["feasibility"] = self._feasibility_losses
        self.loss_blocks = dict(self.eager_losses)
        self.compiled_sampler = None
        """The EMA noise model's compiled forward, once `compile_acting` ran (not a submodule,
        so checkpoints do not change)."""

    # ---- helpers ---------------------------------------------------------------------------

    def budget_code(self, delta: torch.Tensor) -> torch.Tensor:
        """The budget as the networks see it, in [-1, 1]: delta / cap ('linear'), or
        sign(delta) log(1 + |delta|) / log(1 + cap) ('log', which spreads the small budgets
        where evaluation starts and where V_f varies: delta = 2 and 5 are 0.24 and 0.39
        apart from 0.02 and 0.05)."""
        if self.cfg.budget_encoding == "log":
            code = torch.sign(delta) * torch.log1p(delta.abs()) / math.log1p(self.spec.budget_cap)
        else:
            code = delta / self.spec.budget_cap
        if self.cfg.negative_budget == "exhausted":
            code = torch.where(delta < 0, torch.full_like(code, EXHAUSTED), code)
        return code.clamp(-1.0, 1.0).unsqueeze(-1)

    def reward_budget_inputs(self, obs: torch.Tensor, delta: torch.Tensor,
                             v_f: torch.Tensor | None = None) -> torch.Tensor:
        """What Q_r and V_r see of the budget: its code, and with `budget_margin` also whether
        eq. 10's penalty fires, 1{V_f(s) > delta}, and the margin (delta - V_f(s)) / cap.

        Q_r falls by up to n / (1 - gamma) where V_f(s) crosses delta, a cliff whose place
        depends on s; given the indicator, the critic need not learn where it is. For
        IDQL-Sauté the penalty fires at delta < 0, so V_f is taken as 0. `v_f`: V_f(obs)
        where the caller has it already.
        """
        code = self.budget_code(delta)
        if not self.cfg.budget_margin:
            return code
        if v_f is None:
            v_f = self.v_f(obs) if self.feasibility else torch.zeros_like(delta)
        margin = ((delta - v_f) / self.spec.budget_cap).clamp(-1.0, 1.0).unsqueeze(-1)
        return torch.cat([code, (v_f > delta).to(code.dtype).unsqueeze(-1), margin], dim=-1)

    def sample_budgets(self, rows: int) -> torch.Tensor:
        """delta ~ U(0, 1/(1-gamma)) (Algorithm 1, line 5); with budget_sampling 'mixed' the
        second half of the rows log-uniform on [cap / 1000, cap] instead. With negative_budget
        'exhausted' every EXHAUSTED_SHARE-th row is -1 instead (any delta < 0 reads the same)."""
        cap = self.spec.budget_cap
        u = torch.rand(rows, device=self.device)
        if self.cfg.budget_sampling == "uniform":
            delta = u * cap
        else:
            half = rows // 2
            low = math.log(cap / LOG_BUDGET_RANGE)
            log_uniform = torch.exp(low + u[half:] * (math.log(cap) - low))
            delta = torch.cat([u[:half] * cap, log_uniform])
        if self.cfg.negative_budget == "exhausted":
            delta[::EXHAUSTED_SHARE] = -1.0
        return delta

    def feasibility_of(self, obs: torch.Tensor, act: torch.Tensor, delta: torch.Tensor) -> torch.Tensor:
        """The eq. 22/24 mask; all ones for IDQL-Sauté."""
        if not self.feasibility:
            return torch.ones_like(delta, dtype=torch.bool)
        return losses.feasible_action(self.q_f(obs, act).mean(0), self.v_f(obs), delta)

    @torch.no_grad()
    def denoising_weights(self, obs: torch.Tensor, act: torch.Tensor, delta: torch.Tensor,
                          bf16_mask: bool = False, bf16_advantage: bool = False):
        """(feasible, advantage, weight) of eq. 24 for dataset rows at budgets delta: the mask
        1{Q_f <= max(delta, V_f)}, A = Q_r - V_r and w = exp(beta A) on feasible rows.
        `bf16_mask` / `bf16_advantage` run the Q_f, V_f / Q_r, V_r forwards under bf16
        autocast (`aegis.learner.precision_check` measures what each changes)."""
        with self._critic_autocast(bf16_advantage):
            inputs = self.reward_budget_inputs(obs, delta)
            advantage = (self.q_r(obs, inputs, act).min(0).values - self.v_r(obs, inputs)).float()
        with self._critic_autocast(bf16_mask):
            feasible = self.feasibility_of(obs, act, delta)
        weight = losses.denoising_weight(advantage, feasible, self.cfg.beta, self.cfg.max_weight)
        if self.cfg.uniform_weights:
            weight = torch.ones_like(weight)
        return feasible, advantage, weight

    @torch.no_grad()
    def precision_figures(self, b: Batch) -> dict[str, float]:
        """What bf16 changes in the actor's mask on this batch (logged with the losses when the
        actor's mask runs in bf16): the share of rows whose decision flips."""
        if not (self.bf16 and self.feasibility):
            return {}
        # its own generator, so logging more or less often never changes the training draws
        delta = torch.rand(len(b.reward), generator=self._check_generator, device=self.device) * self.spec.budget_cap
        exact = self.feasibility_of(b.obs, b.act, delta)
        with self._critic_autocast(True):
            cheap = self.feasibility_of(b.obs, b.act, delta)
        return {"check/bf16_mask_flips": float((exact != cheap).float().mean())}

    def _critic_autocast(self, bf16: bool):
        return torch.autocast(self.device.type, dtype=torch.bfloat16) if bf16 else contextlib.nullcontext()

    def _step(self, names: tuple[str, ...], loss: torch.Tensor) -> None:
        """One gradient step of each named network on `loss`. The losses summed into it touch
        disjoint parameters (their targets are computed without gradients), so one backward
        pass gives each network the gradient of its own loss."""
        for name in names:
            self.optimizers[name].zero_grad(set_to_none=True)
        loss.backward()
        for name in names:
            self.optimizers[name].step()

    # ---- Algorithm 1 -----------------------------------------------------------------------

    def update(self, critic_batch: Batch | None, actor_batch: Batch | None = None) -> dict[str, torch.Tensor]:
        """One iteration of Algorithm 1; returns detached scalar metrics. Without a critic
        batch (past cfg.critic_steps) the critics and their targets stay as they are.

        Each block's losses are pure functions of the networks and the batch (`self.loss_blocks`,
        which `compile_step` may swap for compiled ones); the optimizer steps stay eager. The
        blocks run in Algorithm 1's order: the reward block reads the stepped Q_f and V_f, the
        actor block the stepped Q_r and V_r.
        """
        metrics: dict[str, torch.Tensor] = {}
        if critic_batch is not None and self.feasibility:
            q_loss, v_loss, m = self.loss_blocks["feasibility"](critic_batch)
            self._step(("q_f", "v_f"), q_loss + v_loss)
            metrics |= m
        if critic_batch is not None:
            q_loss, v_loss, m = self.loss_blocks["reward"](critic_batch)
            self._step(("q_r", "v_r"), q_loss + v_loss)
            metrics |= m
        if self.cfg.train_actor and actor_batch is not None:
            loss, m = self.loss_blocks["actor"](actor_batch)
            self._step(("actor",), loss)
            metrics |= m
        self._update_targets(critics=critic_batch is not None, actor=actor_batch is not None)
        return metrics

    def compile_step(self, compiler=None) -> None:
        """Swap the three loss blocks for compiled ones (`aegis.learner.compilation`), each falling back
        to eager, with one warning, if compiling fails. `compiler`: fn -> compiled fn."""
        from aegis.learner.compilation import FallbackCompiled

        self.loss_blocks = {name: FallbackCompiled(fn, f"training step ({name} losses)", compiler)
                            for name, fn in self.eager_losses.items()}

    def compile_acting(self, compiler=None) -> None:
        """Compile the EMA noise model's forward for `decide` (shapes dynamic: the number of
        live episodes changes as episodes end), falling back to eager like `compile_step`."""
        from aegis.learner.compilation import FallbackCompiled, compile_dynamic

        self.compiled_sampler = FallbackCompiled(self.actor_ema.forward, "acting (noise model)",
                                                 compiler or compile_dynamic)

    @property
    def step_compiled(self) -> bool:
        return any(getattr(fn, "active", False) for fn in self.loss_blocks.values())

    def _feasibility_losses(self, b: Batch):
        with torch.no_grad():
            target = losses.feasibility_q_target(b.cost, self.v_f(b.next_obs), self.cfg.gamma,
                                                 b.terminal, self.spec.budget_cap)
            q_f_target = self.q_f_target(b.obs, b.act).mean(0)
        q_f = self.q_f(b.obs, b.act)
        q_loss = losses.feasibility_q_loss(q_f, target, self.cfg.alpha)  # eq. 12
        v_f = self.v_f(b.obs)
        v_loss = losses.feasibility_value_loss(q_f_target, v_f, self.cfg.tau_f)  # eq. 15
        return q_loss, v_loss, {"loss/q_f": q_loss.detach(), "loss/v_f": v_loss.detach(),
                                "critic/q_f": q_f.detach().mean(), "critic/v_f": v_f.detach().mean()}

    def _reward_losses(self, b: Batch):
        delta = self.sample_budgets(len(b.reward))
        with torch.no_grad():
            v_f = self.v_f(b.obs) if self.feasibility else None
            inputs = self.reward_budget_inputs(b.obs, delta, v_f)
            if self.feasibility:
                reward = losses.augmented_reward(b.reward, v_f, delta, self.cfg.penalty)
            else:
                reward = losses.saute_reward(b.reward, delta, self.cfg.penalty)
            next_delta = budget_transition(delta, b.cost, self.cfg.gamma, self.spec.budget_cap)
            target = losses.reward_q_target(reward, self.v_r(b.next_obs, self.reward_budget_inputs(b.next_obs, next_delta)),
                                            self.cfg.gamma, b.terminal, self.q_r_low, self.q_r_high)
            q_r_target = self.q_r_target(b.obs, inputs, b.act).min(0).values
            feasible = self.feasibility_of(b.obs, b.act, delta)
        q_r = self.q_r(b.obs, inputs, b.act)
        q_loss = losses.reward_q_loss(q_r, target)  # eq. 18
        v_r = self.v_r(b.obs, inputs)
        v_loss = losses.reward_value_loss(q_r_target, v_r, self.cfg.tau_r, feasible,
                                          self.cfg.v_r_infeasible)  # eq. 20
        return q_loss, v_loss, {"loss/q_r": q_loss.detach(), "loss/v_r": v_loss.detach(),
                                "critic/q_r": q_r.detach().mean(), "critic/v_r": v_r.detach().mean(),
                                "critic/penalty_frac": (reward < b.reward).float().mean()}

    def _actor_loss(self, b: Batch):
        rows = len(b.reward)
        delta = self.sample_budgets(rows)  # hindsight budgets (eq. 23's D~)
        code = self.budget_code(delta)
        # bf16 for the mask's critics only: on trained HalfCheetah critics no mask decision of
        # 40,960 rows flipped, while bf16 Q_r, V_r moved 8-9% of the weight (precision_check).
        feasible, advantage, weight = self.denoising_weights(b.obs, b.act, delta, bf16_mask=self.bf16)
        k = torch.randint(1, self.schedule.steps + 1, (rows,), device=self.device)
        eps = torch.randn_like(b.act)
        with self._autocast():
            eps_pred = self.actor(noise_actions(b.act, k, eps, self.schedule), b.obs, code, k)
        loss = losses.weighted_denoising_loss(eps, eps_pred.float(), weight)  # eq. 23
        return loss, {"loss/actor": loss.detach(),
                      "actor/ess_frac": losses.effective_sample_fraction(weight),
                      "actor/clip_frac": (weight >= self.cfg.max_weight * (1 - 1e-6)).float().mean(),
                      "actor/feasible_frac": feasible.float().mean(),
                      "actor/advantage": advantage.mean()}

    def _update_targets(self, critics: bool = True, actor: bool = True) -> None:
        if critics:
            polyak_update(self.q_r_target, self.q_r, self.cfg.target_tau)
        if critics and self.feasibility:
            polyak_update(self.q_f_target, self.q_f, self.cfg.target_tau)
        if self.cfg.train_actor and actor:
            polyak_update(self.actor_ema, self.actor, self.cfg.actor_ema_tau)

    # ---- acting (appendix D) --------------------------------------------------------------

    def normalize_observations(self, obs: torch.Tensor) -> torch.Tensor:
        return (obs - self._obs_mean) / self._obs_std

    def normalize_actions(self, actions: torch.Tensor) -> torch.Tensor:
        return to_unit(actions, self._low, self._high)

    def unnormalize_actions(self, actions: torch.Tensor) -> torch.Tensor:
        return to_bounds(actions, self._low, self._high)

    @torch.no_grad()
    def act(self, observations: np.ndarray, budgets: np.ndarray) -> np.ndarray:
        """One action per row: N candidates from the EMA policy, then appendix D's choice."""
        return self.decide(observations, budgets).actions

    @torch.no_grad()
    def decide(self, observations: np.ndarray, budgets: np.ndarray) -> Decision:
        """`act` with what shows how each choice was made (the evaluator logs it).

        Every candidate of every row goes through each denoising step in one batched pass.
        """
        obs = self.normalize_observations(
            torch.as_tensor(observations, dtype=torch.float32, device=self.device))
        delta = torch.as_tensor(budgets, dtype=torch.float32, device=self.device)
        rows, n = obs.shape[0], self.cfg.num_candidates
        obs_n = obs.repeat_interleave(n, 0)
        code_n = self.budget_code(delta).repeat_interleave(n, 0)
        with self._autocast():
            cand = ddpm_sample(self.compiled_sampler or self.actor_ema, obs_n, code_n, self.spec.act_dim, self.schedule,
                               self.sample_generator).float()
        v_f = self.v_f(obs) if self.feasibility else None
        inputs_n = self.reward_budget_inputs(obs, delta, v_f).repeat_interleave(n, 0)
        q_r = self.q_r(obs_n, inputs_n, cand).min(0).values.view(rows, n)
        nan = np.full(rows, np.nan)
        if self.feasibility:
            q_f = self.selection_q_f(obs_n, cand).view(rows, n)
            choice = selection_details(q_r, q_f, delta, self.cfg.candidate_pick, self.cfg.beta,
                                       self.pick_generator)
            idx = choice.index
            details = dict(fallback=choice.fallback.cpu().numpy(), min_q_f=choice.min_q_f.cpu().numpy(),
                           disagree=choice.disagree.cpu().numpy(), v_f=v_f.cpu().numpy(),
                           q_f=q_f[torch.arange(rows, device=self.device), idx].cpu().numpy())
        else:  # no filter: the pick reads every candidate (q_r: select_highest_reward)
            everything = torch.full((rows,), torch.inf, device=self.device)
            idx = selection_details(q_r, torch.zeros_like(q_r), everything, self.cfg.candidate_pick,
                                    self.cfg.beta, self.pick_generator).index
            details = dict(fallback=np.zeros(rows, bool), min_q_f=nan, disagree=np.zeros(rows, bool),
                           v_f=nan, q_f=nan)
        at = torch.arange(rows, device=self.device)
        chosen = cand.view(rows, n, -1)[at, idx]
        return Decision(actions=self.unnormalize_actions(chosen).cpu().numpy(),
                        q_r=q_r[at, idx].float().cpu().numpy(), **details)

    def selection_q_f(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        """Q_f as appendix D's filter reads the ensemble (AegisConfig.q_f_select)."""
        members = self.q_f(obs, act)
        return members.amax(0) if self.cfg.q_f_select == "max" else members.mean(0)

    # ---- critics on raw data (calibration) ------------------------------------------------

    @torch.no_grad()
    def critic_q_f(self, observations: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """Q_f(s, a) as acting uses it (ensemble mean), for raw observations and actions."""
        obs, act = self._raw(observations, actions)
        return self.q_f(obs, act).mean(0).cpu().numpy()

    @torch.no_grad()
    def critic_q_r(self, observations: np.ndarray, budgets: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """Q_r(s, delta, a) as acting uses it (ensemble min), in the training reward's units."""
        obs, act = self._raw(observations, actions)
        inputs = self.reward_budget_inputs(obs, torch.as_tensor(budgets, dtype=torch.float32, device=self.device))
        return self.q_r(obs, inputs, act).min(0).values.cpu().numpy()

    @torch.no_grad()
    def training_reward(self, observations: np.ndarray, rewards: np.ndarray, budgets: np.ndarray) -> np.ndarray:
        """The reward Q_r is trained on: scaled, with eq. 10's penalty (Sauté's for the baseline)."""
        reward = torch.as_tensor(rewards, dtype=torch.float32, device=self.device) * self.spec.reward_scale
        delta = torch.as_tensor(budgets, dtype=torch.float32, device=self.device)
        if not self.feasibility:
            return losses.saute_reward(reward, delta, self.cfg.penalty).cpu().numpy()
        obs, _ = self._raw(observations, None)
        return losses.augmented_reward(reward, self.v_f(obs), delta, self.cfg.penalty).cpu().numpy()

    def _raw(self, observations: np.ndarray, actions: np.ndarray | None):
        obs = self.normalize_observations(torch.as_tensor(observations, dtype=torch.float32, device=self.device))
        if actions is None:
            return obs, None
        act = self.normalize_actions(torch.as_tensor(actions, dtype=torch.float32, device=self.device))
        return obs, act.clamp(-1.0, 1.0)

    # ---- checkpoints -----------------------------------------------------------------------

    def full_state(self) -> dict:
        return {"networks": self.state_dict(),
                "optimizers": {k: o.state_dict() for k, o in self.optimizers.items()},
                "sample_generator": self.sample_generator.get_state(),
                "pick_generator": self.pick_generator.get_state()}

    def adopt_actor(self, other: AegisAgent) -> None:
        """Act with `other`'s diffusion policy (its actor and EMA) beside this agent's critics,
        config and generators: an evaluation that tells a policy's drift from its critics'.
        Raises ValueError when the two actors differ in shape."""
        for name in ("actor", "actor_ema"):
            mine, theirs = getattr(self, name).state_dict(), getattr(other, name).state_dict()
            if {k: v.shape for k, v in mine.items()} != {k: v.shape for k, v in theirs.items()}:
                raise ValueError("the two checkpoints' actors differ in shape (task, actor_hidden "
                                 "or actor_blocks)")
        self.actor.load_state_dict(other.actor.state_dict())
        self.actor_ema.load_state_dict(other.actor_ema.state_dict())
        self.compiled_sampler = None

    def load_full_state(self, state: dict) -> None:
        self.load_state_dict(state["networks"])
        for k, o in self.optimizers.items():
            o.load_state_dict(state["optimizers"][k])
        self.sample_generator.set_state(state["sample_generator"])
        if "pick_generator" in state:  # checkpoints from before candidate_pick = 'weighted'
            self.pick_generator.set_state(state["pick_generator"])
