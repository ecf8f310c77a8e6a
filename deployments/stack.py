"""Bring the local stack up and down: Prefect server (127.0.0.1; SQLite, or PostgreSQL), the
process work pool, the deployments, the zombie-run automation, and a worker.

    python -m deployments.stack up   [--port 4200] [--workers 1] [--state-dir .cabi-stack]
                                     [--database sqlite|postgres] [--database-url URL]
    python -m deployments.stack down [--state-dir .cabi-stack]
    python -m deployments.stack status
    python -m deployments.stack restart server|postgres|worker-N   # after a crash

``--database postgres`` runs the server on a PostgreSQL cluster of this machine's binaries, kept
in the state folder (:mod:`deployments.postgres`: created on first use, 127.0.0.1 and a port of
its own, a generated password in a 0600 file); ``--database-url`` points the server at a database
you run instead (the URL is kept in a 0600 file of the state folder, so a restarted server finds
it). SQLite, in the state folder, is the default.

``up`` on a machine with nothing running starts everything and prints the dashboard URL and the
``PREFECT_API_URL`` to export; a port that something else listens on is refused before anything
starts, naming who holds it. ``down`` stops every process it started, by the process ids recorded
in ``<state-dir>/stack.json``, and only those whose command line and start time still match the
record (a pid the system has since given to another process is never signalled). The server's
database and home live in the state folder, so the dashboard keeps its history across restarts.
Workers run flow runs with heartbeats every 30 s, which is what lets the automation mark a killed
run Crashed. The workers inherit this shell's environment, ``CABI_DATASET_DIR`` included: set it
before ``up``.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import re
import signal
import subprocess
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path
from typing import Any

from cabi_core.processes import describe, free_port, listening_pids, pid_alive, port_holder, process_identity
from deployments import postgres, publish
from deployments.register import POOL, REPO, setup
from flows.stack_record import DEFAULT_STATE, owned, read_stack

HEARTBEAT_SECONDS = 30


def prefect_env(state: Path, api_url: str | None = None, **extra: str) -> dict[str, str]:
    """The environment of every process of the stack: its own PREFECT_HOME, no analytics."""
    env = dict(os.environ)
    env.update(
        PREFECT_HOME=str(state / "prefect-home"),
        PREFECT_SERVER_ANALYTICS_ENABLED="false",
        PREFECT_CLI_PROMPT="false",
        PYTHONUNBUFFERED="1",
    )
    if api_url:
        env["PREFECT_API_URL"] = api_url
    auth = auth_file(state)
    if auth.exists():  # the server requires it: every client of the stack sends it
        env[publish.CLIENT_AUTH] = auth.read_text()
    env.update(extra)
    return env


def auth_file(state: Path) -> Path:
    """The API's auth string when the stack has one (0600): read by the server and every client
    the stack starts, so a restarted server is as protected as the first."""
    return state / "api-auth"


def _spawn(args: list[str], env: dict[str, str], log: Path) -> int:
    """A detached child (own session, so ``down`` can stop its whole process group)."""
    log.parent.mkdir(parents=True, exist_ok=True)
    with open(log, "ab") as out:
        proc = subprocess.Popen(
            args,
            env=env,
            stdout=out,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            start_new_session=True,
            cwd=REPO,
        )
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


def start_worker(
    state: Path, api_url: str, pool: str, index: int, extra_env: dict[str, str] | None = None, limit: int | None = None
) -> int:
    env = prefect_env(
        state,
        api_url,
        PREFECT_FLOWS_HEARTBEAT_FREQUENCY=str(HEARTBEAT_SECONDS),
        OMP_NUM_THREADS="1",
        **(extra_env or {}),
    )
    return _spawn(
        [
            sys.executable,
            "-m",
            "prefect",
            "worker",
            "start",
            "--pool",
            pool,
            "--type",
            "process",
            "--name",
            f"cabi-worker-{index}",
            "--limit",
            str(limit or worker_limit()),
        ],
        env,
        state / "logs" / f"worker-{index}.log",
    )


class StackError(RuntimeError):
    """A stack that cannot start as asked (port taken, already running): one line for the user."""


DATABASES = ("sqlite", "postgres")


def up(
    state: Path = DEFAULT_STATE,
    port: int | None = 4200,
    workers: int = 1,
    pool: str = POOL,
    worker_env: dict[str, str] | None = None,
    database: str = "sqlite",
    database_url: str | None = None,
    host: str = "127.0.0.1",
) -> dict[str, Any]:
    """Start the database (``postgres``), server, pool, deployments, automation and workers;
    returns the recorded stack. Published beyond loopback (``host``, ``CABI_PUBLISH_ADDRESS``),
    it first requires what :mod:`deployments.publish` lists."""
    state = state.resolve()
    address = publish.published_address(host)
    auth = os.environ.get(publish.SERVER_AUTH)
    if address is not None:
        try:
            auth = publish.check_exposure(address, database_url)
        except publish.ExposureError as err:
            raise StackError(str(err)) from None
    if database not in DATABASES:
        raise StackError(f"--database is one of {', '.join(DATABASES)}, not {database!r}")
    if database_url is not None and not database_url.startswith("postgresql+asyncpg://"):
        raise StackError("--database-url must be a postgresql+asyncpg://USER:PASSWORD@HOST:PORT/DATABASE URL")
    previous = read_stack(state)
    running = [name for name in previous.get("pids", {}) if owned(state, previous, name)]
    if running:
        raise StackError(
            f"a stack is already running from {state} ({', '.join(running)}; "
            "stop it with: python -m deployments.stack down)"
        )
    port = port or free_port()
    holder = port_holder(port, host)
    if holder is not None:
        raise StackError(f"port {port} is already in use by {holder}: stop it, or pick another port with --port")
    local = local_address(host)
    api_url = f"http://{local}:{port}/api"
    if auth:
        _write_secret(auth_file(state), auth)
    else:
        auth_file(state).unlink(missing_ok=True)
    record: dict[str, Any] = {
        "api_url": api_url,
        "ui_url": f"http://{local}:{port}",
        "pool": pool,
        "port": port,
        "host": host,
        "auth": bool(auth),
        "pids": {},
        "processes": {},
        "started_at": time.time(),
        "database": _database_record(state, previous, database, database_url),
    }
    _write_stack(state, record)
    try:
        if record["database"]["kind"] == "postgres":
            record_process(record, "postgres", _start_postgres(state, record))
            _write_stack(state, record)
        record_process(record, "server", start_server(state, port, database_url_of(state, record), host))
        _write_stack(state, record)
        wait_healthy(api_url, pid=record["pids"]["server"])
        _check_listener(port, record["pids"]["server"])
        record["crashed_on_start"] = _setup_in_subprocess(state, api_url, pool)
        for i in range(workers):
            record_process(record, f"worker-{i}", start_worker(state, api_url, pool, i, worker_env))
            _write_stack(state, record)
    except BaseException:
        down(state)
        raise
    return record


def _check_listener(port: int, server: int) -> None:
    """The server answering on ``port`` must be ours: a server that lost the race for the port
    exits, and another one's health answer must not pass for it."""
    ours = {server, *descendants(server)}
    listeners = listening_pids(port)
    if listeners and not listeners & ours:
        raise StackError(f"port {port} is held by {describe(min(listeners))}, not by this stack's server")


def record_process(record: dict[str, Any], name: str, pid: int) -> None:
    """Put ``pid`` in the record with what identifies it later: command line and start time."""
    record.setdefault("pids", {})[name] = pid
    identity = process_identity(pid)
    if identity is not None:
        record.setdefault("processes", {})[name] = identity


def _database_record(state: Path, previous: dict[str, Any], database: str, url: str | None) -> dict[str, Any]:
    """What ``stack.json`` says of the database: its kind and, for the stack's own cluster, its
    port (kept from the last ``up`` when still free). No password: an external URL is kept in a
    0600 file beside it."""
    if url is not None:
        _write_secret(state / "database-url", url)
        return {"kind": "external", "url": postgres.redacted(url)}
    if database == "sqlite":
        return {"kind": "sqlite"}
    kept = previous.get("database", {}).get("port") if previous.get("database", {}).get("kind") == "postgres" else None
    return {"kind": "postgres", "port": kept if kept and port_holder(int(kept)) is None else free_port()}


def _write_secret(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as out:
        out.write(text)
    path.chmod(0o600)  # an older file keeps its mode through O_TRUNC


def _start_postgres(state: Path, record: dict[str, Any]) -> int:
    try:
        return postgres.start(state, int(record["database"]["port"]))
    except postgres.DatabaseError as err:
        with contextlib.suppress(postgres.DatabaseError):  # started, then failed: not left running unrecorded
            postgres.stop(state, "fast")
        raise StackError(str(err)) from None


def database_url_of(state: Path, record: dict[str, Any]) -> str | None:
    """The server's database URL (None: SQLite in the state folder)."""
    kind = record.get("database", {}).get("kind", "sqlite")
    if kind == "external":
        return (state / "database-url").read_text().strip()
    if kind == "postgres":
        return postgres.connection_url("127.0.0.1", int(record["database"]["port"]), postgres.password(state))
    return None


def local_address(host: str) -> str:
    """How this machine's clients reach a server listening on ``host`` (all interfaces: loopback)."""
    return "127.0.0.1" if host in ("0.0.0.0", "::") else host


def start_server(state: Path, port: int, database_url: str | None = None, host: str = "127.0.0.1") -> int:
    """The Prefect server on ``host`` (127.0.0.1 by default); its database is ``database_url``
    (PostgreSQL, set as compose sets it) or SQLite in the state folder, so a restarted server has
    the same history; with the stack's auth string when it has one."""
    ui_api = os.environ.get("CABI_UI_API_URL") or f"http://{local_address(host)}:{port}/api"
    env = prefect_env(state, None, PREFECT_UI_API_URL=ui_api)
    if database_url is not None:
        env[postgres.DATABASE_URL_SETTING] = database_url
    if auth_file(state).exists():
        env[publish.SERVER_AUTH] = auth_file(state).read_text()
    return _spawn(
        [sys.executable, "-m", "prefect", "server", "start", "--host", host, "--port", str(port)],
        env,
        state / "logs" / "server.log",
    )


def restart(state: Path, name: str, worker_env: dict[str, str] | None = None) -> int:
    """Start the recorded ``server`` or ``worker-<i>`` again (after a crash); returns its pid."""
    state = state.resolve()
    record = read_stack(state)
    if not record:
        raise StackError(f"no stack was started from {state}: start one with python -m deployments.stack up")
    if name not in ("server", "postgres") and not re.fullmatch(r"worker-\d+", name):
        raise StackError(f"cannot restart {name!r}: name server, postgres or worker-N")
    if name == "postgres" and record.get("database", {}).get("kind") != "postgres":
        raise StackError("this stack runs no PostgreSQL of its own (up --database postgres starts one)")
    if name in record.get("pids", {}) and owned(state, record, name):
        raise StackError(f"{name} is still running (pid {record['pids'][name]})")
    if name == "postgres":
        pid = _start_postgres(state, record)
    elif name == "server":
        host = record.get("host", "127.0.0.1")
        holder = port_holder(int(record["port"]), host)
        if holder is not None:
            raise StackError(f"port {record['port']} is already in use by {holder}")
        pid = start_server(state, int(record["port"]), database_url_of(state, record), host)
        wait_healthy(record["api_url"], pid=pid)
        _check_listener(int(record["port"]), pid)
    else:
        pid = start_worker(state, record["api_url"], record["pool"], int(name.split("-")[1]), worker_env)
    record_process(record, name, pid)
    _write_stack(state, record)
    return pid


def _setup_in_subprocess(state: Path, api_url: str, pool: str) -> list[str]:
    """Register in a child process so this process's Prefect settings stay untouched; every
    worker is about to start, so the runs the previous stack's workers left unfinished are dead."""
    out = subprocess.run(
        [sys.executable, "-m", "deployments.register", "--pool", pool, "--crash-orphans"],
        env=prefect_env(state, api_url),
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=300,
    )
    if out.returncode != 0:
        raise RuntimeError(f"registering the deployments failed:\n{out.stdout}\n{out.stderr}")
    return [line.removeprefix("crashed: ") for line in out.stderr.splitlines() if line.startswith("crashed: ")]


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
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.kill(target, sig)


def stop_pid(pid: int, timeout: float = 20.0) -> None:
    """SIGTERM ``pid`` and everything it started, then SIGKILL whatever is left after ``timeout``."""
    tree = [pid, *descendants(pid)]
    for sig, wait in ((signal.SIGTERM, timeout), (signal.SIGKILL, 5.0)):
        _signal_all(tree, sig)
        deadline = time.monotonic() + wait
        while time.monotonic() < deadline:
            for target in tree:
                with contextlib.suppress(ChildProcessError):
                    os.waitpid(target, os.WNOHANG)
            if not any(pid_alive(t) for t in tree):
                return
            time.sleep(0.2)


def down(state: Path = DEFAULT_STATE) -> list[int]:
    """Stop every recorded process that is still the one recorded, workers first; returns the
    pids stopped. A recorded pid now held by another process is left alone."""
    state = state.resolve()
    record = read_stack(state)
    pids = record.get("pids", {})
    last = {"server": 1, "postgres": 2}  # workers, then the server, then its database
    order = [n for n in sorted(pids, key=lambda name: last.get(name, 0)) if owned(state, record, n)]
    for name in order:
        if name == "postgres":
            stop_postgres(state, int(pids[name]))
        else:
            stop_pid(int(pids[name]))
    if record:
        record["pids"], record["processes"], record["stopped_at"] = {}, {}, time.time()
        _write_stack(state, record)
    return [int(pids[n]) for n in order]


def stop_postgres(state: Path, pid: int) -> None:
    """A clean shutdown (``pg_ctl stop -m fast``); the process tree is signalled if that fails."""
    try:
        postgres.stop(state, "fast")
    except (postgres.DatabaseError, subprocess.TimeoutExpired):
        stop_pid(pid)


def status(state: Path = DEFAULT_STATE) -> dict[str, Any]:
    """The record, ``alive``: whether each recorded process still runs as recorded, and
    ``not_ours``: recorded pids that the system has given to another process since."""
    state = state.resolve()
    record = read_stack(state)
    alive = {name: owned(state, record, name) for name in record.get("pids", {})}
    reused = [name for name, ok in alive.items() if not ok and pid_alive(int(record["pids"][name]))]
    return {**record, "alive": alive, "not_ours": reused}


# ---- which process is which (Linux /proc) -------------------------------------------------------


def _port(text: str) -> int:
    if not text.isdigit() or not 0 <= int(text) <= 65535:
        raise argparse.ArgumentTypeError(f"a TCP port is 0 to 65535 (0: a free one), got {text!r}")
    return int(text)


def _workers(text: str) -> int:
    if not text.isdigit():
        raise argparse.ArgumentTypeError(f"must be a whole number of workers, got {text!r}")
    return int(text)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m deployments.stack", description=__doc__.split("\n\n")[0])
    p.add_argument("command", choices=["up", "down", "status", "setup", "restart"])
    p.add_argument("name", nargs="?", help="restart: server or worker-N")
    p.add_argument("--state-dir", type=Path, default=DEFAULT_STATE)
    p.add_argument("--port", type=_port, default=4200, help="0: a free port")
    p.add_argument("--workers", type=_workers, default=1)
    p.add_argument("--pool", default=POOL)
    p.add_argument(
        "--database",
        choices=DATABASES,
        default="sqlite",
        help="up: the server's database; postgres: a cluster of this machine's PostgreSQL in the state folder",
    )
    p.add_argument("--database-url", help="up: an existing postgresql+asyncpg:// database for the server instead")
    p.add_argument(
        "--host",
        default="127.0.0.1",
        help="up: the address the server listens on (default 127.0.0.1; any other needs PREFECT_SERVER_API_AUTH_STRING)",
    )
    a = p.parse_args(argv)
    try:
        return _command(p, a)
    except StackError as err:
        print(f"error: {err}", file=sys.stderr)
        return 1


def dataset_dir_note() -> str:
    """What the workers will use for data: they inherit this environment when ``up`` starts them."""
    where = os.environ.get("CABI_DATASET_DIR")
    if where:
        return f"datasets: CABI_DATASET_DIR={where} (the workers inherit it)"
    return (
        "note: CABI_DATASET_DIR is not set, so the workers find D4RL files only through $D4RL_DATASET_DIR, "
        "~/.d4rl/datasets, Minari or a download (cabi/smoke's door-human needs it); set it before `up`"
    )


def _command(p: argparse.ArgumentParser, a: argparse.Namespace) -> int:
    if a.command == "up":
        record = up(
            a.state_dir,
            a.port or None,
            a.workers,
            a.pool,
            database=a.database,
            database_url=a.database_url,
            host=a.host,
        )
        for line in record.get("crashed_on_start", []):
            print(f"marked Crashed: {line}")
        database = record["database"]
        where = {"sqlite": "SQLite in the state folder", "external": database.get("url")}.get(
            database["kind"],
            f"PostgreSQL on 127.0.0.1:{database.get('port')} (files in {postgres.folder(a.state_dir)})",
        )
        print(f"dashboard: {record['ui_url']}\nexport PREFECT_API_URL={record['api_url']}\ndatabase: {where}")
        if record.get("auth"):
            print(f"the API requires its auth string: export {publish.CLIENT_AUTH} (the server's string) in each shell")
        print(dataset_dir_note())
    elif a.command == "down":
        reused = status(a.state_dir)["not_ours"]
        print(f"stopped: {down(a.state_dir)}")
        if reused:
            print(f"left alone (their pids now belong to other processes): {', '.join(reused)}")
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
