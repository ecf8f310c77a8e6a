"""`deployments.stack` acts only on its own processes: a recorded pid that the system has since
given to another process is never signalled, and `up` refuses a port something listens on."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from cabi_core.processes import pid_alive
from deployments import stack
from tests.helpers import REPO_ROOT

SLEEP = "import time; time.sleep(300)"


@pytest.fixture
def sleepers():
    """Start long sleeps (extra argv words make their command lines); stop every one by pid."""
    started: list[subprocess.Popen] = []

    def start(*argv: str, env: dict[str, str] | None = None) -> subprocess.Popen:
        proc = subprocess.Popen([sys.executable, "-c", SLEEP, *argv], env=env, start_new_session=True)
        started.append(proc)
        return proc

    yield start
    for proc in started:
        if proc.poll() is None:
            proc.kill()
        proc.wait(timeout=10)


def write_record(state: Path, pids: dict[str, int], processes: dict | None = None) -> None:
    record = {"api_url": "http://127.0.0.1:1/api", "port": 1, "pool": "cabi", "pids": pids}
    if processes is not None:
        record["processes"] = processes
    state.mkdir(parents=True, exist_ok=True)
    (state / "stack.json").write_text(json.dumps(record))


def test_a_recorded_pid_now_held_by_another_process_is_left_alone(tmp_path, sleepers):
    other = sleepers()
    identity = stack.process_identity(other.pid)
    earlier = {**identity, "start_ticks": identity["start_ticks"] - 100}  # the process the stack had started
    write_record(tmp_path, {"worker-0": other.pid}, {"worker-0": earlier})
    status = stack.status(tmp_path)
    assert status["alive"] == {"worker-0": False} and status["not_ours"] == ["worker-0"]
    out = subprocess.run(
        [sys.executable, "-m", "deployments.stack", "down", "--state-dir", str(tmp_path)],
        cwd=REPO_ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 0 and "stopped: []" in out.stdout and "left alone" in out.stdout, out.stdout
    assert pid_alive(other.pid)


def test_a_recorded_process_that_still_matches_is_stopped(tmp_path, sleepers):
    ours = sleepers()
    record = {"api_url": "http://127.0.0.1:1/api", "port": 1, "pool": "cabi"}
    stack.record_process(record, "worker-0", ours.pid)
    stack._write_stack(tmp_path, record)
    assert stack.status(tmp_path)["alive"] == {"worker-0": True}
    assert stack.down(tmp_path) == [ours.pid]
    ours.wait(timeout=10)
    assert stack.status(tmp_path)["pids"] == {}


def test_a_record_without_identities_matches_by_command_and_prefect_home(tmp_path, sleepers):
    """Records written before start times were kept: a process counts as the stack's only when
    it runs the stack's command for that name with this state folder's PREFECT_HOME."""
    home = {**os.environ, "PREFECT_HOME": str(tmp_path / "prefect-home")}
    worker = sleepers("prefect", "worker", "start", "--pool", "cabi", "--name", "cabi-worker-0", env=home)
    stranger = sleepers("prefect", "worker", "start", "--pool", "cabi", "--name", "cabi-worker-1")  # other home
    unrelated = sleepers(env=home)
    write_record(tmp_path, {"worker-0": worker.pid, "worker-1": stranger.pid, "server": unrelated.pid})
    assert stack.status(tmp_path)["alive"] == {"worker-0": True, "worker-1": False, "server": False}
    assert stack.down(tmp_path) == [worker.pid]
    worker.wait(timeout=10)
    assert pid_alive(stranger.pid) and pid_alive(unrelated.pid)


def test_up_on_a_busy_port_exits_non_zero_naming_port_and_holder(tmp_path):
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        out = subprocess.run(
            [
                sys.executable,
                "-m",
                "deployments.stack",
                "up",
                "--port",
                str(port),
                "--state-dir",
                str(tmp_path / "state"),
            ],
            cwd=REPO_ROOT,
            capture_output=True,
            text=True,
            timeout=60,
        )
    assert out.returncode == 1
    assert f"error: port {port} is already in use by pid {os.getpid()} (" in out.stderr, out.stderr
    assert "Traceback" not in out.stderr and not (tmp_path / "state" / "stack.json").exists()
