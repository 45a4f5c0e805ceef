"""precision = 'auto' takes bf16 only where the device runs it natively."""

from __future__ import annotations

import torch

from aegis.learner.agent import AegisAgent, AgentSpec
from aegis.config import make_config
from aegis.learner.hardware import cpu_flags, native_bf16, resolve_precision

CPU = torch.device("cpu")
AMX = frozenset({"avx2", "avx512f", "amx_tile", "amx_bf16"})
AVX2 = frozenset({"avx", "avx2", "fma"})


def test_cpu_flags_read_from_cpuinfo(tmp_path):
    info = tmp_path / "cpuinfo"
    info.write_text("processor\t: 0\nmodel name\t: X\nflags\t\t: fpu avx2 amx_bf16\n\nprocessor\t: 1\n")
    assert cpu_flags(str(info)) == frozenset({"fpu", "avx2", "amx_bf16"})
    assert cpu_flags(str(tmp_path / "missing")) == frozenset()


def test_native_bf16_by_cpu_flags():
    assert native_bf16(CPU, AMX) == (True, "the CPU has amx_bf16")
    assert native_bf16(CPU, frozenset({"avx512_bf16"}))[0] is True
    ok, why = native_bf16(CPU, AVX2)
    assert not ok and "emulated" in why


def test_auto_resolves_by_hardware():
    assert resolve_precision("auto", CPU, AMX)[0] == "bf16"
    assert resolve_precision("auto", CPU, AVX2)[0] == "fp32"
    assert resolve_precision("fp32", CPU, AMX) == ("fp32", "precision = 'fp32'")


def test_explicit_bf16_is_kept_but_warned_where_emulated():
    precision, why = resolve_precision("bf16", CPU, AVX2)
    assert precision == "bf16" and "slower than fp32" in why
    assert "slower" not in resolve_precision("bf16", CPU, AMX)[1]


def test_presets_default_to_auto_and_the_agent_follows_this_machine():
    assert make_config("cpu").precision == "auto" and make_config("paper").precision == "auto"
    spec = AgentSpec(obs_dim=3, act_dim=2, action_low=(-1.0, -1.0), action_high=(1.0, 1.0),
                     budget_cap=100.0, reward_low=0.0, reward_high=1.0)
    assert make_config("smoke").precision == "fp32" and make_config("toy").precision == "fp32"
    agent = AegisAgent(make_config("cpu", critic_ensemble=1), spec)
    assert agent.bf16 == native_bf16(CPU)[0]
    assert agent.precision == ("bf16" if agent.bf16 else "fp32")
