"""Shared test fixtures: one torch thread (CI has 2 cores), the shared data folder, a throw-away
Prefect server and its address, and a store with one committed group."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np
import pytest
import torch

from cabi_core.storage import store
from tests.helpers import REPO_ROOT

torch.set_num_threads(1)
os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")  # no telemetry from test servers
# what commands keep in the user's cache (the plan's measured rates) goes to a folder of this session
os.environ.setdefault("XDG_CACHE_HOME", tempfile.mkdtemp(prefix="cabi-test-cache-"))

SHARED = Path(os.environ.get("CABI_SHARED_DIR", REPO_ROOT.parent / "shared"))


@pytest.fixture(scope="session")
def shared_dir() -> Path:
    """The read-only shared data folder (real D4RL file, policies; ``CABI_SHARED_DIR``); skip where it is absent."""
    if not SHARED.is_dir():
        pytest.skip(f"shared data folder not found at {SHARED}")
    return SHARED


@pytest.fixture(scope="session")
def prefect_harness():
    """One throw-away Prefect server (SQLite in a temp dir) for every flow test of the session."""
    from prefect.testing.utilities import prefect_test_harness

    with prefect_test_harness(server_startup_timeout=120):
        yield


@pytest.fixture(scope="session")
def postgres_stack(tmp_path_factory):
    """The local stack on a real PostgreSQL cluster (this machine's binaries, in the state
    folder) with one worker, for the session; stopped and its cluster removed at the end."""
    from deployments import postgres, stack

    try:
        postgres.binaries()
    except postgres.DatabaseError as err:
        pytest.skip(str(err))
    state = tmp_path_factory.mktemp("pg-stack")
    try:
        record = stack.up(state, port=None, workers=1, worker_env={"CABI_DOWNLOAD": "0"}, database="postgres")
    except BaseException:
        postgres.remove(state)  # a cluster made before the failure does not outlive the session
        raise
    try:
        yield state, record
    finally:
        stopped = stack.down(state)
        postgres.remove(state)
        assert not [pid for pid in stopped if stack.pid_alive(pid)], "a process survived `down`"


@pytest.fixture(params=["sqlite", "postgres"])
def prefect_server(request):
    """Prefect's client pointed at a server on SQLite (the throw-away harness) or on PostgreSQL
    (:func:`postgres_stack`): tests of what the server stores run on both databases."""
    if request.param == "sqlite":
        yield request.getfixturevalue("prefect_harness")
        return
    from prefect.settings import PREFECT_API_URL, temporary_settings

    _, record = request.getfixturevalue("postgres_stack")
    with temporary_settings({PREFECT_API_URL: record["api_url"]}):
        yield record


@pytest.fixture(scope="module")
def api_url(prefect_harness) -> str:
    """The throw-away server's API address, for command-line runs in a subprocess."""
    from prefect.settings import PREFECT_API_URL

    return PREFECT_API_URL.value()


@pytest.fixture
def committed(tmp_path):
    """A store with one committed group ``stage/slot`` (key k1): arrays, a sub-group; (path, token)."""
    root = store.open_root(tmp_path / "s.zarr")
    group = store.begin_group(root, "stage/slot")
    store.write_arrays(
        group, {"weights": np.arange(200_000, dtype=np.float32).reshape(1000, 200), "bias": np.ones(7, np.float64)}
    )
    store.write_arrays(group.require_group("episodes"), {"returns": np.linspace(0, 1, 11)})
    token = store.commit_stage(group, "k1", {"summary": {}})
    return tmp_path / "s.zarr", token
