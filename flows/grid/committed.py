"""Which of a cell's stages a store already holds, without running any: what ``--plan`` leaves
out of the price of a grid started before.

The probe walks the cell's own chain (:func:`flows.single.prepare_cell`, the same refs its run
would build) with a runner that reads commits instead of computing: a stage counts as done when
its group is committed with the key its run would expect. A stage downstream of one not done
gets a token no commit writes, so it is not done either (its run would recompute it); stages that
do not depend on it (the CVAEs beside an ensemble still to fit) are still found.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from cabi_core.datasets.errors import DatasetError
from cabi_core.pipeline.config import CellConfig
from cabi_core.pipeline.layout import Committed, StageRef
from cabi_core.storage import store

NOT_DONE = "not-committed"  # an input token no commit writes: its stage's key cannot be committed

# a run's stage refs (``StageRef.stage``) by the names ``--plan`` prices them under
PRICED_AS = {"imagine": "imagine", "train": "train-agent"}


class StoreProbe:
    """A stage runner (``flows.chain.run_committed``'s signature) that only reads the store,
    collecting the stages found committed."""

    def __init__(self) -> None:
        self.done: set[str] = set()

    def __call__(self, stage_task: Callable[..., Any], ref: StageRef, *args: Any) -> Committed:
        token = None if NOT_DONE in ref.inputs.values() else _committed_token(ref)
        if token is None:
            return Committed(ref, NOT_DONE)
        self.done.add(ref.stage)
        return Committed(ref, token)


def _committed_token(ref: StageRef) -> str | None:
    try:
        root = store.open_root(ref.store, mode="r")
    except Exception:  # no store yet: nothing of it is done
        return None
    return store.committed_token(root, ref.group, ref.key)


def committed_stages(cfg: CellConfig, root: str, dataset_dir: str | None = None) -> set[str]:
    """The stages of ``cfg`` committed under ``root``, by their ``--plan`` names (``fit-dynamics-forward``,
    ``fit-cvae-backward``, ``imagine``, ``train-agent``); empty when its dataset is not on this machine."""
    from flows.single import prepare_cell  # why: the cell flow's chain, loaded only when a root exists

    probe = StoreProbe()
    try:
        prepared = prepare_cell(cfg, root, dataset_dir, run=probe)
    except DatasetError:
        return set()
    if NOT_DONE not in prepared.train.inputs.values() and _committed_token(prepared.train) is not None:
        probe.done.add("train")
    return {name for stage in probe.done if (name := _priced_name(stage)) is not None}


def _priced_name(stage: str) -> str | None:
    kind, _, direction = stage.partition("-")
    if kind in ("dynamics", "cvae"):
        return f"fit-{kind}-{direction}"
    return PRICED_AS.get(stage)
