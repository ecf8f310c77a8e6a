"""Zarr artefacts: named arrays plus JSON attrs in a group, committed by one final attrs update.

A group counts as done only when its attrs say ``complete: true`` (written last, after every
array), so a reader never mistakes a half-written group for a result. Model weights are stored
one array per tensor; transitions one array per column.
"""

from __future__ import annotations

import hashlib
import json
import logging
import platform
import socket
import time
import uuid
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import zarr

from cabi_core.faults import fault_point
from cabi_core.transitions import Transitions

log = logging.getLogger("cabi.store")


def open_root(path: str | Path, mode: str = "a") -> zarr.Group:
    """The root group of a store; a local path or an fsspec URL."""
    return zarr.open_group(str(path), mode=mode)


def begin_group(root: zarr.Group, name: str) -> zarr.Group:
    """Wipe ``name`` and mark it incomplete before any array is written."""
    if name in root:
        del root[name]
    group = root.require_group(name)
    group.attrs.update({"complete": False})
    fault_point("begin")
    return group


def commit_group(group: zarr.Group, attrs: Mapping[str, Any]) -> None:
    """Make the group count as done: one attrs update carrying ``complete: true``."""
    group.attrs.update({**_jsonable(attrs), "complete": True, "committed_at": time.time()})


def is_complete(root: zarr.Group, name: str) -> bool:
    return name in root and bool(root[name].attrs.get("complete", False))


def committed_token(root: zarr.Group, name: str, key: str, verify: bool = False) -> str | None:
    """The commit token of ``name`` if it is committed with ``key``; None otherwise.

    ``verify`` also checks every array against the checksums recorded at commit: a truncated or
    altered chunk, a missing array or unreadable attrs make the group count as not done, with a
    warning that names it (the caller then recomputes it).
    """
    try:
        if name not in root:
            return None
        attrs = dict(root[name].attrs)
    except Exception as err:  # unparsable zarr.json, unreadable folder
        log.warning("%s/%s cannot be read (%s): treated as not done", root.store, name, err)
        return None
    if not attrs.get("complete", False) or attrs.get("key") != key:
        return None
    if verify:
        problem = verify_checksums(root[name], attrs.get("checksums"))
        if problem:
            log.warning("%s/%s is corrupt (%s): treated as not done", root.store, name, problem)
            return None
    return attrs.get("token")


def commit_stage(group: zarr.Group, key: str, attrs: Mapping[str, Any]) -> str:
    """Commit a stage's group with its key, the checksums of its arrays and a fresh token.

    The token is new on every commit, so anything keyed on it (the stages downstream) knows
    this group was recomputed even if its key is unchanged.
    """
    token = uuid.uuid4().hex
    sums = checksums(group)
    fault_point("commit")
    commit_group(group, {**attrs, "key": key, "token": token, "checksums": sums})
    return token


def _arrays(group: zarr.Group, prefix: str = "") -> dict[str, zarr.Array]:
    out = {f"{prefix}{name}": arr for name, arr in group.arrays()}
    for name, child in group.groups():
        out.update(_arrays(child, f"{prefix}{name}/"))
    return out


def array_checksum(arr: zarr.Array, rows: int = 65_536) -> str:
    """sha256 over dtype, shape and the values, read chunk by chunk (what is on disk)."""
    h = hashlib.sha256(f"{arr.dtype}|{arr.shape}".encode())
    if arr.ndim == 0:
        h.update(np.asarray(arr[...]).tobytes())
    else:
        for start in range(0, arr.shape[0], rows):
            h.update(np.ascontiguousarray(arr[start:start + rows]).tobytes())
    return h.hexdigest()


def checksums(group: zarr.Group) -> dict[str, str]:
    return {name: array_checksum(arr) for name, arr in sorted(_arrays(group).items())}


def verify_checksums(group: zarr.Group, expected: Mapping[str, str] | None) -> str | None:
    """None when every recorded array is present and unchanged; else what is wrong."""
    if expected is None:
        return "no checksums recorded"
    try:
        present = _arrays(group)
        for name, digest in expected.items():
            if name not in present:
                return f"array {name!r} is missing"
            if array_checksum(present[name]) != digest:
                return f"array {name!r} does not match its checksum"
    except Exception as err:  # a truncated chunk that no longer decodes
        return f"an array cannot be read: {type(err).__name__}: {err}"
    return None


def write_arrays(group: zarr.Group, arrays: Mapping[str, np.ndarray]) -> None:
    for name, value in arrays.items():
        value = np.ascontiguousarray(value)
        chunks = (max(1, min(len(value), 65_536)),) + value.shape[1:] if value.ndim else ()
        group.create_array(name, data=value, chunks=chunks or None, overwrite=True)
        fault_point("array")


def read_arrays(group: zarr.Group) -> dict[str, np.ndarray]:
    return {name: np.asarray(group[name][...]) for name in sorted(group.array_keys())}


def write_transitions(group: zarr.Group, data: Transitions) -> None:
    write_arrays(group, data.arrays())


def read_transitions(group: zarr.Group) -> Transitions:
    return Transitions.from_arrays(read_arrays(group))


def provenance(**extra: Any) -> dict[str, Any]:
    """Who made an artefact and with what: code and library versions, host, time."""
    import torch

    import cabi_core
    from cabi_core.hardware import detect

    info = {
        "cabi_version": cabi_core.__version__,
        "git_commit": _git_commit(),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "numpy": np.__version__,
        "zarr": zarr.__version__,
        "host": socket.gethostname(),
        "torch_threads": torch.get_num_threads(),
        "hardware": detect().to_dict(),  # which fast paths this CPU allows (cabi_core.hardware)
    }
    info.update(extra)
    return _jsonable(info)


def _git_commit() -> str | None:
    import subprocess

    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"],
            cwd=Path(__file__).resolve().parent,
            capture_output=True,
            text=True,
            timeout=5,
        )
        return out.stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        return None


def _jsonable(value: Any) -> Any:
    """Round-trip through JSON so attrs hold only plain types (numpy scalars become floats)."""
    return json.loads(json.dumps(value, default=_default))


def _default(obj: Any) -> Any:
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    if hasattr(obj, "model_dump"):
        return obj.model_dump(mode="json")
    raise TypeError(f"cannot store {type(obj).__name__} in attrs")
