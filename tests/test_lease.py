"""Per-stage leases: mutual exclusion across threads and processes, stale-lease recovery."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time

import pytest

from cabi_core.pipeline.lease import LeaseTimeout, lease, lease_path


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
