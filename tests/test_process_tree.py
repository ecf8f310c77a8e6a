"""Stopping a stack process stops what it started: a Prefect worker runs each flow run in a
session of its own, which its process group does not reach (the soak left one such run behind)."""

from __future__ import annotations

import signal
import subprocess
import sys
import time

from cabi_core.processes import pid_alive
from deployments import stack

# a parent in its own session (as the stack starts a worker) whose child starts a session of its
# own (as the worker starts a flow run); the parent prints the child's pid
TREE = """
import subprocess, sys, time
child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(600)"], start_new_session=True)
print(child.pid, flush=True)
time.sleep(600)
"""


def start_tree() -> tuple[subprocess.Popen, int]:
    parent = subprocess.Popen([sys.executable, "-c", TREE], stdout=subprocess.PIPE, text=True, start_new_session=True)
    child = int(parent.stdout.readline())
    return parent, child


def wait_dead(pids: list[int], timeout: float = 10.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if not any(pid_alive(p) for p in pids):
            return True
        time.sleep(0.1)
    return False


def test_stop_pid_stops_the_runs_a_worker_started_in_their_own_sessions():
    parent, child = start_tree()
    try:
        assert child in stack.descendants(parent.pid)
        stack.stop_pid(parent.pid, timeout=5)
        parent.wait(timeout=10)
        assert wait_dead([child]), "the child in its own session survived"
    finally:
        for pid in (parent.pid, child):
            if pid_alive(pid):
                stack.kill_tree(pid)
        parent.stdout.close()


def test_kill_tree_sigkills_the_worker_and_its_runs():
    parent, child = start_tree()
    try:
        assert set(stack.kill_tree(parent.pid, signal.SIGKILL)) >= {parent.pid, child}
        parent.wait(timeout=10)
        assert wait_dead([child])
    finally:
        for pid in (parent.pid, child):
            if pid_alive(pid):
                stack.kill_tree(pid)
        parent.stdout.close()
