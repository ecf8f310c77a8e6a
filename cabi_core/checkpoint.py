"""Atomic checkpoints of plain state dicts, and the process-wide RNG states they must carry.

``save_checkpoint`` writes to a temporary file in the target's folder, fsyncs it, renames it over
the target with ``os.replace`` (atomic on POSIX) and fsyncs the folder, so a process killed at any
moment leaves either the previous checkpoint or the new one, never a torn file.
``load_checkpoint`` uses ``torch.load(weights_only=True)``: only tensors and plain Python
containers/numbers/strings are accepted, which is why RNG states are stored as tensors and lists.
"""

from __future__ import annotations

import os
import random
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import torch

from cabi_core.faults import fault_point


def save_checkpoint(obj: dict[str, Any], path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            torch.save(obj, f)
            f.flush()
            os.fsync(f.fileno())
        fault_point("checkpoint")
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    dir_fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)
    return path


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    return torch.load(Path(path), map_location="cpu", weights_only=True)


def global_rng_state() -> dict[str, Any]:
    """torch's CPU generator, Python's ``random`` and numpy's legacy global RNG."""
    version, internal, gauss = random.getstate()
    legacy = np.random.get_state()
    return {
        "torch": torch.get_rng_state(),
        "python": [version, list(internal), gauss],
        "numpy_legacy": [legacy[0], torch.from_numpy(legacy[1].astype(np.int64)), *legacy[2:]],
    }


def seeded_rng_state(seed: int, torch_state: torch.Tensor) -> dict[str, Any]:
    """What :func:`global_rng_state` holds right after ``training.seed_everything(seed)``, with
    ``torch_state`` for torch's part, computed without touching the process's RNGs. A stacked
    seed (which draws from its own generator) writes this, so its checkpoint is the one a
    single-seed run would have written."""
    version, internal, gauss = random.Random(seed).getstate()
    legacy = np.random.RandomState(seed % 2**32).get_state()
    return {
        "torch": torch_state.clone(),
        "python": [version, list(internal), gauss],
        "numpy_legacy": [legacy[0], torch.from_numpy(legacy[1].astype(np.int64)), *legacy[2:]],
    }


def set_global_rng_state(state: dict[str, Any]) -> None:
    torch.set_rng_state(state["torch"])
    version, internal, gauss = state["python"]
    random.setstate((version, tuple(internal), gauss))
    name, keys, pos, has_gauss, cached = state["numpy_legacy"]
    np.random.set_state((name, keys.numpy().astype(np.uint32), pos, has_gauss, cached))


def generator_state(rng: np.random.Generator) -> dict[str, Any]:
    """A numpy Generator's bit-generator state (plain dict of ints/strings)."""
    return rng.bit_generator.state


def set_generator_state(rng: np.random.Generator, state: dict[str, Any]) -> None:
    rng.bit_generator.state = state
