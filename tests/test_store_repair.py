"""Damaged metadata never blocks a stage: a committed group whose ``zarr.json`` is garbage or
gone counts as not done (with a warning naming it) and is wiped below zarr, so it can be
recomputed; the attribute-free metadata of a store's root and of a stage family is rewritten
(with a warning naming the file), so the groups under it show up in listings again."""

from __future__ import annotations

import logging
import os
from pathlib import Path

import numpy as np
import pytest

from cabi_core.pipeline.layout import StageRef
from cabi_core.storage import store
from tasks.cache import stage_is_committed


def reopen(path: Path, mode: str = "a"):
    return store.open_root(path, mode=mode)


def warnings_of(caplog) -> str:
    return "\n".join(r.getMessage() for r in caplog.records if r.levelno >= logging.WARNING)


def recommit(path: Path) -> str:
    """Compute the stage again into its group, as a stage task does after a wipe."""
    group = store.begin_group(reopen(path), "stage/slot")
    store.write_arrays(group, {"bias": np.zeros(3)})
    return store.commit_stage(group, "k1", {"summary": {}})


def test_a_garbage_group_zarr_json_is_wiped_and_the_stage_recomputed(committed, caplog):
    path, token = committed
    (path / "stage" / "slot" / "zarr.json").write_bytes(os.urandom(64))
    with caplog.at_level(logging.WARNING, logger="cabi.store"):
        for _ in range(3):  # the cache's check, the lease holder's re-check, a later stage's parent check
            assert store.committed_token(reopen(path), "stage/slot", "k1", verify=True) is None
        new = recommit(path)  # below zarr: zarr's own delete parses the garbage and raises
    said = warnings_of(caplog).splitlines()
    assert len(said) == 1 and "stage/slot cannot be read" in said[0]  # one damaged group, one warning
    assert new != token and store.committed_token(reopen(path), "stage/slot", "k1", verify=True) == new
    assert not (path / "stage" / "slot" / "weights").exists()  # the old arrays went with the wipe
    caplog.clear()
    (path / "stage" / "slot" / "zarr.json").write_bytes(os.urandom(64))  # damaged again after the rewrite
    with caplog.at_level(logging.WARNING, logger="cabi.store"):
        assert store.committed_token(reopen(path), "stage/slot", "k1") is None
    assert "stage/slot cannot be read" in warnings_of(caplog)


def test_a_group_wiped_without_being_asked_about_says_why(committed, caplog):
    path, _ = committed
    (path / "stage" / "slot" / "zarr.json").write_bytes(os.urandom(64))
    with caplog.at_level(logging.WARNING, logger="cabi.store"):
        recommit(path)
    assert "stage/slot: its zarr.json is unreadable" in warnings_of(caplog)


def test_a_deleted_group_zarr_json_is_named_and_recomputed(committed, caplog):
    path, _ = committed
    (path / "stage" / "slot" / "zarr.json").unlink()
    with caplog.at_level(logging.WARNING, logger="cabi.store"):
        assert store.committed_token(reopen(path), "stage/slot", "k1", verify=True) is None
    assert "stage/slot has files but no group metadata" in warnings_of(caplog)
    new = recommit(path)
    assert store.committed_token(reopen(path), "stage/slot", "k1", verify=True) == new
    assert sorted(reopen(path)["stage/slot"].array_keys()) == ["bias"]


@pytest.mark.parametrize("damage", ["delete", "garbage"])
def test_a_damaged_family_zarr_json_is_noticed_and_rewritten(committed, damage, caplog):
    path, token = committed
    meta = path / "stage" / "zarr.json"
    meta.unlink() if damage == "delete" else meta.write_bytes(b"\x8b" + os.urandom(40))
    root = reopen(path)
    assert store.damaged_parents(root, "stage/slot") == ["stage/zarr.json"]
    ref = StageRef(stage="stage", store=str(path), group="stage/slot", key="k1")
    assert not stage_is_committed(ref)  # so the stage's task runs (and repairs) instead of being Cached
    with caplog.at_level(logging.WARNING, logger="cabi.store"):
        assert store.repair_parents(root, "stage/slot") == ["stage/zarr.json"]
    assert f"{path}/stage/zarr.json is " in warnings_of(caplog)
    root = reopen(path, "r")
    assert list(root.group_keys()) == ["stage"] and list(root["stage"].group_keys()) == ["slot"]
    assert store.committed_token(root, "stage/slot", "k1", verify=True) == token  # nothing recomputed
    assert stage_is_committed(ref)


@pytest.mark.parametrize("damage", ["delete", "garbage", "truncate"])
def test_damaged_root_metadata_is_rewritten_when_the_store_is_opened(committed, damage, caplog):
    path, token = committed
    meta = path / "zarr.json"
    if damage == "delete":
        meta.unlink()
    elif damage == "garbage":
        meta.write_bytes(os.urandom(len(meta.read_bytes())))
    else:
        meta.write_bytes(meta.read_bytes()[:10])
    with caplog.at_level(logging.WARNING, logger="cabi.store"):
        root = reopen(path)
    assert f"{path}/zarr.json is " in warnings_of(caplog)
    assert list(root.group_keys()) == ["stage"]
    assert store.committed_token(root, "stage/slot", "k1", verify=True) == token


def test_an_intact_store_is_left_alone(committed, caplog, tmp_path):
    path, token = committed
    before = {p: p.read_bytes() for p in path.rglob("*") if p.is_file()}
    with caplog.at_level(logging.WARNING, logger="cabi.store"):
        root = reopen(path)
        assert store.repair_parents(root, "stage/slot") == [] and store.damaged_parents(root, "stage/slot") == []
        assert store.committed_token(root, "stage/slot", "k1", verify=True) == token
        new = store.open_root(tmp_path / "new.zarr")  # a store not created yet is not damaged
        assert store.committed_token(new, "stage/slot", "k1") is None
    assert warnings_of(caplog) == ""
    assert before == {p: p.read_bytes() for p in path.rglob("*") if p.is_file()}
