"""The stages of one cell as Prefect tasks: import dataset, fit dynamics, select elites, fit
CVAEs, imagine and filter, train the agent, evaluate.

Every task is thin and has the same shape (what a stage computes is in ``cabi_core.pipeline.stages`` and
``cabi_core.pipeline.train_stage``): its first argument ``ref`` names the group it owns
(:class:`~cabi_core.pipeline.layout.StageRef`); if that group is already committed with the ref's key the
task reuses it, otherwise it wipes the group, calls ``cabi_core`` and commits. Tasks pass refs,
never arrays. Prefect shows a task Cached exactly when its group is committed
(:class:`~tasks.cache.CommittedStage`); results are tiny JSON dicts.

``device`` (``cpu`` or ``cuda:N``, resolved by the flow on the machine that runs it) is where a
stage computes. It is recorded in each group's provenance but is no part of the stage's key: a
model fitted on one device is the same experiment on another (the results differ there only by
float rounding, as they do across thread counts), so a GPU run reuses what a CPU run committed
and the other way round, and a cell never recomputes because it moved machines.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from contextlib import ExitStack
from typing import Any

import torch
import zarr
from prefect import task
from prefect.cache_policies import NONE

from cabi_core.hardware import device_info
from cabi_core.imagination import ImaginationConfig
from cabi_core.models.cvae import CVAEConfig
from cabi_core.models.dynamics import DynamicsConfig
from cabi_core.models.fit_state import FitCheckpoint, checkpoint_interval, stage_run
from cabi_core.pipeline import stages
from cabi_core.pipeline.layout import StageRef
from cabi_core.pipeline.train_stage import (
    CellRun,
    checkpoint_path,
    drop_checkpoint,
    evaluate_cell,
    record_cell_episode,
    train_cells_stacked,
)
from cabi_core.storage import store
from cabi_core.storage.lease import Held, stage_lease
from tasks.cache import CommittedStage, stage_is_committed
from tasks.run_log import run_logger, stage_progress

STAGE_TASK: dict[str, Any] = {"cache_policy": CommittedStage(), "persist_result": True, "result_serializer": "json"}


def run_stage(
    ref: StageRef, compute: Callable[[zarr.Group], dict[str, Any]], device: torch.device | None = None
) -> dict[str, Any]:
    """Reuse the committed group or (re)compute it on ``device`` (default the CPU); returns the
    ref, token and the summary."""
    device = device or torch.device("cpu")
    ref = StageRef.model_validate(ref)
    root = store.open_root(ref.store)
    store.repair_parents(root, ref.group)  # a reused group must show up in listings (reports) too
    token = store.committed_token(root, ref.group, ref.key, verify=True)
    if token is None:
        with stage_lease(ref.store, ref.group) as held:  # one computer per group; waiters then reuse it
            return _compute_stage(ref, root, compute, device, held)
    run_logger().info("%s: reusing the committed group %s", ref.stage, ref.group)
    return _summary(ref, root[ref.group].attrs, token)


def _compute_stage(
    ref: StageRef,
    root: zarr.Group,
    compute: Callable[[zarr.Group], dict[str, Any]],
    device: torch.device,
    held: Held,
) -> dict:
    root = store.open_root(ref.store)  # reopened: another process may have committed meanwhile
    token = store.committed_token(root, ref.group, ref.key, verify=True)
    if token is not None:
        run_logger().info("%s: committed by another run while we waited; reusing it", ref.stage)
        return _summary(ref, root[ref.group].attrs, token)
    group = store.begin_group(root, ref.group)
    started = time.time()
    return _commit_computed(ref, group, compute(group), started, device, held)


def _commit_computed(
    ref: StageRef, group: zarr.Group, attrs: dict[str, Any], started: float, device: torch.device, held: Held
) -> dict[str, Any]:
    """Commit a computed group with the stage's bookkeeping (inputs, timings, provenance).

    A lease lost meanwhile raises :class:`LeaseLost` instead: another holder may have wiped the
    group and be writing it, so a commit now could seal it with arrays missing. The stage then
    fails (no retry here) and the other holder's commit stands; a rerun reuses it."""
    attrs.update(
        stage=ref.stage,
        inputs=ref.inputs,
        started_at=started,
        ended_at=time.time(),
        seconds=time.time() - started,
        provenance=store.provenance(torch_threads=torch.get_num_threads(), **device_info(device)),
    )
    held.ensure_held()
    token = store.commit_stage(group, ref.key, attrs)
    return _summary(ref, group.attrs, token)


def _summary(ref: StageRef, attrs: Any, token: str) -> dict[str, Any]:
    return {"ref": ref.model_dump(), "token": token, "summary": dict(attrs.get("summary", {}))}


@task(name="import-dataset", **STAGE_TASK)
def import_dataset_task(
    ref: StageRef, task: str, seed: int, dataset_dir: str | None = None, dataset_file: str | None = None
) -> dict[str, Any]:
    """Copy the dataset (D4RL file, Minari, rebuilt, or generated) into the store."""
    return run_stage(ref, lambda group: stages.import_dataset(group, task, seed, dataset_dir, dataset_file))


@task(name="fit-dynamics", **STAGE_TASK)
def fit_dynamics_task(
    ref: StageRef, data: StageRef, direction: str, config: dict, seed: int, device: str = "cpu"
) -> dict:
    cfg = DynamicsConfig.model_validate(config)
    where = torch.device(device)

    # the stage's key names the fit: a checkpoint left by inputs since recomputed is set aside
    checkpoint = FitCheckpoint(checkpoint_path(ref), stage_run(ref.key), checkpoint_interval())

    def compute(group: zarr.Group) -> dict[str, Any]:
        with stage_progress(cfg.epochs, f"dynamics {direction}", unit="epoch") as bar:
            return stages.fit_dynamics_stage(
                group, data, direction, cfg, seed, bar.update_to, run_logger(), where, checkpoint
            )

    result = run_stage(ref, compute, where)
    drop_checkpoint(checkpoint.path)  # the group holds the fit now
    return result


@task(name="select-elites", **STAGE_TASK)
def select_elites_task(ref: StageRef, data: StageRef, dynamics: StageRef, seed: int, device: str = "cpu") -> dict:
    """Rank all members on the fit's hold-out and keep the best ``num_elites``."""
    where = torch.device(device)
    return run_stage(ref, lambda group: stages.select_elites(group, data, dynamics, seed, run_logger(), where), where)


@task(name="fit-cvae", **STAGE_TASK)
def fit_cvae_task(
    ref: StageRef,
    data: StageRef,
    direction: str,
    max_action: list[float],
    config: dict,
    seed: int,
    device: str = "cpu",
) -> dict:
    cfg = CVAEConfig.model_validate(config)
    where = torch.device(device)

    def compute(group: zarr.Group) -> dict[str, Any]:
        with stage_progress(cfg.max_steps, f"cvae {direction}", unit="step") as bar:
            return stages.fit_cvae(group, data, direction, max_action, cfg, seed, bar.update_to, where)

    return run_stage(ref, compute, where)


@task(name="imagine", **STAGE_TASK)
def imagine_task(
    ref: StageRef,
    data: StageRef,
    models: dict[str, StageRef],
    config: dict,
    seed: int,
    device: str = "cpu",
    also: list[dict] | None = None,
) -> dict:
    """Roll out with the method's directions and filter; ``models`` maps 'dynamics-forward',
    'elites-forward', 'cvae-forward' (and the backward ones) to their refs. ``also`` (``{"ref",
    "config"}`` items) are stages of configs that share these rollouts: those not yet committed
    are computed from the same rollout and committed exactly as their own stage would commit
    them, so their cells then find them done."""
    cfg, ref = ImaginationConfig.model_validate(config), StageRef.model_validate(ref)
    where = torch.device(device)
    siblings = [(StageRef.model_validate(a["ref"]), ImaginationConfig.model_validate(a["config"])) for a in also or []]
    if siblings and not stage_is_committed(ref):
        with ExitStack() as leases:
            todo = _leased_uncommitted([(ref, cfg), *siblings], leases)
            if len(todo) >= 2 and todo[0][0] == ref:
                return _imagine_together(todo, data, models, seed, where)[0]
    # alone, or already done: the stage's own path (after any leases are let go)

    def compute(group: zarr.Group) -> dict[str, Any]:
        with stage_progress(cfg.effective_rounds(), f"imagine {cfg.filter_name}", unit="round") as bar:
            return stages.imagine_stages([group], data, models, [cfg], seed, bar.update_to, run_logger(), where)[0]

    return run_stage(ref, compute, where)


def leased_in_order(refs: list[StageRef], leases: ExitStack) -> dict[tuple[str, str], Held]:
    """The lease of every ref's group, by (store, group) (seeds share group names), held until
    ``leases`` closes; taken in one order, so two runs that lease overlapping groups cannot deadlock."""
    held: dict[tuple[str, str], Held] = {}
    for ref in sorted(refs, key=lambda r: (r.store, r.group)):
        if (ref.store, ref.group) not in held:
            held[ref.store, ref.group] = leases.enter_context(stage_lease(ref.store, ref.group))
    return held


def _leased_uncommitted(
    stages_: list[tuple[StageRef, ImaginationConfig]], leases: ExitStack
) -> list[tuple[StageRef, ImaginationConfig, Held]]:
    """The stages not yet committed, each with its lease (:func:`leased_in_order`), the first of
    ``stages_`` first."""
    held = leased_in_order([ref for ref, _ in stages_], leases)
    todo, seen = [], set()
    for ref, cfg in stages_:
        if (ref.store, ref.group) not in seen and not stage_is_committed(ref):
            todo.append((ref, cfg, held[ref.store, ref.group]))
        seen.add((ref.store, ref.group))
    return todo


def _imagine_together(
    todo: list[tuple[StageRef, ImaginationConfig, Held]],
    data: StageRef,
    models: dict[str, StageRef],
    seed: int,
    device: torch.device,
) -> list[dict]:
    groups = [store.begin_group(store.open_root(ref.store), ref.group) for ref, _, _ in todo]
    cfgs = [cfg for _, cfg, _ in todo]
    rounds = max(c.effective_rounds() for c in cfgs)
    run_logger().info("imagine: one rollout for %s", ", ".join(c.filter_name for c in cfgs))
    started = time.time()
    with stage_progress(rounds, f"imagine {', '.join(c.filter_name for c in cfgs)}", unit="round") as bar:
        attrs = stages.imagine_stages(groups, data, models, cfgs, seed, bar.update_to, run_logger(), device)
    for _, _, held in todo:  # every lease checked before the first commit: none of them half-done
        held.ensure_held()
    return [
        _commit_computed(ref, group, a, started, device, held)
        for (ref, _, held), group, a in zip(todo, groups, attrs, strict=True)
    ]


@task(name="train-agent", **STAGE_TASK)
def train_agent_task(
    ref: StageRef, data: StageRef | dict, imagined: StageRef | dict | None, cell: dict, device: str = "cpu"
) -> dict:
    """The η-mixed learner run; resumes from its checkpoint after a kill (exactly, per seed)."""
    run = CellRun(StageRef.model_validate(ref), data, imagined, cell, device=torch.device(device))

    def compute(group: zarr.Group) -> dict[str, Any]:
        with stage_progress(run.cfg.train.steps, f"{run.cfg.base} {run.cfg.task}", unit="step") as bar:
            return run.train(group, lambda rec: bar.update_to(rec["step"], score=f"{rec['score']:.1f}"), run_logger())

    out = run_stage(ref, compute, run.device)
    drop_checkpoint(run.checkpoint)  # the group holds the final state
    return out


@task(name="train-agents-stacked", cache_policy=NONE, persist_result=False)
def train_agents_task(
    refs: list[StageRef],
    datas: list[StageRef],
    imagined: list[StageRef | None],
    cells: list[dict],
    precision: str = "fp32",
    device: str = "cpu",
) -> list[dict]:
    """The train stages of several cells that differ only in their seed, computed as one stacked
    computation; each cell's group is committed exactly as its own ``train-agent`` stage would
    commit it (plus the layout), so the cells' own stages then find it done. Holds every cell's
    lease while it trains; cells already committed are left alone."""
    reals: dict = {}
    where = torch.device(device)
    runs = [
        CellRun(StageRef.model_validate(r), d, im, c, reals, where)
        for r, d, im, c in zip(refs, datas, imagined, cells, strict=False)
    ]
    with ExitStack() as leases:
        held = leased_in_order([run.ref for run in runs], leases)
        todo = [r for r in runs if not stage_is_committed(r.ref)]
        if len(todo) >= 2:
            return _train_stacked(todo, precision, held)
    # nothing or one seed left: the cell's own stage does it (after the leases are let go)
    return [train_agent_task.fn(r.ref, r.data_ref, r.imagined_ref, r.cell, device) for r in todo]


def _train_stacked(todo: list[CellRun], precision: str, held: dict[tuple[str, str], Held]) -> list[dict]:
    groups = [store.begin_group(store.open_root(r.ref.store), r.ref.group) for r in todo]
    started = time.time()
    attrs = train_cells_stacked(todo, groups, precision, run_logger())
    for run in todo:  # every lease checked before the first commit: none of them half-done
        held[run.ref.store, run.ref.group].ensure_held()
    out = []
    for run, group, a in zip(todo, groups, attrs, strict=False):
        out.append(_commit_computed(run.ref, group, a, started, run.device, held[run.ref.store, run.ref.group]))
        drop_checkpoint(run.checkpoint)
    return out


@task(name="evaluate", **STAGE_TASK)
def evaluate_task(ref: StageRef, train: StageRef, cell: dict, device: str = "cpu") -> dict:
    """A fresh seeded evaluation of the final policy: the cell's normalised score."""
    where = torch.device(device)
    return run_stage(ref, lambda group: evaluate_cell(group, train, cell, run_logger(), where), where)


@task(name="record-episode", **STAGE_TASK)
def record_episode_task(ref: StageRef, train: StageRef, evaluation: StageRef, cell: dict) -> dict:
    """One episode of the final evaluation, rendered: what the cell's score looks like."""
    return run_stage(ref, lambda group: record_cell_episode(group, train, evaluation, cell, run_logger()))
