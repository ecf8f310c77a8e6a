"""Prefect tasks for the CABI stages. Thin: read inputs from the store, call cabi_core, commit.

Each task takes the store location and group names (small references), never arrays, and
returns the name of the group it committed.
"""

from __future__ import annotations

import time

import numpy as np
import torch
from prefect import get_run_logger, task
from prefect.cache_policies import NONE

from cabi_core import store
from cabi_core.cvae import CVAEConfig, RolloutPolicy, fit_rollout_policy
from cabi_core.dynamics import DynamicsConfig, DynamicsModel, fit_dynamics
from cabi_core.imagination import ImaginationConfig, ImaginationModels, imagine
from cabi_core.progress import progress_bar


def _open_stage(store_path: str, data_group: str, name: str):
    """(root, the input transitions, the stage's freshly wiped group)."""
    root = store.open_root(store_path)
    data = store.read_transitions(root[data_group])
    return root, data, store.begin_group(root, name)


def _commit_model(group, model, report, seed: int, data_group: str, started: float) -> None:
    """Weights one array per tensor, then the commit with the rebuild metadata and the report."""
    arrays, meta = model.to_arrays()
    store.write_arrays(group, arrays)
    store.commit_group(group, {"model": meta, "report": report.to_dict(), "seed": seed,
                               "data_group": data_group, "started_at": started,
                               "provenance": store.provenance()})


@task(name="fit-dynamics", cache_policy=NONE, persist_result=False)
def fit_dynamics_task(
    store_path: str, data_group: str, direction: str, config: DynamicsConfig, seed: int
) -> str:
    name = f"dynamics/{direction}"
    _, data, group = _open_stage(store_path, data_group, name)
    started = time.time()
    with progress_bar(config.epochs, f"dynamics {direction}", unit="epoch") as bar:
        model, report = fit_dynamics(
            data, direction, config, seed,
            progress=lambda e, loss, mse: bar.update_to(e + 1, loss=f"{loss:.3f}", holdout_mse=f"{mse:.4f}"),
        )
    _commit_model(group, model, report, seed, data_group, started)
    get_run_logger().info(
        "%s ensemble: elites %s, elite hold-out MSE %.5f, %.0f samples/s",
        direction, model.elites, np.mean([model.holdout_mse[i] for i in model.elites]),
        report.samples_per_second,
    )
    return name


@task(name="fit-cvae", cache_policy=NONE, persist_result=False)
def fit_cvae_task(
    store_path: str, data_group: str, direction: str, max_action: list[float], config: CVAEConfig, seed: int
) -> str:
    name = f"cvae/{direction}"
    _, data, group = _open_stage(store_path, data_group, name)
    started = time.time()
    with progress_bar(config.max_steps, f"cvae {direction}", unit="step") as bar:
        policy, report = fit_rollout_policy(
            data, direction, np.asarray(max_action, np.float32), config, seed,
            progress=lambda step, loss: bar.update_to(step, holdout_loss=f"{loss:.4f}"),
        )
    _commit_model(group, policy, report, seed, data_group, started)
    get_run_logger().info(
        "%s CVAE: best held-out loss %.5f at step %d of %d",
        direction, report.best_holdout_loss, report.best_step, report.steps_run,
    )
    return name


def load_models(root, config: ImaginationConfig) -> ImaginationModels:
    """The fitted pieces a method needs, read back from their committed groups."""
    models = ImaginationModels()
    for direction in ("forward", "backward"):
        dyn, pol = f"dynamics/{direction}", f"cvae/{direction}"
        if store.is_complete(root, dyn):
            setattr(models, f"{direction}_model",
                    DynamicsModel.from_arrays(store.read_arrays(root[dyn]), root[dyn].attrs["model"]))
        if store.is_complete(root, pol):
            setattr(models, f"{direction}_policy",
                    RolloutPolicy.from_arrays(store.read_arrays(root[pol]), root[pol].attrs["model"]))
    return models


@task(name="imagine", cache_policy=NONE, persist_result=False)
def imagine_task(
    store_path: str, data_group: str, label: str, config: ImaginationConfig, seed: int
) -> str:
    name = f"imagined/{label}"
    root, data, group = _open_stage(store_path, data_group, name)
    models = load_models(root, config)
    started = time.time()
    with progress_bar(config.effective_rounds(), f"imagine {label}", unit="round") as bar:
        buffer = imagine(data, models, config, seed, progress=lambda r, total: bar.update_to(r))
    store.write_transitions(group, buffer)
    get_run_logger().info("%s: %d imagined transitions", label, len(buffer))
    store.commit_group(group, {"config": config, "samples": len(buffer), "seed": seed,
                               "direction_codes": {"forward": 0, "backward": 1},
                               "seconds": time.time() - started, "data_group": data_group,
                               "provenance": store.provenance(torch_threads=torch.get_num_threads())})
    return name
