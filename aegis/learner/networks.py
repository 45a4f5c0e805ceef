"""Networks, built by composition: an ensemble of MLPs under the critic heads, and IDQL's
LN-ResNet noise model for the diffusion policy (appendix D)."""

from __future__ import annotations

import math
import warnings

import torch
from torch import nn
from torch.nn import functional as F


class EnsembleLinear(nn.Module):
    """K independent linear layers applied in one batched matmul: (K, B, i) -> (K, B, o)."""

    def __init__(self, members: int, in_features: int, out_features: int):
        super().__init__()
        self.weight = nn.Parameter(torch.empty(members, in_features, out_features))
        self.bias = nn.Parameter(torch.empty(members, 1, out_features))
        bound = 1.0 / math.sqrt(in_features)  # nn.Linear's default initialization
        nn.init.uniform_(self.weight, -bound, bound)
        nn.init.uniform_(self.bias, -bound, bound)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.baddbmm(self.bias, x, self.weight)


class EnsembleLayerNorm(nn.Module):
    """LayerNorm over features with a separate scale and shift per member: (K, B, d)."""

    def __init__(self, members: int, features: int):
        super().__init__()
        self.weight = nn.Parameter(torch.ones(members, 1, features))
        self.bias = nn.Parameter(torch.zeros(members, 1, features))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.addcmul(self.bias, F.layer_norm(x, x.shape[-1:]), self.weight)


class EnsembleMLP(nn.Module):
    """K ReLU MLPs of `layers` linear layers (layers - 1 hidden ones of width `hidden`) and a
    scalar output each; three layers is FISOR's (256, 256) critic. With `layer_norm`, each
    hidden layer is Linear -> LayerNorm -> ReLU (RLPD's critic): it bounds how far the
    features, and so the values, can move off the data's actions."""

    def __init__(self, members: int, in_features: int, hidden: int, layers: int,
                 layer_norm: bool = False):
        super().__init__()
        sizes = [in_features] + [hidden] * (layers - 1)
        self.hidden = nn.ModuleList(EnsembleLinear(members, a, b) for a, b in zip(sizes, sizes[1:]))
        self.norms = nn.ModuleList(EnsembleLayerNorm(members, hidden) for _ in self.hidden) \
            if layer_norm else None
        self.out = EnsembleLinear(members, hidden, 1)
        self.members = members

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x: (B, in) or (K, B, in) -> (K, B)."""
        if x.dim() == 2:
            x = x.unsqueeze(0).expand(self.members, -1, -1)
        for i, layer in enumerate(self.hidden):
            x = layer(x)
            x = F.relu(self.norms[i](x) if self.norms is not None else x)
        return self.out(x).squeeze(-1)


class StateActionValue(nn.Module):
    """An ensemble Q(s, [delta,] a) -> (K, B). Q_f takes no budget; Q_r takes the budget code."""

    def __init__(self, in_features: int, hidden: int, layers: int, members: int,
                 layer_norm: bool = False):
        super().__init__()
        self.net = EnsembleMLP(members, in_features, hidden, layers, layer_norm)

    def forward(self, *inputs: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat(inputs, dim=-1))


class StateValue(nn.Module):
    """V(s [, delta]) -> (B,)."""

    def __init__(self, in_features: int, hidden: int, layers: int, layer_norm: bool = False):
        super().__init__()
        self.net = EnsembleMLP(1, in_features, hidden, layers, layer_norm)

    def forward(self, *inputs: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat(inputs, dim=-1))[0]


def _mish_forward(x: torch.Tensor) -> torch.Tensor:
    n = torch.exp(x.clamp(max=20.0))  # mish(x) = x to bf16 precision beyond 20
    a = n * (n + 2.0)
    return x * a / (a + 2.0)


def _mish_backward(x: torch.Tensor, grad: torch.Tensor) -> torch.Tensor:
    n = torch.exp(x.clamp(max=20.0))
    a = n * (n + 2.0)
    t = a / (a + 2.0)  # tanh(softplus(x))
    return grad * (t + x * (1.0 - t * t) * n / (1.0 + n))


class _Kernels:
    """The two pointwise kernels, compiled by inductor on first use (one fused loop each),
    or eager where compiling is impossible (no C++ compiler): same numbers, slower."""

    def __init__(self):
        self.forward, self.backward = _mish_forward, _mish_backward
        self._compiled = False

    def compile(self) -> None:
        if self._compiled:
            return
        self._compiled = True
        try:
            fwd = torch.compile(_mish_forward, dynamic=True)
            bwd = torch.compile(_mish_backward, dynamic=True)
            probe = torch.zeros(4, dtype=torch.bfloat16)
            fwd(probe), bwd(probe, probe)
            self.forward, self.backward = fwd, bwd
        except Exception as err:  # inductor needs a C++ toolchain; fall back, never fail
            warnings.warn(f"bf16 mish runs eager ({type(err).__name__}: {err})", RuntimeWarning)


_KERNELS = _Kernels()


class _ExpMish(torch.autograd.Function):
    """mish(x) = x tanh(softplus(x)) = x a / (a + 2) with a = e^x (e^x + 2): one exp, no log
    or tanh. For bf16 on CPU, where torch's own mish kernel is several times slower."""

    @staticmethod
    def forward(ctx, x):
        ctx.save_for_backward(x)
        return _KERNELS.forward(x)

    @staticmethod
    def backward(ctx, grad):
        (x,) = ctx.saved_tensors
        return _KERNELS.backward(x, grad)


def mish(x: torch.Tensor) -> torch.Tensor:
    if torch.compiler.is_compiling():  # inductor fuses the one-exp form into its neighbours
        return _mish_forward(x)
    if x.dtype == torch.bfloat16 and x.device.type == "cpu":
        _KERNELS.compile()
        return _ExpMish.apply(x)
    return F.mish(x)


class FourierFeatures(nn.Module):
    """Learnable Fourier features of the diffusion step k: [cos(2 pi k W), sin(2 pi k W)]."""

    def __init__(self, dim: int):
        super().__init__()
        self.kernel = nn.Parameter(torch.randn(max(dim // 2, 1), 1) * 0.2)

    def forward(self, k: torch.Tensor) -> torch.Tensor:
        f = 2.0 * math.pi * k.unsqueeze(-1) @ self.kernel.T
        return torch.cat([torch.cos(f), torch.sin(f)], dim=-1)


_BITS = 16
_LEVELS = 1 << _BITS


class BulkDropout(nn.Module):
    """Dropout with its random bits drawn in bulk: one 64-bit draw gives four 16-bit lanes,
    each kept when it clears round(p 2^16) / 2^16, instead of one Bernoulli draw per element
    (6x cheaper on this CPU). The drop rate is p to within 2^-17, the kept values are scaled
    by 1 / (1 - that rate), and every call draws fresh bits from torch's generator."""

    def __init__(self, p: float):
        super().__init__()
        if not 0.0 <= p < 1.0:
            raise ValueError(f"dropout rate must lie in [0, 1), got {p}")
        self.dropped = round(p * _LEVELS)
        self.p = self.dropped / _LEVELS
        """The rate actually applied."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self.training or self.dropped == 0:
            return x
        # the multiply fuses into the compiled graph's next kernel; only the bits stay eager
        return x * self.keep(x) * (1.0 / (1.0 - self.p))

    @torch.compiler.disable  # eager, even inside a compiled step: inductor's bitcast of the
    def keep(self, x: torch.Tensor) -> torch.Tensor:  # lanes ran slower than this eager kernel
        """Which elements of x survive (a bool tensor of x's shape)."""
        n = x.numel()
        words = torch.randint(-(1 << 63), (1 << 63) - 1, ((n + 3) // 4,), dtype=torch.int64, device=x.device)
        lanes = words.view(torch.int16)[:n].view(x.shape)
        return lanes >= (self.dropped - _LEVELS // 2)


class LNResNetBlock(nn.Module):
    """x + Dense(mish(Dense_4x(LayerNorm(dropout(x))))) (IDQL's residual block)."""

    def __init__(self, hidden: int, dropout: float):
        super().__init__()
        self.dropout = BulkDropout(dropout)
        self.norm = nn.LayerNorm(hidden)
        self.expand = nn.Linear(hidden, 4 * hidden)
        self.contract = nn.Linear(4 * hidden, hidden)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.contract(mish(self.expand(self.norm(self.dropout(x)))))


class NoiseModel(nn.Module):
    """mu_phi(a_k, s, delta, k): predicts the noise in a noised action (eq. 23).

    Inputs are concatenated: noised action, state, time encoding, budget encoding (appendix D).
    """

    def __init__(self, obs_dim: int, act_dim: int, hidden: int = 256, blocks: int = 3,
                 dropout: float = 0.1, time_dim: int = 64):
        super().__init__()
        self.time = nn.Sequential(FourierFeatures(time_dim), nn.Linear(2 * max(time_dim // 2, 1), 2 * time_dim),
                                  nn.Mish(), nn.Linear(2 * time_dim, 2 * time_dim))
        self.inp = nn.Linear(act_dim + obs_dim + 2 * time_dim + 1, hidden)
        self.blocks = nn.Sequential(*(LNResNetBlock(hidden, dropout) for _ in range(blocks)))
        self.out = nn.Linear(hidden, act_dim)

    def forward(self, noised_action: torch.Tensor, obs: torch.Tensor, budget_code: torch.Tensor,
                k: torch.Tensor) -> torch.Tensor:
        x = torch.cat([noised_action, obs, self.time(k.to(obs.dtype)), budget_code], dim=-1)
        return self.out(mish(self.blocks(self.inp(x))))


@torch.no_grad()
def polyak_update(target: nn.Module, source: nn.Module, tau: float) -> None:
    """target <- (1 - tau) target + tau source (one fused call over all parameters)."""
    torch._foreach_lerp_(list(target.parameters()), list(source.parameters()), tau)
