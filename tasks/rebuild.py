"""Prefect tasks for rebuilding D4RL datasets: key → check store → call cabi_core → commit.

The "store" of these stages is the output folder: a stage's output is one HDF5 file whose
``metadata/cabi_stage_key`` records the stage key. It counts as done only when that file exists
and holds the expected key (files are written to a temporary name and renamed in one step, so a
killed run never leaves a file that looks complete). The key hashes the stage name, an explicit
stage version, the resolved config and the sha256 of input files, so changing any of them reruns
the stage and nothing else. Prefect's own result cache is off (``NO_CACHE``): the file is truth.

Tasks return small references (path + key), never arrays.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import time
from pathlib import Path
from typing import Any

import h5py
import numpy as np
from prefect import get_run_logger, task
from prefect.cache_policies import NO_CACHE

from cabi_core.datasets.d4rl import read_metadata
from cabi_core.datasets.locate import sha256_file
from cabi_core.datasets.rebuilding import recipes
from cabi_core.datasets.rebuilding.medium_replay import rebuild_medium_replay
from cabi_core.datasets.registry import get_spec

STAGE_VERSIONS = {"collect": "1", "medium-expert": "1", "cloned": "1", "medium-replay": "1"}


def stage_key(stage: str, config: dict[str, Any], inputs: dict[str, str] | None = None) -> str:
    payload = {
        "stage": stage,
        "version": STAGE_VERSIONS.get(stage, "1"),
        "recipe_version": recipes.RECIPE_VERSION,
        "config": config,
        "inputs": inputs or {},
    }
    return hashlib.sha256(json.dumps(payload, sort_keys=True, default=str).encode()).hexdigest()


def committed_key(path: str | os.PathLike) -> str | None:
    """The stage key recorded in a finished output file, or None if absent/unreadable."""
    p = Path(path)
    if not p.is_file():
        return None
    try:
        with h5py.File(p, "r") as h5:
            v = h5.get("metadata/cabi_stage_key")
            if v is None:
                return None
            v = v[()]
            return v.decode() if isinstance(v, bytes) else str(v)
    except OSError:
        return None


def _logger():
    try:
        return get_run_logger()
    except Exception:  # called via .fn outside a run
        return logging.getLogger("cabi.rebuild")


def _ref(path: Path, key: str, cached: bool, **extra) -> dict[str, Any]:
    if cached and not extra:  # report what the committed file says about itself
        md = read_metadata(path)
        mean = md.get("mean_episode_return")
        extra = {"rows": md.get("rows"), "mean_return": mean}
        if isinstance(mean, (int, float)):
            extra["normalized"] = float(get_spec(str(md.get("dataset"))).normalized_score(mean))
    return {"path": str(path), "key": key, "cached": cached, **extra}


def _sha(path) -> str:
    return sha256_file(path) if path else ""


@task(name="rebuild-collect", cache_policy=NO_CACHE)
def collect_stage(
    name: str,
    out_path: str,
    *,
    policy: str | None = None,
    steps: int | None = None,
    seed: int = 0,
    stochastic: bool = True,
    progress: bool = False,
) -> dict[str, Any]:
    """Rows of one policy (or random) on one dataset's env, written to ``out_path``."""
    spec = get_spec(name)
    steps = int(steps or recipes.default_steps(spec))
    config = {"name": spec.name, "steps": steps, "seed": seed, "stochastic": stochastic, "random": policy is None}
    key = stage_key("collect", config, {"policy": _sha(policy)})
    out = Path(out_path)
    if committed_key(out) == key:
        _logger().info("collect %s: cached at %s", spec.name, out)
        return _ref(out, key, True)
    t0 = time.time()
    if policy is None:
        rows, meta = recipes.rebuild_random(spec, steps, seed, progress)
    else:
        rows, meta = recipes.rebuild_from_policy(spec, policy, steps, seed, stochastic=stochastic, progress=progress)
    meta["cabi_stage_key"] = key
    res = recipes.write_rebuilt(out, spec, rows, meta, seed=seed, seconds=time.time() - t0)
    _logger().info(
        "collect %s: %d rows, mean return %.1f (%.1f normalised) in %.0f s",
        spec.name,
        res.rows,
        res.mean_return,
        res.normalized_mean_return,
        res.seconds,
    )
    return _ref(out, key, False, rows=res.rows, mean_return=res.mean_return, normalized=res.normalized_mean_return)


def _read_rows(path: str) -> recipes.Rows:
    with h5py.File(path, "r") as h5:
        keys: list[str] = []
        h5.visititems(lambda n, o: keys.append(n) if isinstance(o, h5py.Dataset) else None)
        return {k: np.asarray(h5[k][()]) for k in keys if not k.startswith("metadata/")}


@task(name="rebuild-medium-expert", cache_policy=NO_CACHE)
def medium_expert_stage(name: str, medium: dict, expert: dict, out_path: str, seed: int = 0) -> dict[str, Any]:
    """Concatenate committed medium and expert files (medium cut at its last episode end)."""
    spec = get_spec(name)
    key = stage_key("medium-expert", {"name": spec.name}, {"medium": medium["key"], "expert": expert["key"]})
    out = Path(out_path)
    if committed_key(out) == key:
        _logger().info("medium-expert %s: cached at %s", spec.name, out)
        return _ref(out, key, True)
    rows = recipes.rebuild_medium_expert(_read_rows(medium["path"]), _read_rows(expert["path"]))
    meta = {
        "cabi_recipe": "medium-expert",
        "medium_file": medium["path"],
        "expert_file": expert["path"],
        "cabi_stage_key": key,
    }
    res = recipes.write_rebuilt(out, spec, rows, meta, seed=seed)
    return _ref(out, key, False, rows=res.rows, mean_return=res.mean_return, normalized=res.normalized_mean_return)


@task(name="rebuild-cloned", cache_policy=NO_CACHE)
def cloned_stage(
    name: str,
    human_file: str,
    out_path: str,
    *,
    steps: int | None = None,
    seed: int = 0,
    bc_steps: int = 20_000,
    progress: bool = False,
) -> dict[str, Any]:
    spec = get_spec(name)
    steps = int(steps or recipes.default_steps(spec))
    key = stage_key(
        "cloned", {"name": spec.name, "steps": steps, "seed": seed, "bc_steps": bc_steps}, {"human": _sha(human_file)}
    )
    out = Path(out_path)
    if committed_key(out) == key:
        return _ref(out, key, True)
    t0 = time.time()
    rows, meta = recipes.rebuild_cloned(
        spec,
        human_file,
        steps,
        seed,
        bc_steps=bc_steps,
        progress=progress,
        policy_out=out.with_suffix(".bc-policy.npz"),
    )
    meta["cabi_stage_key"] = key
    res = recipes.write_rebuilt(out, spec, rows, meta, seed=seed, seconds=time.time() - t0)
    return _ref(out, key, False, rows=res.rows, mean_return=res.mean_return, normalized=res.normalized_mean_return)


@task(name="rebuild-medium-replay", cache_policy=NO_CACHE)
def medium_replay_stage(
    name: str, out_path: str, *, seed: int = 0, sac_kwargs: dict | None = None, progress: bool = False
) -> dict[str, Any]:
    """SAC's replay buffer; the final actor goes next to it as ``<name>.sac-policy.npz``."""

    spec = get_spec(name)
    sac = dict(sac_kwargs or {})
    policy_out = sac.pop("policy_out", None)  # where to write, not what to compute: not in the key
    key = stage_key("medium-replay", {"name": spec.name, "seed": seed, "sac": sac})
    out = Path(out_path)
    if committed_key(out) == key:
        return _ref(out, key, True)
    t0 = time.time()
    rows, meta = rebuild_medium_replay(
        spec, seed=seed, progress=progress, policy_out=str(policy_out or out.with_suffix(".sac-policy.npz")), **sac
    )
    meta["cabi_stage_key"] = key
    res = recipes.write_rebuilt(out, spec, rows, meta, seed=seed, seconds=time.time() - t0)
    return _ref(out, key, False, rows=res.rows, mean_return=res.mean_return, normalized=res.normalized_mean_return)
