"""The one in-memory currency of the library: a batch of (s, a, r, s', done) transitions.

Every producer (D4RL reader, RiskWorld collector, imagination) and every consumer (dynamics
fitting, CVAE fitting, learners) speaks this type, so shapes and dtypes are checked once, here.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

FIELDS = ("observations", "actions", "rewards", "next_observations", "terminals")


class RowDims:
    """``len``, ``obs_dim`` and ``act_dim`` of a type with ``observations`` (N, obs_dim) and
    ``actions`` (N, act_dim): transitions and raw dataset rows alike."""

    if TYPE_CHECKING:  # what the subclasses provide
        observations: np.ndarray
        actions: np.ndarray

    def __len__(self) -> int:
        return len(self.observations)

    @property
    def obs_dim(self) -> int:
        return self.observations.shape[1]

    @property
    def act_dim(self) -> int:
        return self.actions.shape[1]


@dataclass(frozen=True)
class Transitions(RowDims):
    """Aligned float32 arrays; ``rewards`` and ``terminals`` are 1-D, the rest (N, dim).

    ``extras`` holds optional per-transition columns (e.g. imagination provenance, timeouts)
    that travel with the rows through ``take`` and ``concat``.
    """

    observations: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    next_observations: np.ndarray
    terminals: np.ndarray
    extras: Mapping[str, np.ndarray] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for name in FIELDS:
            object.__setattr__(self, name, np.asarray(getattr(self, name), dtype=np.float32))
        n = len(self.observations)
        if self.observations.ndim != 2 or self.next_observations.shape != self.observations.shape:
            raise ValueError(
                f"observations {self.observations.shape} and next_observations "
                f"{self.next_observations.shape} must be equal (N, obs_dim) arrays"
            )
        if self.actions.ndim != 2 or len(self.actions) != n:
            raise ValueError(f"actions {self.actions.shape} must be (N={n}, act_dim)")
        for name in ("rewards", "terminals"):
            arr = getattr(self, name)
            if arr.shape != (n,):
                raise ValueError(f"{name} {arr.shape} must be ({n},)")
        extras = {k: np.asarray(v) for k, v in self.extras.items()}
        for k, v in extras.items():
            if len(v) != n:
                raise ValueError(f"extra column {k!r} has {len(v)} rows, expected {n}")
        object.__setattr__(self, "extras", extras)

    def arrays(self) -> dict[str, np.ndarray]:
        """All columns, core fields first, as a flat name → array mapping (for storage)."""
        out = {name: getattr(self, name) for name in FIELDS}
        out.update(self.extras)
        return out

    def take(self, index: np.ndarray | slice) -> Transitions:
        """Rows selected by an index array, boolean mask or slice."""
        return _from_columns(
            [getattr(self, name)[index] for name in FIELDS],
            extras={k: v[index] for k, v in self.extras.items()},
        )

    @staticmethod
    def from_arrays(arrays: Mapping[str, np.ndarray]) -> Transitions:
        """Inverse of ``arrays``: core fields by name, every other column becomes an extra."""
        missing = [name for name in FIELDS if name not in arrays]
        if missing:
            raise KeyError(f"missing transition columns: {missing}")
        extras = {k: np.asarray(v) for k, v in arrays.items() if k not in FIELDS}
        return _from_columns([arrays[name] for name in FIELDS], extras=extras)

    @staticmethod
    def concat(parts: list[Transitions]) -> Transitions:
        """Row-wise concatenation; extras are kept only when every part has them."""
        if not parts:
            raise ValueError("concat needs at least one Transitions")
        common = set(parts[0].extras)
        for p in parts[1:]:
            common &= set(p.extras)
        return _from_columns(
            [np.concatenate([getattr(p, name) for p in parts]) for name in FIELDS],
            extras={k: np.concatenate([p.extras[k] for p in parts]) for k in sorted(common)},
        )


def _from_columns(columns: list[np.ndarray], extras: Mapping[str, np.ndarray]) -> Transitions:
    """``Transitions`` from the core columns in ``FIELDS`` order."""
    observations, actions, rewards, next_observations, terminals = columns
    return Transitions(observations, actions, rewards, next_observations, terminals, extras=extras)
