"""Zarr artefacts: named arrays plus JSON attrs in a group, committed by one final attrs update.

A group counts as done only when its attrs say ``complete: true`` (written last, after every
array), so a reader never mistakes a half-written group for a result. Model weights are stored
one array per tensor; transitions one array per column.

Damaged metadata never blocks a run. A stage group whose ``zarr.json`` is missing or does not
parse counts as not done (with a warning naming it) and is wiped at the storage level, below
zarr, since zarr's own API parses the metadata it is asked to delete. The metadata of a store's
root and of the stage families between it and the stage groups (``train/``) hold no attributes,
so a missing or unreadable one is rewritten whole (with a warning naming the file); without it
zarr would leave the family out of listings or fail to list at all.
"""

from __future__ import annotations

import hashlib
import json
import logging
import platform
import socket
import subprocess
import time
import uuid
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import zarr
from zarr.abc.store import Store
from zarr.core.buffer import default_buffer_prototype
from zarr.core.sync import sync
from zarr.storage import FsspecStore, LocalStore

import cabi_core
from cabi_core.storage import objectstore
from cabi_core.storage.faults import fault_point
from cabi_core.transitions import Transitions

log = logging.getLogger("cabi.store")


# What zarr writes for a group without attributes: the stores' roots and the stage families.
EMPTY_GROUP_META = json.dumps({"attributes": {}, "zarr_format": 3, "node_type": "group"}, indent=2).encode()
META = "zarr.json"


def open_root(path: str | Path | objectstore.StorePath, mode: str = "a") -> zarr.Group:
    """The root group of a store; a local path or an fsspec URL (``s3://``: reached as
    :mod:`cabi_core.storage.objectstore` says). Opened for writing, a store whose root metadata
    is missing or unreadable has it rewritten first (with a warning)."""
    if mode in ("a", "r+"):
        _repair_meta(_raw_store(str(path)), "", str(path))
    options = objectstore.storage_options(str(path))
    return zarr.open_group(str(path), mode=mode, **({"storage_options": options} if options else {}))


def begin_group(root: zarr.Group, name: str) -> zarr.Group:
    """Wipe ``name`` and mark it incomplete before any array is written.

    The wipe removes the group's keys in the store directly: whatever is there (half-written,
    stale, or with metadata that no longer parses) goes without being read.
    """
    repair_parents(root, name)
    store, prefix = root.store, _key(root, name)
    problem = _meta_damage(store, prefix)
    if not _forget_damage(f"{root.store}/{name}") and problem:
        log.warning("%s/%s: its %s is %s; wiping the group at the storage level", root.store, name, META, problem)
    sync(store.delete_dir(prefix))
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
    where = f"{root.store}/{name}"
    try:
        if name not in root:
            if _has_keys(root.store, _key(root, name)):  # arrays left without their group's zarr.json
                _report_damage(where, f"has files but no group metadata ({META} missing)")
            return None
        attrs = dict(root[name].attrs)
    except Exception as err:  # unparsable zarr.json, unreadable folder
        _report_damage(where, f"cannot be read ({type(err).__name__}: {err})")
        return None
    if not attrs.get("complete", False) or attrs.get("key") != key:
        return None
    if verify:
        problem = verify_checksums(root[name], attrs.get("checksums"))
        if problem:
            _report_damage(where, f"is corrupt ({problem})")
            return None
    return attrs.get("token")


# Groups found damaged and reported, until their stage rewrites them: the stage cache asks about a
# group several times (the cache check, the lease holder's re-check, the chain's parents) before
# its stage runs, and one damaged group is one warning.
_reported_damage: set[str] = set()


def _report_damage(where: str, what: str) -> None:
    if where not in _reported_damage:
        _reported_damage.add(where)
        log.warning("%s %s: treated as not done", where, what)


def _forget_damage(where: str) -> bool:
    """Whether ``where`` was reported damaged; from now on it is not (its stage is rewriting it)."""
    known = where in _reported_damage
    _reported_damage.discard(where)
    return known


def damaged_parents(root: zarr.Group, name: str) -> list[str]:
    """The metadata files above ``name`` (the store's root, each intermediate group) that are
    missing or unreadable, as store keys."""
    return [_meta_key(prefix) for prefix in _parents(root, name) if _meta_damage(root.store, prefix)]


def repair_parents(root: zarr.Group, name: str) -> list[str]:
    """Rewrite the missing or unreadable metadata above ``name``, a warning for each; returns
    the keys rewritten. These groups hold no attributes, so nothing is lost."""
    return [_meta_key(prefix) for prefix in _parents(root, name) if _repair_meta(root.store, prefix, str(root.store))]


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
            h.update(np.ascontiguousarray(arr[start : start + rows]).tobytes())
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


# ---- keys below zarr: what repairs damaged metadata without parsing it --------------------------


def _parents(root: zarr.Group, name: str) -> list[str]:
    """Store prefixes of the groups from ``root`` down to the parent of ``name``."""
    parts = name.strip("/").split("/")[:-1]
    return [_key(root, "/".join(parts[:i])) for i in range(len(parts) + 1)]


def _repair_meta(store: Store, prefix: str, where: str) -> bool:
    """Rewrite the (attribute-free) group metadata at ``prefix`` if it is damaged."""
    problem = _meta_damage(store, prefix)
    if problem is None:
        return False
    log.warning("%s/%s is %s: rewritten (the group holds no attributes)", where.rstrip("/"), _meta_key(prefix), problem)
    sync(store.set(_meta_key(prefix), default_buffer_prototype().buffer.from_bytes(EMPTY_GROUP_META)))
    return True


def _key(group: zarr.Group, name: str) -> str:
    """The store key prefix of ``name`` below ``group``."""
    return "/".join(p for p in (group.path.strip("/"), name.strip("/")) if p)


def _meta_key(prefix: str) -> str:
    return f"{prefix}/{META}" if prefix else META


def _raw_store(path: str) -> Store:
    """The store at a local path or fsspec URL, for reading and writing keys below zarr."""
    if objectstore.is_remote(path):
        return FsspecStore.from_url(path, storage_options=objectstore.storage_options(path) or None)
    return LocalStore(path.removeprefix("file://"))


def _meta_damage(store: Store, prefix: str) -> str | None:
    """What is wrong with the group metadata at ``prefix``, or None. Missing metadata counts as
    damage only where the group has members: a group not created yet is not damaged."""
    try:
        buf = sync(store.get(_meta_key(prefix), prototype=default_buffer_prototype()))
        if buf is None:
            return "missing" if _has_keys(store, prefix) else None
        meta = json.loads(buf.to_bytes())
    except Exception as err:  # truncated, garbage (not UTF-8, not JSON), unreadable
        return f"unreadable ({type(err).__name__}: {err})"
    if not isinstance(meta, dict) or meta.get("node_type") != "group":
        return "not a group's metadata"
    return None


def _has_keys(store: Store, prefix: str) -> bool:
    """Whether anything is stored under ``prefix`` (other than that prefix's own metadata)."""

    async def first() -> bool:
        async for key in store.list_prefix(f"{prefix}/" if prefix else ""):
            if key != _meta_key(prefix):
                return True
        return False

    return sync(first())


def write_arrays(group: zarr.Group, arrays: Mapping[str, np.ndarray]) -> None:
    for name, value in arrays.items():
        value = np.ascontiguousarray(value)
        chunks = (max(1, min(len(value), 65_536)), *value.shape[1:]) if value.ndim else ()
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
    # why: torch (also under cabi_core.hardware) only when an artefact is committed; the reports and the stack's commands read stores without it
    import torch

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
