"""A Prefect cache policy that trusts the Zarr commit, not Prefect's own record.

Prefect's default policy folds the flow-run id into the key, so nothing is reused across runs.
``CommittedStage`` keys a stage task by its :class:`~cabi_core.pipeline.layout.StageRef` (store, group and
the stage key, which already hashes config, version and input tokens). Before Prefect looks the
key up, the policy checks the store: if the group is not committed with that key (never run,
deleted, half-written, recomputed by a newer config), any record Prefect holds under the key is
stale and is removed, so the task runs instead of showing a Cached state over missing data.
A task therefore shows Cached exactly when its committed group exists.

The task body checks the store too (a committed group found without a Prefect record — another
machine, a fresh Prefect database — is reused, not recomputed).
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

from prefect.cache_policies import CachePolicy

from cabi_core.pipeline.layout import StageRef, digest
from cabi_core.storage import store
from tasks import storage as s3_credentials  # registers the Prefect block as a source of S3 credentials

__all__ = ["CommittedStage", "s3_credentials", "stage_is_committed"]

log = logging.getLogger("cabi.cache")


def stage_is_committed(ref: StageRef) -> bool:
    """Whether the stage's group is committed with its key, intact, and reachable: metadata
    above it that is missing or unreadable makes it not committed, so the task runs and its
    body repairs that metadata (a Cached task would skip the repair)."""
    try:
        root = store.open_root(ref.store, mode="r")
    except Exception:  # no store yet, or root metadata that does not parse: the task sees to it
        return False
    if store.damaged_parents(root, ref.group):
        return False
    return store.committed_token(root, ref.group, ref.key, verify=True) is not None


class CommittedStage(CachePolicy):
    """Key = (store, group, stage key) of the task's ``ref`` argument; the commit is the truth."""

    def compute_key(
        self, task_ctx: Any, inputs: dict[str, Any], flow_parameters: dict[str, Any], **kwargs: Any
    ) -> str | None:
        ref = inputs.get("ref")
        if ref is None:
            return None
        ref = ref if isinstance(ref, StageRef) else StageRef.model_validate(ref)
        key = "cabi-" + digest({"store": ref.store, "group": ref.group, "key": ref.key}, length=32)
        if not stage_is_committed(ref):
            _forget(task_ctx, key)
        return key


def _forget(task_ctx: Any, key: str) -> None:
    """Remove Prefect's record under ``key`` (local result storage; others are left alone)."""
    result_store = getattr(task_ctx, "result_store", None)
    if result_store is None:
        return
    for storage in (result_store.metadata_storage, result_store.result_storage):
        resolve = getattr(storage, "_resolve_path", None)
        if resolve is None:
            continue
        try:
            path = Path(str(resolve(key)))
        except Exception:  # a storage that cannot map keys to paths keeps its records
            continue
        if path.is_file():
            path.unlink()
            log.info("removed the stale cache record %s (its group is not committed)", key)
