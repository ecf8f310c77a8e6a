"""Where each stage of a cell lives in the store and what key says it is done.

A stage's group is ``<stage>/<slot>`` in its store, where the *slot* hashes the stage name, its
version string, its resolved config and the groups of its inputs: cells that differ only
downstream (a k sweep over one dataset and seed) share the upstream groups, and cells that differ
upstream never share a downstream group (two k values train two agents in two groups, even though
their train settings are equal). The stage's *key* hashes the slot with the commit tokens of its
inputs; a group counts as done only when it is committed with that key. Each commit
writes a fresh token, so a recomputed upstream changes every downstream key and reruns exactly
the stages after it, and nothing else.

Stores: ``<root>/<dataset>/data.zarr`` holds the imported dataset (shared by the seeds);
``<root>/<dataset>/seed<S>.zarr`` holds one cell's models, buffers, agent and score.
Bump a stage's entry in ``STAGE_VERSIONS`` when its behaviour changes.
"""

from __future__ import annotations

import hashlib
import json
import re
from collections.abc import Mapping
from typing import Any, NamedTuple

from pydantic import BaseModel, ConfigDict

STAGE_VERSIONS: dict[str, str] = {
    "dataset": "1",
    "dynamics": "2",
    "elites": "1",
    "cvae": "2",
    "imagine": "2",
    "train": "3",
    "evaluate": "1",
    "episode": "2",  # 2: the camera follows a MuJoCo runner
}

_SAFE = re.compile(r"^[a-z0-9][a-z0-9._-]*$")


class StageRef(BaseModel):
    """A small, JSON-able reference to one stage's group: what tasks pass instead of arrays."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    stage: str  # 'dynamics-forward'
    store: str  # store URL or path
    group: str  # 'dynamics-forward/<slot>'
    key: str  # the expected key (slot + input tokens)
    inputs: dict[str, str] = {}  # input name → commit token


def digest(payload: Any, length: int = 16) -> str:
    """A short sha256 of canonical JSON (sorted keys): equal payloads, equal digests."""
    text = json.dumps(payload, sort_keys=True, separators=(",", ":"), default=_plain)
    return hashlib.sha256(text.encode()).hexdigest()[:length]


def _plain(obj: Any) -> Any:
    if hasattr(obj, "model_dump"):
        return obj.model_dump(mode="json")
    raise TypeError(f"cannot hash {type(obj).__name__}")


def join(root: str, *parts: str) -> str:
    """Join store paths for local folders and fsspec URLs alike (always '/')."""
    return "/".join([root.rstrip("/"), *parts])


def safe_name(name: str) -> str:
    """A path component from user input, refused if it could escape the root."""
    if not _SAFE.match(name) or ".." in name:
        raise ValueError(f"{name!r} is not a safe store name (lowercase letters, digits, '.', '_', '-')")
    return name


def data_store(root: str, task: str) -> str:
    return join(root, safe_name(task), "data.zarr")


def cell_store(root: str, task: str, seed: int) -> str:
    return join(root, safe_name(task), f"seed{int(seed)}.zarr")


def cell_id(cell: Any) -> str:
    """A cell's name in its store's ``results/`` (a digest of its resolved config)."""
    return digest(cell.model_dump(mode="json"), length=12)


class Committed(NamedTuple):
    """A finished stage: its ref and the token it was committed with."""

    ref: StageRef
    token: str


def stage_ref(stage: str, store: str, config: Any, inputs: Mapping[str, Committed] | None = None) -> StageRef:
    """The reference of ``stage`` (e.g. 'dynamics-forward') with ``config``, fed by ``inputs``.

    The input *groups* go into the slot (where the stage lives), their *tokens* into the key
    (whether what is there is current): a recomputed input reruns the stage in the same group.
    """
    family = stage.split("-")[0]
    if family not in STAGE_VERSIONS:
        raise ValueError(f"unknown stage {stage!r}")
    inputs = dict(sorted((inputs or {}).items()))
    sources = {name: c.ref.group for name, c in inputs.items()}  # not the store path: roots move
    slot = digest({"stage": stage, "version": STAGE_VERSIONS[family], "config": config, "sources": sources})
    tokens = {name: c.token for name, c in inputs.items()}
    key = digest({"slot": slot, "inputs": tokens}, length=24)
    return StageRef(stage=stage, store=store, group=f"{stage}/{slot}", key=key, inputs=tokens)
