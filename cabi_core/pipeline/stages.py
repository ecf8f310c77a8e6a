"""What each stage of a cell computes, without Prefect: read the committed inputs, call the
library, write the stage's group, and return the attrs it is committed with.

A stage task (``tasks/cell.py``) only keys, checks the store, calls one of these and commits.
Inputs are named by :class:`~cabi_core.pipeline.layout.StageRef` and read only once committed with their
key (:func:`committed_group`), so a stage never reads a half-written or recomputed input.
``progress(n, **postfix)`` reports a stage's position; ``log`` is the caller's logger.
``device`` is where a stage's models compute (a concrete ``torch.device``, resolved by the flow);
it is not part of any stage's identity, see :func:`cabi_core.hardware.resolve_device`'s callers.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, cast

import numpy as np
import torch
import zarr

from cabi_core.datasets import describe, load_dataset
from cabi_core.datasets.locate import locate, sha256_file
from cabi_core.datasets.registry import get_spec
from cabi_core.imagination import ImaginationConfig, ImaginationModels, imagine_together
from cabi_core.models.cvae import CVAEConfig, RolloutPolicy, fit_rollout_policy
from cabi_core.models.dynamics import (
    Direction,
    DynamicsConfig,
    DynamicsModel,
    fit_dynamics,
    reselect_elites,
    split_holdout,
)
from cabi_core.models.fit_state import FitCheckpoint
from cabi_core.pipeline.layout import StageRef
from cabi_core.storage import store

log = logging.getLogger("cabi.stages")

Log = logging.Logger | logging.LoggerAdapter
Progress = Callable[..., None]


def committed_group(ref: StageRef | dict) -> zarr.Group:
    """The group of a committed input stage (refused if it is not committed with its key)."""
    ref = StageRef.model_validate(ref)
    root = store.open_root(ref.store, mode="r")
    if store.committed_token(root, ref.group, ref.key) is None:
        raise RuntimeError(f"input {ref.stage} ({ref.store}/{ref.group}) is not committed")
    return root[ref.group]


def dataset_fingerprint(task: str, seed: int, dataset_dir: str | None, dataset_file: str | None) -> dict:
    """What identifies the dataset's content: the file's size and sha256, or the generator's seed.

    Raises the data layer's clear :class:`DatasetNotFoundError` when the data is missing.
    """
    spec = get_spec(task)
    if spec.domain == "toy" and dataset_file is None:
        return {"task": spec.name, "generated": True, "seed": seed}
    hit = locate(spec, file=dataset_file, dataset_dir=dataset_dir, download=None, progress=True)
    path = Path(hit.path)
    return {"task": spec.name, "file": path.name, "size": path.stat().st_size, "sha256": sha256_file(path)}


def load_dynamics(
    ref: StageRef | dict | zarr.Group,
    elites: StageRef | dict | zarr.Group | None = None,
    device: torch.device | None = None,
) -> DynamicsModel:
    """The fitted ensemble, with the elites of the select-elites stage when given, on ``device``
    (default the CPU). Each is a ref (read only once committed with its key) or a group its
    caller found committed (the reports, which read a store by its commit tokens)."""
    group = _input_group(ref)
    meta = dict(group.attrs["model"])
    if elites is not None:
        chosen = _input_group(elites).attrs
        meta.update(elites=list(chosen["elites"]), holdout_mse=list(chosen["holdout_mse"]))
    return DynamicsModel.from_arrays(store.read_arrays(group), meta, device)


def _input_group(ref: StageRef | dict | zarr.Group) -> zarr.Group:
    return ref if isinstance(ref, zarr.Group) else committed_group(ref)


def load_policy(ref: Any, device: torch.device | None = None) -> RolloutPolicy:
    """A fitted CVAE rollout policy, on ``device`` (default the CPU)."""
    group = committed_group(ref)
    return RolloutPolicy.from_arrays(store.read_arrays(group), group.attrs["model"], device)


def _commit_model(group: zarr.Group, model: Any, report: Any, seed: int) -> dict[str, Any]:
    arrays, meta = model.to_arrays()
    store.write_arrays(group, arrays)
    return {"model": meta, "report": report.to_dict(), "seed": seed}


def import_dataset(
    group: zarr.Group, task: str, seed: int, dataset_dir: str | None = None, dataset_file: str | None = None
) -> dict[str, Any]:
    """Copy the dataset (D4RL file, Minari, rebuilt, or generated) into ``group``."""
    ds = load_dataset(task, dataset_dir=dataset_dir, file=dataset_file, seed=seed, progress=False)
    store.write_transitions(group, ds.transitions)
    # a child group: read_transitions reads only the group's own arrays
    store.write_arrays(group.require_group("episodes"), {"returns": np.asarray(ds.episode_returns, np.float64)})
    return {"dataset": describe(ds), "summary": {"transitions": len(ds.transitions), "source": ds.source}}


def fit_dynamics_stage(
    group: zarr.Group,
    data: Any,
    direction: str,
    cfg: DynamicsConfig,
    seed: int,
    progress: Progress,
    log: Log = log,
    device: torch.device | None = None,
    checkpoint: FitCheckpoint | None = None,
) -> dict[str, Any]:
    """Fit one direction's ensemble on the committed dataset; with ``checkpoint``, continue a
    fit of this stage that was killed (its caller removes the file once the group is committed)."""
    transitions = store.read_transitions(committed_group(data))
    model, report = fit_dynamics(
        transitions,
        cast(Direction, direction),
        cfg,
        seed,
        progress=lambda e, loss, mse: progress(e + 1, loss=f"{loss:.3f}", holdout_mse=f"{mse:.4f}"),
        device=device,
        checkpoint=checkpoint,
    )
    log.info("%s ensemble: %d epochs, %.0f samples/s", direction, report.epochs_run, report.samples_per_second)
    for epoch, batch in report.resumed_from:
        log.info("%s ensemble: continued from its checkpoint at epoch %d, batch %d", direction, epoch, batch)
    attrs = _commit_model(group, model, report, seed)
    attrs["summary"] = {"epochs": report.epochs_run, "samples_per_second": report.samples_per_second}
    return attrs


def select_elites(
    group: zarr.Group, data: Any, dynamics: Any, seed: int, log: Log = log, device: torch.device | None = None
) -> dict[str, Any]:
    """Rank all members on the fit's hold-out and keep the best ``num_elites``.

    The hold-out is redrawn with the fit's seed, so this is the split the members never trained
    on; the errors are recomputed from the stored weights (a check that they round-tripped).
    """
    model = load_dynamics(dynamics, device=device)
    _, hold = split_holdout(store.read_transitions(committed_group(data)), model.config, seed)
    chosen = reselect_elites(model, hold)
    store.write_arrays(group, {"holdout_mse": np.asarray(chosen.holdout_mse, np.float64)})
    log.info("%s elites %s of %d (hold-out %d)", model.direction, chosen.elites, model.config.ensemble_size, len(hold))
    return {
        "elites": chosen.elites,
        "holdout_mse": chosen.holdout_mse,
        "holdout_size": len(hold),
        "summary": {
            "elites": chosen.elites,
            "elite_mse": float(np.mean([chosen.holdout_mse[i] for i in chosen.elites])),
        },
    }


def fit_cvae(
    group: zarr.Group,
    data: Any,
    direction: str,
    max_action: list[float],
    cfg: CVAEConfig,
    seed: int,
    progress: Progress,
    device: torch.device | None = None,
) -> dict[str, Any]:
    """Fit one direction's CVAE rollout policy on the committed dataset."""
    transitions = store.read_transitions(committed_group(data))
    policy, report = fit_rollout_policy(
        transitions,
        cast(Direction, direction),
        np.asarray(max_action, np.float32),
        cfg,
        seed,
        progress=lambda step, loss: progress(step, loss=f"{loss:.4f}"),
        device=device,
    )
    attrs = _commit_model(group, policy, report, seed)
    attrs["summary"] = {"steps": report.steps_run, "loss": report.best_holdout_loss, "loss_on": report.loss_on}
    return attrs


def imagination_models(models: Mapping[str, Any], device: torch.device | None = None) -> ImaginationModels:
    """The committed pieces a method rolls out with, on ``device``; ``models`` maps
    'dynamics-forward', 'elites-forward', 'cvae-forward' (and the backward ones) to their refs."""
    pieces = ImaginationModels()
    for d in ("forward", "backward"):
        if f"dynamics-{d}" in models:
            model = load_dynamics(models[f"dynamics-{d}"], models.get(f"elites-{d}"), device)
            setattr(pieces, f"{d}_model", model)
        if f"cvae-{d}" in models:
            setattr(pieces, f"{d}_policy", load_policy(models[f"cvae-{d}"], device))
    return pieces


def imagine_stages(
    groups: list[zarr.Group],
    data: Any,
    models: Mapping[str, Any],
    cfgs: list[ImaginationConfig],
    seed: int,
    progress: Progress,
    log: Log = log,
    device: torch.device | None = None,
) -> list[dict[str, Any]]:
    """Roll out once with the configs' shared directions and store each config's filtered
    buffer in its group (a k sweep's buffers, or CABI's beside BOMI's, from one rollout)."""
    pieces = imagination_models(models, device)
    transitions = store.read_transitions(committed_group(data))
    buffers = imagine_together(transitions, pieces, cfgs, seed, progress=lambda r, total: progress(r))
    out = []
    for group, cfg, buffer in zip(groups, cfgs, buffers, strict=True):
        store.write_transitions(group, buffer)
        log.info("%s: %d imagined transitions", cfg.filter_name, len(buffer))
        out.append(
            {
                "config": cfg,
                "samples": len(buffer),
                "seed": seed,
                "direction_codes": {"forward": 0, "backward": 1},
                "rolled_out_with": [c.filter_name for c in cfgs if c is not cfg],
                "summary": {"samples": len(buffer)},
            }
        )
    return out
