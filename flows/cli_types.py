"""Argument types for the command lines: a bad value is refused by argparse (one line, exit 2)
before anything starts, and the message names the setting."""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from pydantic import ValidationError

from cabi_core.hardware import usable_cores
from cabi_core.training.settings import SEED_MAX


def positive_int(text: str) -> int:
    value = _int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {value}")
    return value


def non_negative_int(text: str) -> int:
    value = _int(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be 0 or more, got {value}")
    return value


def seed_int(text: str) -> int:
    value = non_negative_int(text)
    if value > SEED_MAX:
        raise argparse.ArgumentTypeError(f"must be at most {SEED_MAX} (2**31 - 1), got {value}")
    return value


def thread_count(text: str) -> int:
    """Torch threads: more than the cores this process may run on only oversubscribe them (each
    thread spins on a core another needs), so such a count is refused rather than run slowly."""
    value = positive_int(text)
    cores = usable_cores()
    if value > cores:
        raise argparse.ArgumentTypeError(f"must be at most {cores}, the cores this process may use; got {value}")
    return value


def _int(text: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be an integer, got {text!r}") from None


def one_line(err: ValidationError) -> str:
    """Pydantic's errors as 'where: what; …' on one line, the setting first."""
    parts = []
    for e in err.errors():
        what = e["msg"].removeprefix("Value error, ")
        parts.append(f"{'.'.join(str(p) for p in e['loc'])}: {what}" if e["loc"] else what)
    return "; ".join(parts)


def error_line(err: Exception) -> str:
    """A refused setting as one line: pydantic's errors through :func:`one_line`, others as they say."""
    return one_line(err) if isinstance(err, ValidationError) else str(err)


def writable_folder(path: Path) -> None:
    """Create ``path`` and write a probe there (OSError if either fails), so a bad output
    folder is refused before any stage runs."""
    path.mkdir(parents=True, exist_ok=True)
    probe = path / f".write-test-{os.getpid()}"
    probe.write_bytes(b"")
    probe.unlink()
