"""Whether and how the training step runs compiled (`torch.compile`), with an eager fallback.

`compile = "auto"` compiles when compiling costs less than 2% of the run's expected time: the
trainer times its first eager steps, multiplies by the steps left, and compares that with
`COMPILE_SECONDS`, what compiling the three loss blocks took on this project's machines
(`benchmarks/train_step.py` prints it). A compiled block that fails (no C++ compiler for
inductor, an op it cannot trace) runs eager from then on, and says so once.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable

import torch

AUTO_SHARE = 0.02
"""'auto' compiles when the compile is expected to take less than this share of the run."""

COMPILE_SECONDS = {"cpu": 40.0, "cuda": 60.0}
"""Seconds to compile the training step's three loss blocks, forward and backward (measured
with an empty inductor cache; a warm cache in the same directory is several times faster)."""

PROBE_STEPS = 20
"""Eager steps the trainer times before 'auto' decides (after two warm-up steps)."""


def should_compile(setting: str, remaining_seconds: float | None, device_type: str) -> tuple[bool, str]:
    """(compile?, why) for the config's `compile` setting; `remaining_seconds` is the expected
    eager time of the rest of the run (None where it is not known yet)."""
    if setting == "on":
        return True, "compile = 'on'"
    if setting == "off":
        return False, "compile = 'off'"
    cost = COMPILE_SECONDS.get(device_type, max(COMPILE_SECONDS.values()))
    if not remaining_seconds or remaining_seconds <= 0:
        return False, "compile = 'auto': no steps left to pay for it"
    share = cost / remaining_seconds
    verdict = "on" if share < AUTO_SHARE else "off"
    return verdict == "on", (f"compile = 'auto' -> {verdict}: compiling (~{cost:.0f} s) would be "
                             f"{share:.1%} of the ~{remaining_seconds:.0f} s left eager "
                             f"({'under' if verdict == 'on' else 'over'} {AUTO_SHARE:.0%})")


class FallbackCompiled:
    """`fn` compiled (by `compiler`, torch.compile by default) on first call. If the compiled
    call raises and the eager one does not, the failure was the compiler's: warn once, with the
    reason, and run eager from then on. An error the eager call repeats is the caller's and
    propagates. `fn` must be free of side effects other than drawing random numbers, since a
    failed compiled call is redone eagerly."""

    def __init__(self, fn: Callable, label: str, compiler: Callable | None = None):
        self.fn, self.label = fn, label
        self.compiled = (compiler or _torch_compile)(fn)

    @property
    def active(self) -> bool:
        return self.compiled is not None

    def __call__(self, *args):
        if self.compiled is None:
            return self.fn(*args)
        try:
            return self.compiled(*args)
        except Exception as err:  # noqa: BLE001 - any compiler failure falls back, see above
            out = self.fn(*args)  # raises here if the error was not the compiler's
            self.compiled = None
            first_line = str(err).strip().splitlines()[0] if str(err).strip() else ""
            warnings.warn(f"{self.label} runs eager: compiling it failed ({type(err).__name__}: "
                          f"{first_line})", RuntimeWarning, stacklevel=2)
            return out


# Random draws inside a compiled graph stay torch's own ops on torch's generator: the compiled
# step then draws exactly the eager step's numbers (so the two can be compared, and a resumed
# run continues the same stream), and inductor's per-element RNG on CPU was slower than the
# bulk draws of `networks.BulkDropout`.
_OPTIONS = {"fallback_random": True}


def _torch_compile(fn: Callable) -> Callable:
    return torch.compile(fn, dynamic=False, options=_OPTIONS)


def compile_dynamic(fn: Callable) -> Callable:
    """For acting, where the batch is (live episodes) x N rows and episodes end at different steps."""
    return torch.compile(fn, dynamic=True, options=_OPTIONS)
