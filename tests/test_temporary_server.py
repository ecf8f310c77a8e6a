"""A command without PREFECT_API_URL runs on a temporary Prefect server of its own, which stops
with the command however the command ends: normally, or SIGKILLed (the kernel's parent-death
signal reaches the server, where Prefect's own ephemeral server kept running)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pytest

from cabi_core.storage.lease import pid_alive
from deployments import stack
from tests.helpers import REPO_ROOT, cli_env, last_json, run_quick_cell


def wait_for(predicate, timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.2)
    return False


def servers_under(pid: int) -> list[int]:
    """The uvicorn processes started by ``pid`` (read before it dies)."""
    found = []
    for child in stack.descendants(pid):
        try:
            with open(f"/proc/{child}/cmdline", "rb") as f:
                if b"uvicorn" in f.read():
                    found.append(child)
        except OSError:
            continue
    return found


FLOW_ON_COMMAND_SERVER = """
from prefect import flow, task
from prefect.client.orchestration import get_client
from flows.server import command_server

@task
def double(x):
    return 2 * x

@flow(log_prints=True)
def small(x):
    for i in range(200):
        print("line", i)
    return double(x)

with command_server() as url:
    result = small(21)
    with get_client(sync_client=True) as client:
        print(url, str(client.api_url).rstrip("/"), result, len(client.read_flow_runs()), flush=True)
"""


def test_a_flow_runs_on_the_commands_own_temporary_server(tmp_path):
    out = subprocess.run(
        [sys.executable, "-c", FLOW_ON_COMMAND_SERVER],
        cwd=REPO_ROOT,
        env=cli_env(tmp_path),
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    url, client_url, result, runs = out.stdout.split()
    assert url.startswith("http://127.0.0.1:") and client_url == url
    assert (result, runs) == ("42", "1")
    assert "Starting temporary server" not in out.stderr  # Prefect's own ephemeral server was not used
    assert "Error logging to API" not in out.stderr  # queued logs were sent before the server stopped


@pytest.mark.slow
def test_a_quick_cell_runs_on_its_own_temporary_server(tmp_path):
    out = run_quick_cell(tmp_path / "root", cli_env(tmp_path))
    assert out.returncode == 0, out.stderr[-3000:]
    assert last_json(out.stdout)["score"] is not None
    assert "Starting temporary server" not in out.stderr
    assert "Traceback" not in out.stderr


def test_a_sigkilled_command_takes_its_temporary_server_with_it(tmp_path):
    code = (
        "import time\n"
        "from flows.server import command_server\n"
        "with command_server() as url:\n"
        "    print(url, flush=True)\n"
        "    time.sleep(600)\n"
    )
    cmd = subprocess.Popen(
        [sys.executable, "-c", code], cwd=REPO_ROOT, env=cli_env(tmp_path), stdout=subprocess.PIPE, text=True
    )
    server: list[int] = []
    try:
        url = cmd.stdout.readline().strip()
        assert url.startswith("http://127.0.0.1:"), url
        server = servers_under(cmd.pid)
        assert len(server) == 1, server
        os.kill(cmd.pid, signal.SIGKILL)
        cmd.wait(timeout=10)
        assert wait_for(lambda: not pid_alive(server[0]), timeout=30), "the temporary server outlived its command"
    finally:
        for pid in [cmd.pid, *server]:
            if pid_alive(pid):
                os.kill(pid, signal.SIGKILL)
        cmd.stdout.close()
