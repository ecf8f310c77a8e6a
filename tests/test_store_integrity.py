"""Committed groups carry checksums: a truncated or altered chunk, a missing array or attrs that
do not parse make the group count as not done (with a warning naming it), never as valid."""

from __future__ import annotations

import logging

import pytest

from cabi_core.storage import store


def reopen(path):
    return store.open_root(path, mode="r")


def test_an_intact_group_verifies(committed):
    path, token = committed
    assert store.committed_token(reopen(path), "stage/slot", "k1", verify=True) == token
    assert store.committed_token(reopen(path), "stage/slot", "other-key", verify=True) is None
    assert set(reopen(path)["stage/slot"].attrs["checksums"]) == {"bias", "weights", "episodes/returns"}


def chunk_files(path, array):
    return sorted(p for p in (path / "stage" / "slot" / array).rglob("*") if p.is_file() and p.name != "zarr.json")


@pytest.mark.parametrize("damage", ["truncate", "flip", "delete-chunk", "delete-array", "nested", "attrs"])
def test_damage_is_detected_and_named(committed, damage, caplog):
    path, _ = committed
    if damage == "truncate":
        chunk = chunk_files(path, "weights")[0]
        chunk.write_bytes(chunk.read_bytes()[: len(chunk.read_bytes()) // 2])
    elif damage == "flip":
        chunk = chunk_files(path, "weights")[0]
        data = bytearray(chunk.read_bytes())
        data[len(data) // 2] ^= 0xFF
        chunk.write_bytes(bytes(data))
    elif damage == "delete-chunk":
        chunk_files(path, "bias")[0].unlink()
    elif damage == "delete-array":
        import shutil

        shutil.rmtree(path / "stage" / "slot" / "bias")
    elif damage == "nested":
        chunk = chunk_files(path, "episodes/returns")[0]
        chunk.write_bytes(b"\0" * 8)
    else:
        meta = path / "stage" / "slot" / "zarr.json"
        meta.write_text(meta.read_text()[:40])
    with caplog.at_level(logging.WARNING, logger="cabi.store"):
        assert store.committed_token(reopen(path), "stage/slot", "k1", verify=True) is None
    assert "stage/slot" in caplog.text and ("corrupt" in caplog.text or "cannot be read" in caplog.text)
