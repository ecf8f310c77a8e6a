"""The η mix: mini-batches of ⌊η·N⌋ real and N − ⌊η·N⌋ imagined transitions.

η = 1 is the plain learner on the real data. Imagined rows always carry done = 0 (CABI never
predicts termination), whatever their stored ``terminals`` column says. Rows are drawn uniformly
with replacement from each source by one seeded ``numpy.random.Generator``, whose state is part
of the checkpoint so a resumed run draws the same batches.

The real count is floored, ``int(η · N)``, as the authors' code splits its batches (25 real rows
of 256 at η = 0.1, 179 at η = 0.7); the real rows come first in each batch, then the imagined ones.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch

from cabi_core.agents.base import Batch
from cabi_core.storage import store
from cabi_core.transitions import FIELDS, Transitions


def split_counts(eta: float, batch_size: int) -> tuple[int, int]:
    """(real, imagined) rows per batch: ``int(η · N)`` (the authors' floor) and the rest."""
    if not 0.0 <= eta <= 1.0:
        raise ValueError(f"eta must be in [0, 1], got {eta}")
    if batch_size < 1:
        raise ValueError(f"batch_size must be positive, got {batch_size}")
    n_real = int(eta * batch_size)
    return n_real, batch_size - n_real


def _as_tensors(t: Transitions, device: torch.device, zero_terminals: bool = False) -> dict[str, torch.Tensor]:
    out = {name: torch.from_numpy(np.ascontiguousarray(getattr(t, name))).to(device) for name in FIELDS}
    if zero_terminals:
        out["terminals"] = torch.zeros_like(out["terminals"])
    return out


class MixedSampler:
    """Draws η-mixed batches from a real and an (optional) imagined buffer. Both buffers are held
    on ``device`` (the learner's), so a batch is gathered there; the rows are drawn on the CPU."""

    def __init__(
        self,
        real: Transitions,
        imagined: Transitions | None,
        *,
        eta: float = 1.0,
        batch_size: int = 256,
        seed: int | np.random.Generator = 0,
        device: torch.device | None = None,
    ) -> None:
        self.device = device = device or torch.device("cpu")
        self.n_real, self.n_imagined = split_counts(eta, batch_size)
        self.eta, self.batch_size = eta, batch_size
        if len(real) == 0 and self.n_real:
            raise ValueError("the real buffer is empty")
        if self.n_imagined and (imagined is None or len(imagined) == 0):
            raise ValueError(
                f"eta={eta} asks for {self.n_imagined} imagined rows per batch, but no imagined transitions were given"
            )
        if imagined is not None and (imagined.obs_dim, imagined.act_dim) != (real.obs_dim, real.act_dim):
            raise ValueError("imagined transitions have other dimensions than the real ones")
        self.real = _as_tensors(real, device)
        self.imagined = (
            _as_tensors(imagined, device, zero_terminals=True) if self.n_imagined and imagined is not None else None
        )
        self.rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)

    def sample(self) -> Batch:
        parts = []
        if self.n_real:
            idx = torch.from_numpy(self.rng.integers(0, len(self.real["rewards"]), self.n_real)).to(self.device)
            parts.append({k: v.index_select(0, idx) for k, v in self.real.items()})
        if self.n_imagined:
            assert self.imagined is not None
            idx = torch.from_numpy(self.rng.integers(0, len(self.imagined["rewards"]), self.n_imagined)).to(self.device)
            parts.append({k: v.index_select(0, idx) for k, v in self.imagined.items()})
        cols = parts[0] if len(parts) == 1 else {k: torch.cat([p[k] for p in parts]) for k in FIELDS}
        return Batch(**cols)

    # RNG state as plain dicts/ints (torch.load(weights_only=True) accepts them).
    def state_dict(self) -> dict[str, Any]:
        return {"eta": self.eta, "batch_size": self.batch_size, "rng": self.rng.bit_generator.state}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if (state["eta"], state["batch_size"]) != (self.eta, self.batch_size):
            raise ValueError(f"sampler state is for eta={state['eta']}, batch={state['batch_size']}")
        self.rng.bit_generator.state = state["rng"]


def load_imagined(path: str | Path) -> Transitions:
    """Read an imagined buffer: a Zarr group with arrays observations, actions, rewards,
    next_observations, terminals (any other arrays in the group are ignored). A group whose
    attrs say ``complete: false`` (a stage that never committed) is refused."""
    group = store.open_root(path, mode="r")  # an s3:// buffer reached as the store roots are
    if group.attrs.get("complete") is False:
        raise ValueError(f"imagined buffer {path} is not committed (attrs complete: false)")
    missing = [name for name in FIELDS if name not in group]
    if missing:
        raise KeyError(f"imagined buffer {path} lacks arrays {missing}")
    cols = {name: np.asarray(group[name][...]) for name in FIELDS}
    for name in ("rewards", "terminals"):
        if cols[name].ndim == 2 and cols[name].shape[1] == 1:
            cols[name] = cols[name][:, 0]
    return Transitions.from_arrays(cols)
