"""Authentication when the stack can be reached from other machines: refused without an auth
string or with default passwords (one line, nothing started); with one, the server answers 401
without it and 200 with it, over HTTP and on the events websocket; the stack's own worker runs a
quick cell to Completed; a worker started by hand without the string is one line."""

from __future__ import annotations

import base64
import json
import os
import subprocess
import sys
import time
import urllib.error
import urllib.request

import pytest

from deployments import publish, stack
from tests.helpers import REPO_ROOT, client_for, prefect_cli
from tests.test_stack_e2e import OVERRIDES

AUTH = "ops:a-long-test-secret"


@pytest.mark.parametrize(
    "host, env, database_url, named",
    [
        ("0.0.0.0", {}, None, publish.SERVER_AUTH),
        ("127.0.0.1", {"CABI_PUBLISH_ADDRESS": "10.1.2.3"}, None, publish.SERVER_AUTH),
        ("0.0.0.0", {publish.SERVER_AUTH: "ops:admin"}, None, publish.SERVER_AUTH),
        (
            "0.0.0.0",
            {publish.SERVER_AUTH: AUTH},
            "postgresql+asyncpg://prefect:prefect@db:5432/prefect",
            "--database-url",
        ),
        (
            "0.0.0.0",
            {publish.SERVER_AUTH: AUTH, "CABI_ROOT": "s3://cabi/a", "AWS_SECRET_ACCESS_KEY": "cabi-secret"},
            None,
            "AWS_SECRET_ACCESS_KEY",
        ),
    ],
)
def test_a_published_stack_without_protection_is_refused_before_anything_starts(
    tmp_path, monkeypatch, host, env, database_url, named
):
    for name in (publish.SERVER_AUTH, "CABI_PUBLISH_ADDRESS", "CABI_ROOT", "AWS_SECRET_ACCESS_KEY"):
        monkeypatch.delenv(name, raising=False)
    for name, value in env.items():
        monkeypatch.setenv(name, value)
    with pytest.raises(stack.StackError, match=named) as err:
        stack.up(tmp_path / "state", port=None, workers=0, host=host, database_url=database_url)
    assert "\n" not in str(err.value)
    assert not (tmp_path / "state" / "stack.json").exists()  # nothing started, nothing recorded


def test_the_command_line_says_it_in_one_line(tmp_path):
    env = {k: v for k, v in os.environ.items() if k not in (publish.SERVER_AUTH, "CABI_PUBLISH_ADDRESS")}
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "deployments.stack",
            "up",
            "--host",
            "0.0.0.0",
            "--state-dir",
            str(tmp_path),
            "--port",
            "0",
        ],
        cwd=REPO_ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 1 and out.stderr.startswith("error: the stack would be reachable on 0.0.0.0")
    assert len(out.stderr.strip().splitlines()) == 1 and publish.SERVER_AUTH in out.stderr


@pytest.fixture(scope="module")
def auth_stack(tmp_path_factory):
    """A stack with an auth string (on 127.0.0.1: tests reach nothing beyond it) and a worker."""
    state = tmp_path_factory.mktemp("auth-stack")
    os.environ[publish.SERVER_AUTH] = AUTH  # `up` reads it as a user's shell gives it
    try:
        record = stack.up(state, port=None, workers=1, worker_env={"CABI_DOWNLOAD": "0"})
    finally:
        del os.environ[publish.SERVER_AUTH]
    try:
        yield state, record
    finally:
        stopped = stack.down(state)
        assert not [pid for pid in stopped if stack.pid_alive(pid)]


def status_of(url: str, auth: str | None) -> int:
    request = urllib.request.Request(url, data=b"{}", headers={"Content-Type": "application/json"})
    if auth:
        request.add_header("Authorization", "Basic " + base64.b64encode(auth.encode()).decode())
    try:
        with urllib.request.urlopen(request, timeout=10) as response:
            return response.status
    except urllib.error.HTTPError as err:
        return err.code


def test_the_api_answers_401_without_the_string_and_200_with_it(auth_stack):
    state, record = auth_stack
    api = record["api_url"]
    assert record["auth"] and AUTH not in json.dumps(record)  # the string is in a 0600 file, not the record
    assert oct(stack.auth_file(state).stat().st_mode & 0o777) == "0o600"
    assert status_of(f"{api}/flows/filter", None) == 401
    assert status_of(f"{api}/flows/filter", "ops:wrong") == 401
    assert status_of(f"{api}/flows/filter", AUTH) == 200
    with urllib.request.urlopen(f"{api}/health", timeout=10) as health:  # probes stay open
        assert health.status == 200


def test_the_events_websocket_wants_the_string_too(auth_stack):
    from websockets.exceptions import ConnectionClosed, InvalidStatus
    from websockets.sync.client import connect

    _, record = auth_stack
    url = record["api_url"].replace("http://", "ws://") + "/events/in"

    def handshake(token: str | None, subprotocols: list[str] | None) -> str:
        try:
            with connect(url, subprotocols=subprotocols, open_timeout=10) as ws:  # type: ignore[arg-type]
                ws.send(json.dumps({"type": "auth", "token": token}))
                return json.loads(ws.recv(timeout=10))["type"]
        except ConnectionClosed as closed:
            return f"closed {closed.rcvd.code if closed.rcvd else '?'}"
        except InvalidStatus as refused:  # closed before the upgrade: an HTTP refusal
            return f"refused {refused.response.status_code}"

    assert handshake(AUTH, ["prefect"]) == "auth_success"
    assert handshake("ops:wrong", ["prefect"]) == "closed 1008"
    assert handshake(None, ["prefect"]) == "closed 1008"
    assert handshake(AUTH, None) == "refused 403"  # the old protocol, without the auth message


@pytest.mark.slow  # minutes: a grid or a cell end to end
def test_the_stacks_worker_sends_the_string_and_runs_a_cell_to_completed(auth_stack, tmp_path):
    state, record = auth_stack
    params = ["--param", 'datasets=["riskworld-random"]', "--param", f"root={tmp_path / 'root'}"]
    params += ["--param", f"overrides={json.dumps(OVERRIDES)}"]
    run = prefect_cli(
        state, record["api_url"], "deployment", "run", "cabi/smoke", *params, "--watch", "--watch-timeout", "360"
    )
    assert run.returncode == 0 and "Completed" in run.stdout, run.stdout[-3000:] + run.stderr[-3000:]


@pytest.mark.parametrize("auth, said", [(None, "no auth string"), ("ops:wrong", "a wrong auth string")])
def test_a_worker_without_the_string_is_one_line(auth_stack, tmp_path, auth, said):
    _, record = auth_stack
    env = {k: v for k, v in os.environ.items() if k != publish.CLIENT_AUTH}
    env.update(PREFECT_API_URL=record["api_url"], PREFECT_HOME=str(tmp_path / "home"))
    if auth:
        env[publish.CLIENT_AUTH] = auth
    out = subprocess.run(
        [sys.executable, "-m", "deployments.worker", "--pool", record["pool"]],
        cwd=REPO_ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 1 and len(out.stderr.strip().splitlines()) == 1
    assert said in out.stderr and publish.CLIENT_AUTH in out.stderr


def test_a_worker_with_the_string_becomes_a_worker_of_the_pool(auth_stack, tmp_path):
    _, record = auth_stack
    env = {**os.environ, "PREFECT_API_URL": record["api_url"], publish.CLIENT_AUTH: AUTH}
    env["PREFECT_HOME"] = str(tmp_path / "home")
    proc = subprocess.Popen(
        [sys.executable, "-m", "deployments.worker", "--pool", record["pool"], "--name", "by-hand", "--limit", "1"],
        cwd=REPO_ROOT,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    from prefect.settings import PREFECT_API_AUTH_STRING, temporary_settings

    try:
        with temporary_settings({PREFECT_API_AUTH_STRING: AUTH}), client_for(record["api_url"]) as client:
            for _ in range(120):
                if "by-hand" in {w.name for w in client.read_workers_for_work_pool(record["pool"])}:
                    break
                assert proc.poll() is None, "the worker exited"
                time.sleep(1)
            else:
                raise AssertionError("the worker never registered with the pool")
    finally:
        stack.stop_pid(proc.pid)
        proc.wait(timeout=30)
