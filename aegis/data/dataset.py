"""An offline dataset in memory, with DSRL's keys.

DSRL casts every array to float32 and squeezes (N, 1) arrays to (N,); so does `from_arrays`.
Episodes end where `terminals` or `timeouts` is set (and at the end of the data).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from aegis.errors import DataError

KEYS = ("observations", "next_observations", "actions", "rewards", "costs", "terminals",
        "timeouts")
VECTOR_KEYS = ("observations", "next_observations", "actions")


@dataclass(frozen=True)
class OfflineDataset:
    observations: np.ndarray
    next_observations: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    costs: np.ndarray
    terminals: np.ndarray
    timeouts: np.ndarray

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray], source: str = "dataset") -> OfflineDataset:
        """Build from a dict with DSRL's keys (extra keys are ignored), checking each array."""
        missing = [k for k in KEYS if k not in arrays]
        if missing:
            raise DataError(f"{source}: missing key '{missing[0]}' (DSRL needs {', '.join(KEYS)})")
        values = {}
        for key in KEYS:
            arr = np.asarray(arrays[key])
            if key in VECTOR_KEYS:
                if arr.ndim == 1:
                    arr = arr[:, None]
                if arr.ndim != 2:
                    raise DataError(f"{source}: '{key}' must be 2-D (N, dim), got shape {arr.shape}")
            else:
                if arr.ndim == 2 and arr.shape[1] == 1:
                    arr = arr[:, 0]
                if arr.ndim != 1:
                    raise DataError(f"{source}: '{key}' must be 1-D (N,), got shape {arr.shape}")
            if not np.issubdtype(arr.dtype, np.number) and arr.dtype != np.bool_:
                raise DataError(f"{source}: '{key}' must be numeric, got dtype {arr.dtype}")
            values[key] = arr.astype(np.float32)
        lengths = {k: len(v) for k, v in values.items()}
        if len(set(lengths.values())) != 1:
            first = lengths["observations"]
            bad = next(k for k, n in lengths.items() if n != first)
            raise DataError(f"{source}: '{bad}' has {lengths[bad]} rows but 'observations' has {first}")
        if lengths["observations"] == 0:
            raise DataError(f"{source}: the dataset has no transitions")
        for key, arr in values.items():
            if not np.isfinite(arr).all():
                row = int(np.argwhere(~np.isfinite(arr))[0][0])
                raise DataError(f"{source}: '{key}' holds NaN or inf (first at row {row})")
        if values["observations"].shape[1] != values["next_observations"].shape[1]:
            raise DataError(f"{source}: 'next_observations' has {values['next_observations'].shape[1]} "
                            f"columns but 'observations' has {values['observations'].shape[1]}")
        return cls(**values)

    def to_arrays(self) -> dict[str, np.ndarray]:
        return {k: getattr(self, k) for k in KEYS}

    def __len__(self) -> int:
        return len(self.rewards)

    @property
    def obs_dim(self) -> int:
        return self.observations.shape[1]

    @property
    def act_dim(self) -> int:
        return self.actions.shape[1]

    def episode_ends(self) -> np.ndarray:
        """Index one past the last transition of each episode."""
        done = (self.terminals > 0) | (self.timeouts > 0)
        ends = np.flatnonzero(done) + 1
        if len(ends) == 0 or ends[-1] != len(self):
            ends = np.append(ends, len(self))
        return ends

    def episode_returns(self, values: np.ndarray, gamma: float = 1.0) -> np.ndarray:
        """Per-episode sum of gamma^t * values[t] (gamma = 1: undiscounted)."""
        ends = self.episode_ends()
        starts = np.concatenate([[0], ends[:-1]])
        out = np.empty(len(ends), dtype=np.float64)
        for i, (a, b) in enumerate(zip(starts, ends)):
            out[i] = np.sum(values[a:b].astype(np.float64) * gamma ** np.arange(b - a))
        return out

    def reward_returns(self, gamma: float = 1.0) -> np.ndarray:
        return self.episode_returns(self.rewards, gamma)

    def cost_returns(self, gamma: float = 1.0) -> np.ndarray:
        return self.episode_returns(self.costs, gamma)
