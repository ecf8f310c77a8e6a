"""Atomic checkpoints of plain state dicts, and the process-wide RNG states they must carry.

``save_checkpoint`` writes to a temporary file in the target's folder, fsyncs it, renames it over
the target with ``os.replace`` (atomic on POSIX) and fsyncs the folder, so a process killed at any
moment leaves either the previous checkpoint or the new one, never a torn file.
``load_checkpoint`` uses ``torch.load(weights_only=True)``: only tensors and plain Python
containers/numbers/strings are accepted, which is why RNG states are stored as tensors and lists.

A checkpoint file is torch's zip followed by a trailer, ``MAGIC`` and the sha256 of the zip:
torch's loader reads past the trailer, and ``load_checkpoint`` refuses a file whose bytes no
longer match it, because bytes overwritten inside a tensor's data load without any error. A
file that cannot be read raises :class:`UnreadableCheckpoint` naming it; the training loops set
such a file aside (:func:`set_aside`) and continue from the other generation or the start.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import logging
import os
import pickle  # only for its exception class: nothing here unpickles
import random
import tempfile
import warnings
from pathlib import Path
from typing import IO, Any, cast

import numpy as np
import torch

from cabi_core.storage.faults import fault_point

log = logging.getLogger("cabi.checkpoint")

MAGIC = b"\0cabi-sha256\0"


class UnreadableCheckpoint(ValueError):
    """A checkpoint file that does not load: truncated, overwritten, or not a checkpoint."""


class _Hashing:
    """A file that hashes what is written to it (torch.save needs only ``write``)."""

    def __init__(self, f: Any) -> None:
        self.f, self.sha256 = f, hashlib.sha256()

    def write(self, data: bytes) -> int:
        self.sha256.update(data)
        return self.f.write(data)

    def flush(self) -> None:
        self.f.flush()


def save_checkpoint(obj: dict[str, Any], path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            hashing = _Hashing(f)
            torch.save(obj, cast(IO[bytes], hashing))  # only write and flush are called
            f.write(MAGIC + hashing.sha256.digest())
            f.flush()
            os.fsync(f.fileno())
        fault_point("checkpoint")
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    dir_fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)
    return path


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    """The checkpoint's dict; :class:`UnreadableCheckpoint` (naming the file) if its bytes do not
    match their checksum or do not load. A file without the trailer (written before it existed)
    is loaded unchecked."""
    path = Path(path)
    data = path.read_bytes()
    trailer = len(MAGIC) + 32
    if data[-trailer:-32] == MAGIC:
        if hashlib.sha256(data[:-trailer]).digest() != data[-32:]:
            raise UnreadableCheckpoint(f"{path} does not match its checksum")
        data = data[:-trailer]
    try:
        with warnings.catch_warnings():  # torch warns about a foreign pickle's protocol before refusing it
            warnings.simplefilter("ignore")
            state = torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as err:
        # torch's message advises loading with weights_only=False, which would run the file's code
        raise UnreadableCheckpoint(f"{path} is not a checkpoint (its bytes are not plain tensors and numbers)") from err
    except Exception as err:  # a truncated zip, a missing record
        first = (str(err).strip().splitlines() or [""])[0][:200]  # torch's messages run to paragraphs
        raise UnreadableCheckpoint(f"{path} cannot be read ({type(err).__name__}: {first})") from err
    if not isinstance(state, dict):
        raise UnreadableCheckpoint(f"{path} holds a {type(state).__name__}, not a checkpoint")
    return state


def previous_generation(path: str | Path) -> Path:
    """Where a checkpoint's previous generation is kept (the stacked-seed loop keeps two)."""
    path = Path(path)
    return path.with_name(path.name + ".prev")


def set_aside(path: Path, reason: str, why: str, then: str = "") -> Path:
    """Rename a checkpoint that must not be continued to ``<file>.<reason>``, with a warning
    saying why and ``then``, what the run does instead; it stays for inspection (one per
    generation and reason: a later one replaces it)."""
    aside = path.with_name(f"{path.name}.{reason}")
    os.replace(path, aside)
    log.warning("%s: set aside as %s%s", why, aside, f"; {then}" if then else "")
    return aside


def global_rng_state() -> dict[str, Any]:
    """torch's CPU generator, Python's ``random`` and numpy's legacy global RNG."""
    version, internal, gauss = random.getstate()
    legacy = cast(tuple[str, np.ndarray, int, int, float], np.random.get_state())  # legacy=True: the tuple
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
    legacy = cast(tuple[str, np.ndarray, int, int, float], np.random.RandomState(seed % 2**32).get_state())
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
    return cast(dict[str, Any], rng.bit_generator.state)


def set_generator_state(rng: np.random.Generator, state: dict[str, Any]) -> None:
    rng.bit_generator.state = state
