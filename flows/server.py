"""Which Prefect server a command-line flow talks to, said in one line before it starts.

With ``PREFECT_API_URL`` set (a stack is up: ``python -m deployments.stack up``) the flow runs
there and shows on its dashboard; that server must answer, or the command stops with one line
instead of Prefect's minute of retries. Without it the command starts a temporary server of its own
(10 to 80 s on a loaded machine), which is worth saying, and so is a local stack that is up but not
exported.

The temporary server is ours rather than Prefect's ephemeral one because Prefect's outlives a
command killed with SIGKILL (its ``atexit`` stop never runs), leaving a ~200 MB server per killed
command. Ours is one uvicorn process that the kernel signals when its parent dies (Linux's
parent-death signal), and it keeps Prefect's ephemeral settings and database.
"""

from __future__ import annotations

import ctypes
import os
import signal
import subprocess
import sys
import time
import urllib.error
import urllib.request
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

import prefect
from prefect.events.worker import EventsWorker
from prefect.logging.handlers import APILogWorker
from prefect.settings import PREFECT_API_URL, get_current_settings, temporary_settings

from cabi_core import processes
from flows import stack_record


class ServerUnreachable(RuntimeError):
    """PREFECT_API_URL names a server that does not answer."""


def configured_api_url() -> str | None:
    """``PREFECT_API_URL`` as Prefect resolves it (environment, then the active profile)."""
    url = get_current_settings().api.url
    return str(url).rstrip("/") if url else None


def answers(api_url: str, timeout: float = 5.0) -> bool:
    try:
        with urllib.request.urlopen(f"{api_url}/health", timeout=timeout) as resp:
            return resp.status == 200
    except (urllib.error.URLError, OSError, ValueError):
        return False


def _local_stack_url() -> str | None:
    """The API of this checkout's default stack (``.cabi-stack``) when its server still runs."""
    record = stack_record.read_stack(stack_record.DEFAULT_STATE)
    if not record or not stack_record.owned(stack_record.DEFAULT_STATE, record, "server"):
        return None
    return record.get("api_url")


def which_server() -> str:
    """One line on where this command's runs go; raises :class:`ServerUnreachable`."""
    url = configured_api_url()
    if url:
        if not answers(url):
            raise ServerUnreachable(
                f"PREFECT_API_URL={url} does not answer; start the stack "
                "(python -m deployments.stack up) or unset PREFECT_API_URL"
            )
        return f"Prefect server: {url} (PREFECT_API_URL)"
    line = "PREFECT_API_URL is not set: starting a temporary Prefect server for this command (10-80 s)"
    stack_url = _local_stack_url()
    if stack_url:
        line += f"; a stack is up, to use it: export PREFECT_API_URL={stack_url}"
    return line


# prctl(2) option: the signal a process receives when the thread that started it exits
_PR_SET_PDEATHSIG = 1
# uvicorn's exit code when it cannot start, a taken port included (another process won the race)
_PORT_TAKEN = 3
STARTUP_TIMEOUT = 240.0  # seconds; 10 to 80 s measured on a loaded 2-core machine


def _dies_with(parent: int) -> Callable[[], None] | None:
    """A ``preexec_fn`` that makes the child receive SIGTERM when ``parent`` dies (Linux only)."""
    if not sys.platform.startswith("linux"):
        return None

    prctl = ctypes.CDLL(None, use_errno=True).prctl  # resolved here: loading a library after fork is unsafe

    def arm() -> None:
        prctl(_PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0)
        if os.getppid() != parent:  # the parent died before the signal was armed
            os._exit(1)

    return arm


def _start_uvicorn(port: int) -> subprocess.Popen[bytes]:
    """Prefect's API app with the settings of Prefect's own ephemeral server (no UI)."""
    env = {
        **os.environ,
        **get_current_settings().to_environment_variables(exclude_unset=True),
        "PREFECT_UI_ENABLED": "0",
        "PREFECT__SERVER_EPHEMERAL": "1",
        "PREFECT__SERVER_FINAL": "1",
    }
    env.pop("PREFECT_API_URL", None)
    command = [sys.executable, "-m", "uvicorn", "--app-dir", str(Path(prefect.__file__).parent.parent)]
    command += ["--factory", "prefect.server.api.server:create_app", "--host", "127.0.0.1"]
    command += ["--port", str(port), "--log-level", "error", "--lifespan", "on"]
    # its own session: a Ctrl-C of the command reaches the command, whose exit then stops the server
    return subprocess.Popen(command, env=env, preexec_fn=_dies_with(os.getpid()), start_new_session=True)


def _ours_answers(proc: subprocess.Popen[bytes], port: int) -> bool:
    """Our server answers on ``port``: another command's server that drew the same port (while
    ours was still starting, before it binds) must not pass for it."""
    return answers(f"http://127.0.0.1:{port}/api", timeout=2.0) and proc.pid in processes.listening_pids(port)


def _stop(proc: subprocess.Popen[bytes]) -> None:
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def start_temporary_server(timeout: float = STARTUP_TIMEOUT) -> tuple[subprocess.Popen[bytes], str]:
    """A loopback Prefect API on a free port, answering ``/health``; raises
    :class:`ServerUnreachable` when it exits or does not answer within ``timeout`` seconds."""
    deadline = time.monotonic() + timeout
    while True:
        port = processes.free_port()
        proc = _start_uvicorn(port)
        url = f"http://127.0.0.1:{port}/api"
        while time.monotonic() < deadline:
            code = proc.poll()
            if code is not None:
                break
            if _ours_answers(proc, port):
                return proc, url
            time.sleep(0.2)
        else:
            _stop(proc)
            raise ServerUnreachable(f"the temporary Prefect server did not answer within {timeout:.0f} s")
        # uvicorn exits 3 for any start-up failure; only a port someone else now holds is a race to retry
        if code != _PORT_TAKEN or processes.port_holder(port) is None:
            raise ServerUnreachable(f"the temporary Prefect server exited with code {code} before it answered")


@contextmanager
def command_server() -> Iterator[str]:
    """The Prefect API this command's runs go to, for the duration of the ``with`` block, said
    in one line on stderr first (:func:`which_server`): ``PREFECT_API_URL``'s server when set (it
    must answer, or :class:`ServerUnreachable`), else a temporary server of our own that stops
    with the block, or with this process however it dies."""
    print(which_server(), file=sys.stderr)
    configured = configured_api_url()
    if configured:
        yield configured
        return
    proc, url = start_temporary_server()
    previous = os.environ.get("PREFECT_API_URL")
    os.environ["PREFECT_API_URL"] = url  # for any process this command starts
    try:
        with temporary_settings(updates={PREFECT_API_URL: url}):
            try:
                yield url
            finally:
                _drain()
    finally:
        if previous is None:
            os.environ.pop("PREFECT_API_URL", None)
        else:
            os.environ["PREFECT_API_URL"] = previous
        _stop(proc)


def _drain(timeout: float = 15.0) -> None:
    """Send the logs and events still queued before the server stops: Prefect sends them from
    background workers, which would otherwise find the server gone ("Error logging to API")."""
    for worker in (APILogWorker, EventsWorker):
        try:
            worker.drain_all(timeout=timeout)
        except Exception as err:  # the run's own results are in; a lost log line is not worth failing for
            print(f"warning: {worker.__name__} could not finish: {type(err).__name__}: {err}", file=sys.stderr)
