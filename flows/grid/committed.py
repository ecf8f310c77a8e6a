"""What a store already holds of a cell, without running anything: the stages committed, and the
share of their work that the checkpoints of stages in flight have done. ``--plan`` prices only
the rest, so a grid resumed after a break is priced for what it still has to do.

The probe walks the cell's own chain (:func:`flows.single.prepare_cell`, the same refs its run
would build) with a runner that reads commits instead of computing: a stage counts as done when
its group is committed with the key its run would expect. A stage downstream of one not done
gets a token no commit writes, so it is not done either (its run would recompute it); stages that
do not depend on it (the CVAEs beside an ensemble still to fit) are still found.

A stage whose inputs are all committed but which is not committed itself may be in flight, or
stopped mid-way: a dynamics fit's checkpoint holds its epoch and batch, a learner's its update
step. A checkpoint counts only when it names the stage's current key (the run continues only
such a file); one that does not load counts as nothing done. Nothing is written or set aside.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

from cabi_core.datasets.errors import DatasetError
from cabi_core.models.dynamics import holdout_size
from cabi_core.models.fit_state import FORMAT as FIT_FORMAT
from cabi_core.models.fit_state import stage_run
from cabi_core.pipeline.config import CellConfig
from cabi_core.pipeline.layout import Committed, StageRef
from cabi_core.pipeline.train_stage import cell_run_info, checkpoint_path
from cabi_core.storage import store
from cabi_core.training.checkpoint import UnreadableCheckpoint, load_checkpoint, previous_generation
from cabi_core.training.loop import run_id

NOT_DONE = "not-committed"  # an input token no commit writes: its stage's key cannot be committed
HELD = 1.0  # the share done of a committed stage
IN_FLIGHT_MOST = 0.999  # a stage in flight is never held: its commit is still to be written

# a run's stage refs (``StageRef.stage``) by the names ``--plan`` prices them under
PRICED_AS = {"imagine": "imagine", "train": "train-agent", "evaluate": "evaluate"}


class StoreProbe:
    """A stage runner (``flows.chain.run_committed``'s signature) that only reads the store,
    collecting the stages found committed and those ready to run (inputs committed, not itself)."""

    def __init__(self) -> None:
        self.done: set[str] = set()
        self.ready: dict[str, StageRef] = {}

    def __call__(self, stage_task: Callable[..., Any], ref: StageRef, *args: Any) -> Committed:
        return Committed(ref, self.look(ref))

    def look(self, ref: StageRef) -> str:
        """The stage's commit token, or ``NOT_DONE``."""
        if NOT_DONE in ref.inputs.values():
            return NOT_DONE
        token = _committed_token(ref)
        if token is None:
            self.ready[ref.stage] = ref
            return NOT_DONE
        self.done.add(ref.stage)
        return token


def _committed_token(ref: StageRef) -> str | None:
    try:
        root = store.open_root(ref.store, mode="r")
    except Exception:  # no store yet: nothing of it is done
        return None
    return store.committed_token(root, ref.group, ref.key)


def held_shares(cfg: CellConfig, root: str, dataset_dir: str | None = None) -> dict[str, float]:
    """The share done (0–1) of each stage of ``cfg`` that the store under ``root`` holds work of,
    by its ``--plan`` name (``fit-dynamics-forward``, ``fit-cvae-backward``, ``imagine``,
    ``train-agent``, ``evaluate``: the cell is done when that is held): 1 for a committed stage,
    the checkpoint's share for one in flight; a stage with nothing done is absent. Empty when
    the cell's dataset is not on this machine."""
    from flows.single import evaluate_ref, prepare_cell  # why: the cell flow's chain, only when a root exists

    probe = StoreProbe()
    try:
        prepared = prepare_cell(cfg, root, dataset_dir, run=probe)
    except DatasetError:
        return {}
    probe.look(evaluate_ref(cfg, Committed(prepared.train, probe.look(prepared.train))))
    out = {name: HELD for stage in probe.done if (name := _priced_name(stage)) is not None}
    for stage, ref in probe.ready.items():
        name = _priced_name(stage)
        if name is not None and (share := _checkpoint_share(cfg, ref, prepared.data.ref)) > 0:
            out[name] = min(share, IN_FLIGHT_MOST)
    return out


def _priced_name(stage: str) -> str | None:
    kind, _, direction = stage.partition("-")
    if kind in ("dynamics", "cvae"):
        return f"fit-{kind}-{direction}"
    return PRICED_AS.get(stage)


def _checkpoint_share(cfg: CellConfig, ref: StageRef, data: StageRef) -> float:
    """The share of ``ref``'s work its checkpoint holds (0 without a usable one): a learner's
    update step over its steps, a dynamics fit's batches over its epochs' batches (1 once early
    stopping has ended it). CVAE fits and rollouts keep no checkpoint."""
    path = checkpoint_path(ref)
    if ref.stage == "train":
        run = run_id(cfg.train.for_seed(cfg.seed), cell_run_info(ref))  # what the loop continues
        steps = [s["step"] for s in _readable(path, previous_generation(path)) if s.get("run") == run]
        return min(1.0, max(steps, default=0) / cfg.train.steps)
    if ref.stage.startswith("dynamics-"):
        (saved,) = _readable(path) or [{}]
        if saved.get("format") != FIT_FORMAT or saved.get("run") != stage_run(ref.key):
            return 0.0
        loop = saved["loop"]
        if loop["stopped"]:
            return 1.0
        rows = int(store.open_root(data.store, mode="r")[data.group].attrs["summary"]["transitions"])
        batches = math.ceil((rows - holdout_size(rows, cfg.dynamics)) / cfg.dynamics.batch_size)
        return min(1.0, (loop["epoch"] * batches + loop["batch"]) / (cfg.dynamics.epochs * batches))
    return 0.0


def _readable(*paths: Path) -> list[dict[str, Any]]:
    out = []
    for path in paths:
        try:
            out.append(load_checkpoint(path))
        except (FileNotFoundError, UnreadableCheckpoint):
            continue
    return out
