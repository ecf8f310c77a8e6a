"""Bring the local stack up and down: Prefect server (127.0.0.1, SQLite), the process work pool,
the deployments, the zombie-run automation, and a worker.

    python -m deployments.stack up   [--port 4200] [--workers 1] [--state-dir .cabi-stack]
    python -m deployments.stack down [--state-dir .cabi-stack]
    python -m deployments.stack status
    python -m deployments.stack restart server|worker-N   # after a crash

``up`` on a machine with nothing running starts everything and prints the dashboard URL and the
``PREFECT_API_URL`` to export; ``down`` stops every process it started, by the process ids
recorded in ``<state-dir>/stack.json``. The server's database and home live in the state folder,
so the dashboard keeps its history across restarts. Workers run flow runs with heartbeats every
30 s, which is what lets the automation mark a killed run Crashed.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path
from typing import Any

from cabi_core.lease import pid_alive
from deployments.register import POOL, REPO, setup

HEARTBEAT_SECONDS = 30
DEFAULT_STATE = REPO / ".cabi-stack"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def prefect_env(state: Path, api_url: str | None = None, **extra: str) -> dict[str, str]:
    """The environment of every process of the stack: its own PREFECT_HOME, no analytics."""
    env = dict(os.environ)
    env.update(PREFECT_HOME=str(state / "prefect-home"), PREFECT_SERVER_ANALYTICS_ENABLED="false",
               PREFECT_CLI_PROMPT="false", PYTHONUNBUFFERED="1")
    if api_url:
        env["PREFECT_API_URL"] = api_url
    env.update(extra)
    return env


def _spawn(args: list[str], env: dict[str, str], log: Path) -> int:
    """A detached child (own session, so ``down`` can stop its whole process group)."""
    log.parent.mkdir(parents=True, exist_ok=True)
    with open(log, "ab") as out:
        proc = subprocess.Popen(args, env=env, stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                start_new_session=True, cwd=REPO)
    return proc.pid


def wait_healthy(api_url: str, timeout: float = 120.0, pid: int | None = None) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pid is not None and not pid_alive(pid):
            raise RuntimeError(f"the Prefect server (pid {pid}) exited during start-up")
        try:
            with urllib.request.urlopen(f"{api_url}/health", timeout=2) as resp:
                if resp.status == 200:
                    return
        except (urllib.error.URLError, OSError):
            pass
        time.sleep(0.5)
    raise TimeoutError(f"the Prefect server at {api_url} was not healthy within {timeout:.0f} s")


def worker_limit() -> int:
    """Flow runs a worker runs at once: one per core (a cell uses one torch thread), plus one
    slot for a grid run in dispatch mode, which waits on its cells while holding a slot."""
    return (os.cpu_count() or 1) + 1


def start_worker(state: Path, api_url: str, pool: str, index: int, extra_env: dict[str, str] | None = None,
                 limit: int | None = None) -> int:
    env = prefect_env(state, api_url, PREFECT_FLOWS_HEARTBEAT_FREQUENCY=str(HEARTBEAT_SECONDS),
                      OMP_NUM_THREADS="1", **(extra_env or {}))
    return _spawn([sys.executable, "-m", "prefect", "worker", "start", "--pool", pool, "--type", "process",
                   "--name", f"cabi-worker-{index}",
                   "--limit", str(limit or worker_limit())], env, state / "logs" / f"worker-{index}.log")


def up(state: Path = DEFAULT_STATE, port: int | None = 4200, workers: int = 1, pool: str = POOL,
       worker_env: dict[str, str] | None = None) -> dict[str, Any]:
    """Start server, pool, deployments, automation and workers; returns the recorded stack."""
    state = state.resolve()
    if (state / "stack.json").exists() and any(pid_alive(p) for p in read_stack(state).get("pids", {}).values()):
        raise RuntimeError(f"a stack is already running from {state} (stop it with: python -m deployments.stack down)")
    port = port or free_port()
    api_url = f"http://127.0.0.1:{port}/api"
    server = start_server(state, port)
    record: dict[str, Any] = {"api_url": api_url, "ui_url": f"http://127.0.0.1:{port}", "pool": pool,
                              "port": port, "pids": {"server": server}, "started_at": time.time()}
    _write_stack(state, record)
    try:
        wait_healthy(api_url, pid=server)
        _setup_in_subprocess(state, api_url, pool)
        for i in range(workers):
            record["pids"][f"worker-{i}"] = start_worker(state, api_url, pool, i, worker_env)
            _write_stack(state, record)
    except BaseException:
        down(state)
        raise
    return record


def start_server(state: Path, port: int) -> int:
    """The Prefect server on 127.0.0.1; its SQLite database lives in the state folder, so a
    restarted server has the same history."""
    api_url = f"http://127.0.0.1:{port}/api"
    env = prefect_env(state, None, PREFECT_UI_API_URL=api_url)
    return _spawn([sys.executable, "-m", "prefect", "server", "start", "--host", "127.0.0.1", "--port", str(port)],
                  env, state / "logs" / "server.log")


def restart(state: Path, name: str, worker_env: dict[str, str] | None = None) -> int:
    """Start the recorded ``server`` or ``worker-<i>`` again (after a crash); returns its pid."""
    state = state.resolve()
    record = read_stack(state)
    if name == "server":
        pid = start_server(state, int(record["port"]))
        wait_healthy(record["api_url"], pid=pid)
    else:
        pid = start_worker(state, record["api_url"], record["pool"], int(name.split("-")[1]), worker_env)
    record["pids"][name] = pid
    _write_stack(state, record)
    return pid


def _setup_in_subprocess(state: Path, api_url: str, pool: str) -> None:
    """Register in a child process so this process's Prefect settings stay untouched."""
    out = subprocess.run([sys.executable, "-m", "deployments.register", "--pool", pool],
                         env=prefect_env(state, api_url), cwd=REPO, capture_output=True, text=True, timeout=300)
    if out.returncode != 0:
        raise RuntimeError(f"registering the deployments failed:\n{out.stdout}\n{out.stderr}")


def read_stack(state: Path = DEFAULT_STATE) -> dict[str, Any]:
    path = state / "stack.json"
    return json.loads(path.read_text()) if path.exists() else {}


def _write_stack(state: Path, record: dict[str, Any]) -> None:
    state.mkdir(parents=True, exist_ok=True)
    tmp = state / "stack.json.tmp"
    tmp.write_text(json.dumps(record, indent=2))
    tmp.replace(state / "stack.json")


def descendants(pid: int) -> list[int]:
    """Every live process below ``pid`` (Linux /proc). A Prefect worker starts each flow run in
    a session of its own, so signalling the worker's process group does not reach them."""
    children: dict[int, list[int]] = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:  # the process ended while we looked
            continue
        children.setdefault(int(fields[1]), []).append(int(stat.parent.name))
    out, todo = [], list(children.get(pid, []))
    while todo:
        child = todo.pop()
        out.append(child)
        todo += children.get(child, [])
    return out


def kill_tree(pid: int, sig: int = signal.SIGKILL) -> list[int]:
    """Signal ``pid``'s process group and every process below it, the worker's flow runs
    included; returns the pids signalled."""
    tree = [pid, *descendants(pid)]
    _signal_all(tree, sig)
    return tree


def _signal_all(pids: list[int], sig: int) -> None:
    """Each pid's process group (or the process alone, if it leads none); gone ones are skipped."""
    for target in pids:
        try:
            os.killpg(target, sig)
        except (ProcessLookupError, PermissionError):
            try:
                os.kill(target, sig)
            except (ProcessLookupError, PermissionError):
                pass


def stop_pid(pid: int, timeout: float = 20.0) -> None:
    """SIGTERM ``pid`` and everything it started, then SIGKILL whatever is left after ``timeout``."""
    tree = [pid, *descendants(pid)]
    for sig, wait in ((signal.SIGTERM, timeout), (signal.SIGKILL, 5.0)):
        _signal_all(tree, sig)
        deadline = time.monotonic() + wait
        while time.monotonic() < deadline:
            for target in tree:
                try:
                    os.waitpid(target, os.WNOHANG)
                except ChildProcessError:
                    pass
            if not any(pid_alive(t) for t in tree):
                return
            time.sleep(0.2)


def down(state: Path = DEFAULT_STATE) -> list[int]:
    """Stop every recorded process, workers first; returns the pids stopped."""
    state = state.resolve()
    record = read_stack(state)
    pids = record.get("pids", {})
    order = sorted(pids, key=lambda name: name == "server")  # the server last
    for name in order:
        stop_pid(int(pids[name]))
    if record:
        record["pids"], record["stopped_at"] = {}, time.time()
        _write_stack(state, record)
    return [int(pids[n]) for n in order]


def status(state: Path = DEFAULT_STATE) -> dict[str, Any]:
    record = read_stack(state.resolve())
    return {**record, "alive": {name: pid_alive(int(pid)) for name, pid in record.get("pids", {}).items()}}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m deployments.stack", description=__doc__.split("\n\n")[0])
    p.add_argument("command", choices=["up", "down", "status", "setup", "restart"])
    p.add_argument("name", nargs="?", help="restart: server or worker-N")
    p.add_argument("--state-dir", type=Path, default=DEFAULT_STATE)
    p.add_argument("--port", type=int, default=4200, help="0: a free port")
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--pool", default=POOL)
    a = p.parse_args(argv)
    if a.command == "up":
        record = up(a.state_dir, a.port or None, a.workers, a.pool)
        print(f"dashboard: {record['ui_url']}\nexport PREFECT_API_URL={record['api_url']}")
    elif a.command == "down":
        print(f"stopped: {down(a.state_dir)}")
    elif a.command == "restart":
        if not a.name:
            p.error("restart needs what to restart: server or worker-N")
        print(f"{a.name}: pid {restart(a.state_dir, a.name)}")
    elif a.command == "setup":  # against $PREFECT_API_URL (the compose stack's deploy step)
        for name in setup(a.pool):
            print(name)
    else:
        print(json.dumps(status(a.state_dir), indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
