"""Per-stage leases: mutual exclusion across threads and processes, stale-lease recovery."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time

import pytest

from cabi_core.storage.lease import LeaseTimeout, lease, lease_path


def test_a_second_taker_waits_for_the_first(tmp_path):
    path = tmp_path / "x.lease"
    events: list[str] = []

    def second():
        with lease(path, poll=0.05):
            events.append("second in")

    with lease(path):
        t = threading.Thread(target=second)
        t.start()
        time.sleep(0.5)
        events.append("first out")
    t.join(5)
    assert events == ["first out", "second in"]
    assert not path.exists()


def test_a_waiter_says_who_holds_the_lease_and_how_long_the_wait_can_be(tmp_path, caplog):
    import json
    import logging
    import os

    path = tmp_path / "x.lease"
    path.write_text(json.dumps({"host": "elsewhere", "pid": 4242}))  # a holder on another machine
    os.utime(path)
    with (
        caplog.at_level(logging.WARNING, logger="cabi.lease"),
        pytest.raises(LeaseTimeout),
        lease(path, timeout=0.2, poll=0.05, stale_after=90),
    ):
        pass
    (line,) = [r.getMessage() for r in caplog.records if "waiting for" in r.getMessage()]
    assert "pid 4242 on elsewhere (another host)" in line and "at most 90 s" in line


def test_timeout_names_the_holder(tmp_path):
    path = tmp_path / "x.lease"
    with lease(path), pytest.raises(LeaseTimeout, match="still held"), lease(path, timeout=0.3, poll=0.05):
        pass


def test_a_lease_of_a_dead_process_is_broken(tmp_path):
    path = tmp_path / "x.lease"
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    import socket

    path.write_text(json.dumps({"host": socket.gethostname(), "pid": int(dead.stdout), "since": 0}))
    started = time.monotonic()
    with lease(path, stale_after=3600):
        assert json.loads(path.read_text())["pid"] == os.getpid()
    assert time.monotonic() - started < 2


def test_a_lease_without_heartbeats_goes_stale(tmp_path):
    path = tmp_path / "x.lease"
    path.write_text(json.dumps({"host": "another-machine", "pid": 1, "since": 0}))
    old = time.time() - 120
    os.utime(path, (old, old))
    with lease(path, stale_after=60):
        assert json.loads(path.read_text())["pid"] == os.getpid()


def test_the_holder_keeps_its_lease_fresh(tmp_path):
    path = tmp_path / "x.lease"
    with lease(path, heartbeat=0.1):
        first = path.stat().st_mtime
        time.sleep(0.5)
        assert path.stat().st_mtime > first


def test_lease_files_live_outside_the_store():
    p = lease_path("/root/hopper-medium/seed0.zarr", "dynamics-forward/abc")
    assert str(p) == "/root/hopper-medium/locks/seed0/dynamics-forward-abc.lease"


def _break_as_another_taker(path):
    """What a breaker that judged our lease stale leaves: the file holds another holder."""
    path.unlink()
    path.write_text(json.dumps({"host": "other", "pid": 1, "since": time.time(), "id": "theirs"}))


def test_a_holder_whose_lease_was_broken_commits_nothing(tmp_path):
    """A writes w0; B breaks the lease and wipes the group; A writes w1: A must not commit a
    group holding only w1 (the checksums would cover w1 alone and verify)."""
    import numpy as np

    from cabi_core.storage import store
    from cabi_core.storage.lease import LeaseLost, stage_lease

    path = str(tmp_path / "ds" / "seed0.zarr")
    with stage_lease(path, "stage/slot") as held:
        group = store.begin_group(store.open_root(path), "stage/slot")
        store.write_arrays(group, {"w0": np.arange(3.0)})
        _break_as_another_taker(lease_path(path, "stage/slot"))
        store.begin_group(store.open_root(path), "stage/slot")  # B starts over
        store.write_arrays(group, {"w1": np.arange(3.0)})
        with pytest.raises(LeaseLost, match=r"stage group stage/slot: lease .* lost .*rewritten by another taker"):
            held.ensure_held()
    assert store.committed_token(store.open_root(path), "stage/slot", "k") is None
    assert json.loads(lease_path(path, "stage/slot").read_text())["id"] == "theirs"  # B's lease left alone


def test_the_heartbeat_notices_a_removed_lease_file(tmp_path):
    path = tmp_path / "x.lease"
    with lease(path, heartbeat=0.05) as held:
        path.unlink()
        assert held.lost.wait(2)
        held.thread.join(2)  # it sets the event just before it returns
        assert not held.thread.is_alive()  # it stops beating a lease that is not its own
    assert "removed" in held.why


def test_a_heartbeat_that_keeps_failing_loses_the_lease_before_it_goes_stale(tmp_path, monkeypatch):
    from cabi_core.storage import lease as lease_module
    from cabi_core.storage.lease import LeaseLost

    path = tmp_path / "x.lease"
    with lease(path, heartbeat=0.05, stale_after=0.4) as held:  # silent for 0.3 s at most
        monkeypatch.setattr(lease_module.os, "utime", lambda p: (_ for _ in ()).throw(PermissionError(13, "denied")))
        assert held.lost.wait(2)
        with pytest.raises(LeaseLost, match="no heartbeat succeeded"):
            held.ensure_held()


def test_a_dead_heartbeat_thread_is_a_lost_lease(tmp_path, monkeypatch):
    from cabi_core.storage import lease as lease_module
    from cabi_core.storage.lease import LeaseLost

    def crash(*args):
        raise RuntimeError("boom")

    monkeypatch.setattr(lease_module, "_beat", crash)
    monkeypatch.setattr(threading, "excepthook", lambda args: None)  # the crash is the point
    with lease(tmp_path / "x.lease", heartbeat=0.05) as held:
        held.thread.join(2)
        with pytest.raises(LeaseLost, match=r"heartbeat failed .*boom"):
            held.ensure_held()


def test_a_heartbeat_thread_gone_without_a_word_is_a_lost_lease(tmp_path):
    from cabi_core.storage.lease import LeaseLost

    with lease(tmp_path / "x.lease", heartbeat=60) as held:
        held.thread = threading.Thread(target=lambda: None)  # as if it had ended
        held.thread.start()
        held.thread.join()
        with pytest.raises(LeaseLost, match="heartbeat thread stopped"):
            held.ensure_held()


def test_a_held_lease_passes_the_check(tmp_path):
    with lease(tmp_path / "x.lease", heartbeat=0.05) as held:
        time.sleep(0.2)
        held.ensure_held()


def test_roots_without_leases_get_a_handle_that_never_raises():
    from cabi_core.storage.lease import stage_lease

    with stage_lease("memory://bucket/ds/seed0.zarr", "stage/slot") as held:
        held.ensure_held()
        assert held.where is None


@pytest.mark.parametrize("body", ["[1, 2]", '"text"', '{"host": "HOST", "pid": "not a pid"}'])
def test_a_malformed_lease_body_waits_for_expiry_instead_of_crashing(tmp_path, body):
    import socket

    path = tmp_path / "x.lease"
    path.write_text(body.replace("HOST", socket.gethostname()))
    with pytest.raises(LeaseTimeout), lease(path, timeout=0.2, poll=0.05):
        pass
    old = time.time() - 120
    os.utime(path, (old, old))
    with lease(path, stale_after=60) as held:
        assert json.loads(path.read_text())["pid"] == os.getpid()
        held.ensure_held()


def test_a_stage_whose_lease_was_taken_over_fails_and_the_new_holders_commit_stands(tmp_path):
    """The stage's own path (tasks.cell.run_stage): A loses its lease mid-compute to B, who
    commits; A's attempt raises LeaseLost instead of committing over B, and a rerun reuses B's."""
    import numpy as np

    from cabi_core.pipeline.layout import StageRef
    from cabi_core.storage import store
    from cabi_core.storage.lease import LeaseLost
    from tasks.cell import run_stage

    path = str(tmp_path / "ds" / "seed0.zarr")
    ref = StageRef(stage="stage", store=path, group="stage/slot", key="k")
    tokens = []

    def compute(group):
        store.write_arrays(group, {"w0": np.arange(3.0)})
        _break_as_another_taker(lease_path(path, ref.group))
        b = store.begin_group(store.open_root(path), ref.group)  # B wipes and computes
        store.write_arrays(group, {"w1": np.ones(3)})  # A goes on writing
        store.write_arrays(b, {"w0": np.arange(3.0), "w1": np.arange(3.0)})
        tokens.append(store.commit_stage(b, ref.key, {}))  # B commits first
        return {}

    with pytest.raises(LeaseLost, match="stage group stage/slot"):
        run_stage(ref, compute)
    lease_path(path, ref.group).unlink()  # B is done
    assert store.committed_token(store.open_root(path), ref.group, ref.key, verify=True) == tokens[0]
    assert run_stage(ref, lambda g: pytest.fail("recomputed"))["token"] == tokens[0]


def test_stacked_training_commits_no_cell_when_one_cells_lease_was_lost(tmp_path, monkeypatch):
    """Seeds trained together: each cell has its lease (same group name in each seed's store);
    one lost means no cell is committed by this attempt, not the ones before it."""
    from contextlib import ExitStack
    from types import SimpleNamespace

    import torch

    import tasks.cell as cell
    from cabi_core.pipeline.layout import StageRef
    from cabi_core.storage import store
    from cabi_core.storage.lease import LeaseLost, stage_lease

    refs = [StageRef(stage="t", store=str(tmp_path / f"seed{i}.zarr"), group="t/slot", key="k") for i in range(2)]
    runs = [SimpleNamespace(ref=r, device=torch.device("cpu"), checkpoint=None) for r in refs]
    monkeypatch.setattr(cell, "train_cells_stacked", lambda todo, groups, *a: [{} for _ in todo])
    with ExitStack() as leases:
        held = {(r.store, r.group): leases.enter_context(stage_lease(r.store, r.group)) for r in refs}
        _break_as_another_taker(lease_path(refs[1].store, refs[1].group))
        with pytest.raises(LeaseLost, match=f"lease {lease_path(refs[1].store, 't/slot')} lost"):
            cell._train_stacked(runs, "fp32", held)
    assert all(store.committed_token(store.open_root(r.store), r.group, r.key) is None for r in refs)
