"""The local stack on a real PostgreSQL (``stack up --database postgres``): the cluster made in
the state folder with a 0600 password, the server's tables in it, the smoke grid twice (the second
run all Cached), and the server through a database crash (``pg_ctl stop -m immediate``) and
``stack restart postgres``. The orphaned-run marking and the dispatcher's lost-run rule run on
this database too (``prefect_server`` in tests/test_orphaned_runs.py and tests/test_transient.py)."""

from __future__ import annotations

import asyncio
import json
import stat
import time

import pytest

from deployments import postgres, stack
from tests.helpers import client_for, prefect_cli
from tests.test_stack_e2e import OVERRIDES, latest_cell_task_states


def query(state, record, sql: str) -> list:
    import asyncpg

    async def run() -> list:
        port = record["database"]["port"]
        c = await asyncpg.connect(
            host="127.0.0.1", port=port, user=postgres.USER, password=postgres.password(state), database="prefect"
        )
        try:
            return await c.fetch(sql)
        finally:
            await c.close()

    return asyncio.run(run())


def test_the_cluster_lives_in_the_state_folder_and_holds_the_servers_tables(postgres_stack):
    state, record = postgres_stack
    assert record["database"]["kind"] == "postgres" and "password" not in json.dumps(record).lower()
    secret = state / "postgres" / "password"
    assert stat.S_IMODE(secret.stat().st_mode) == 0o600
    assert (postgres.data_dir(state) / "PG_VERSION").exists()
    assert not (state / "prefect-home" / "prefect.db").exists()  # no SQLite beside it
    (count,) = query(state, record, "SELECT count(*) FROM deployment WHERE name = 'smoke'")
    assert count[0] == 1


@pytest.mark.slow  # minutes: a grid or a cell end to end
def test_the_smoke_grid_completes_twice_on_postgres_the_second_all_cached(postgres_stack, tmp_path):
    state, record = postgres_stack
    api_url = record["api_url"]
    root = tmp_path / "root"
    params = ["--param", 'datasets=["riskworld-random"]', "--param", f"root={root}"]
    params += ["--param", f"overrides={json.dumps(OVERRIDES)}"]
    for timeout in ("360", "240"):
        run = prefect_cli(
            state, api_url, "deployment", "run", "cabi/smoke", *params, "--watch", "--watch-timeout", timeout
        )
        assert run.returncode == 0 and "Completed" in run.stdout, run.stdout[-3000:] + run.stderr[-3000:]
    states = latest_cell_task_states(api_url, "riskworld-random-seed0-td3_bc-cabi")
    assert len(states) == 10 and set(states) == {"Cached"}, states
    runs = query(state, record, "SELECT count(*) FROM flow_run WHERE name LIKE 'riskworld-random-seed0-%'")
    assert runs[0][0] >= 2  # the runs are the database's rows


def test_the_server_comes_back_after_a_database_crash(postgres_stack):
    state, record = postgres_stack
    postgres.stop(state, "immediate")  # a crash: recovery from the WAL at the next start
    assert stack.restart(state, "postgres") > 0
    with client_for(record["api_url"]) as client:
        for _ in range(60):  # the server's pool reconnects on its next request
            try:
                assert client.read_deployment_by_name("cabi/smoke").name == "smoke"
                break
            except Exception:  # the server's pool still holds the crashed connections
                time.sleep(1)
        else:
            raise AssertionError("the server did not reconnect to the restarted database")
