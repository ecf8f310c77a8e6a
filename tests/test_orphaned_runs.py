"""A stack started again ends the deployment runs its previous workers left unfinished, the grid
run included (the dispatcher's heartbeat check covers only the cell runs it adopts), and leaves
queued runs and command-line runs alone; on SQLite and on PostgreSQL."""

from __future__ import annotations

from prefect import flow, task
from prefect.client.orchestration import get_client
from prefect.states import Pending, Running

from deployments.register import crash_orphaned_runs


@flow
def orphan_probe() -> None:
    """Never run: its runs are created and moved between states by hand."""


@task
def cell_call() -> None:
    """The task run an inline grid's cell subflow hangs from."""


def test_unfinished_deployment_runs_end_crashed_and_the_others_stay(prefect_server):
    with get_client(sync_client=True) as client:
        flow_id = client.create_flow(orphan_probe)
        deployment = client.create_deployment(flow_id=flow_id, name="orphans")
        runs = {
            name: client.create_flow_run_from_deployment(deployment, name=name) for name in ("grid", "cell", "queued")
        }
        client.set_flow_run_state(runs["grid"].id, Running(), force=True)
        client.set_flow_run_state(runs["cell"].id, Pending(), force=True)
        by_hand = client.create_flow_run(orphan_probe, name="from-a-command-line")
        client.set_flow_run_state(by_hand.id, Running(), force=True)
        call = client.create_task_run(cell_call, flow_run_id=runs["grid"].id, dynamic_key="0")
        subflow = client.create_flow_run(orphan_probe, name="inline-cell", parent_task_run_id=call.id)
        client.set_flow_run_state(subflow.id, Running(), force=True)

        crashed = crash_orphaned_runs()

        assert {"cell", "grid", "inline-cell"} <= set(crashed) and "queued" not in crashed  # a shared server
        states = {name: client.read_flow_run(run.id).state for name, run in runs.items()}
        assert states["grid"].is_crashed() and states["cell"].is_crashed()
        assert "previous stack" in states["grid"].message
        assert states["queued"].is_scheduled()
        assert client.read_flow_run(subflow.id).state.is_crashed()
        assert client.read_flow_run(by_hand.id).state.is_running()
        assert crash_orphaned_runs() == []
