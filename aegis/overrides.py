"""Overrides on the command line, written as Hydra's multirun users write them.

    aegis sweep FILE steps=20000 seed=0,1,2 alpha=0.5,0.9

`KEY=VALUE` sets a base field (replacing the file's value, or the file's axis of that key);
`KEY=V1,V2,...` makes KEY an axis (replacing the file's). A list-valued field takes brackets, whose
commas do not split: `eval_budgets=[1,2,4]` is one value, `eval_budgets=[1,2],[4]` an axis of two.
`preset=NAME` replaces the base preset. Values are read as the field's type (`coerce`), so
`alpha=0.5` and the file's `alpha = 0.5` make the same config and the same digest.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from aegis.errors import ConfigError


@dataclass(frozen=True)
class Override:
    text: str
    """As typed: `seed=0,1,2`."""
    key: str
    values: tuple[Any, ...]
    """The value (one), or the axis's values, each of the field's type."""
    axis: bool
    """A comma list: the key varies."""


def parse_overrides(items: Sequence[str], fail) -> tuple[Override, ...]:
    """Each `KEY=VALUE[,VALUE...]` checked for a known key and values of its type; a bad one goes
    through `fail(message)` (the file's one-line error), naming the override as typed."""
    from aegis.config import PRESETS, check_keys, coerce

    out: list[Override] = []
    for text in items:
        key, sep, raw = text.partition("=")
        key = key.strip()
        where = f"override '{text}'"
        if not sep or not key:
            fail(f"{where}: expected KEY=VALUE or KEY=V1,V2,...")
        if key in {o.key for o in out}:
            fail(f"{where}: '{key}' is overridden twice")
        parts = split_values(raw)
        if not parts or any(not p for p in parts):
            fail(f"{where}: an empty value")
        if key == "preset":
            if len(parts) > 1 or parts[0] not in PRESETS:
                fail(f"{where}: the preset must be one of {', '.join(PRESETS)} (one, not a list)")
            out.append(Override(text, key, (parts[0],), False))
            continue
        try:
            check_keys({key: None})
            values = tuple(coerce(key, _list_or_text(p)) for p in parts)
        except ConfigError as err:
            fail(f"{where}: {err}")
        if len(set(map(repr, values))) != len(values):
            fail(f"{where}: lists a value twice")
        out.append(Override(text, key, values, len(parts) > 1))
    return tuple(out)


def split_values(raw: str) -> list[str]:
    """`0.5,0.9` -> ['0.5', '0.9']; commas inside brackets do not split: `[1,2],[4]` -> 2 parts."""
    parts, depth, current = [], 0, ""
    for ch in raw:
        if ch == "[":
            depth += 1
        elif ch == "]":
            depth -= 1
        if ch == "," and depth == 0:
            parts.append(current.strip())
            current = ""
        else:
            current += ch
    parts.append(current.strip())
    return parts


def _list_or_text(part: str) -> Any:
    if part.startswith("[") and part.endswith("]"):
        return [v.strip() for v in part[1:-1].split(",") if v.strip()]
    return part
