"""The project's deployments, the process work pool and the zombie-run automation.

    python -m deployments.register [--pool cabi] [--source DIR]     # against $PREFECT_API_URL

Deployments of flow ``cabi`` (the grid): the named grids of :mod:`flows.grid.catalog`
(``full-grid``, ``study``, ``smoke``, ``k-sweep``, ``eta-grid``, ``ablation``, ``riskworld``); and
``cabi-cell/cell``, the one-cell flow that dispatch mode runs once per cell (``cabi-seeds/seeds``
once per group of seeds with ``seed_layout=stacked``). Each deployment's code is this checkout
(``--source``): a worker runs it from that folder, so every machine with a worker needs the
checkout at the same path (the compose stack mounts it at /app).
"""

from __future__ import annotations

import argparse
import contextlib
import sys
from datetime import timedelta
from pathlib import Path
from typing import Any, cast

from flows.grid.catalog import GRID_DEPLOYMENTS

__all__ = [
    "POOL",
    "REPO",
    "ZOMBIE_AUTOMATION",
    "deployment_specs",
    "ensure_pool",
    "ensure_zombie_automation",
    "register",
    "setup",
]

REPO = Path(__file__).resolve().parent.parent
POOL = "cabi"
ZOMBIE_AUTOMATION = "cabi-crash-zombie-flow-runs"


def deployment_specs() -> list[dict[str, Any]]:
    """(flow entrypoint, name, parameters, description) of every deployment, validated."""
    # why: the grid's model imports torch; `deployments.stack status` and `down` import this module without it
    from flows.grid.parameters import GridParams

    specs = []
    for name, (description, params) in GRID_DEPLOYMENTS.items():
        GridParams.model_validate(params)
        specs.append(
            {
                "entrypoint": "flows/grid/flow.py:grid_flow",
                "name": name,
                "description": description,
                "parameters": params,
                "tags": ["cabi", "grid"],
            }
        )
    specs.append(
        {
            "entrypoint": "flows/single.py:cell_flow",
            "name": "cell",
            "parameters": {},
            "description": "One cell; the unit that dispatch mode runs on any worker.",
            "tags": ["cabi", "cell"],
        }
    )
    specs.append(
        {
            "entrypoint": "flows/single.py:seeds_flow",
            "name": "seeds",
            "parameters": {},
            "description": "Cells that differ only in their seed, agents trained together (seed_layout=stacked).",
            "tags": ["cabi", "cell"],
        }
    )
    return specs


def ensure_pool(name: str = POOL, concurrency: int | None = None) -> None:
    """Create the process work pool if it is missing."""
    # why: prefect's client only when the pool is set up; `deployments.stack status` and `down` do without it
    from prefect.client.orchestration import get_client
    from prefect.client.schemas.actions import WorkPoolCreate
    from prefect.exceptions import ObjectAlreadyExists

    with get_client(sync_client=True) as client, contextlib.suppress(ObjectAlreadyExists):
        client.create_work_pool(WorkPoolCreate(name=name, type="process", concurrency_limit=concurrency))


def register(pool: str = POOL, source: Path = REPO) -> list[str]:
    """Create or update every deployment on ``pool``; returns 'flow/deployment' names."""
    # why: prefect only when deployments are registered; `deployments.stack status` and `down` do without it
    from prefect import Flow
    from prefect import flow as prefect_flow

    names = []
    for spec in deployment_specs():
        # async_dispatch types the call as either; from sync code it returns the flow
        loaded = cast(Flow[..., Any], prefect_flow.from_source(source=str(source), entrypoint=spec["entrypoint"]))
        loaded.deploy(
            name=spec["name"],
            work_pool_name=pool,
            parameters=spec["parameters"],
            description=spec["description"],
            tags=spec["tags"],
            build=False,
            push=False,
            print_next_steps=False,
        )
        names.append(f"{loaded.name}/{spec['name']}")
    return names


def ensure_zombie_automation(after_seconds: int = 120) -> None:
    """Mark a flow run Crashed when its heartbeats stop (a killed worker or machine).

    Needs heartbeats from the runs: workers run with PREFECT_FLOWS_HEARTBEAT_FREQUENCY=30.
    """
    # why: prefect only when the automation is set up; `deployments.stack status` and `down` do without it
    from prefect.automations import Automation, ChangeFlowRunState, EventTrigger, Posture
    from prefect.client.schemas.objects import StateType

    try:
        Automation.read(name=ZOMBIE_AUTOMATION)  # type: ignore[unused-coroutine]  # async_dispatch: from sync code read() runs
        return
    except ValueError:
        pass
    Automation(
        name=ZOMBIE_AUTOMATION,
        description="A running flow run without a heartbeat for two minutes has lost its process.",
        trigger=EventTrigger(
            match={"prefect.resource.id": "prefect.flow-run.*"},
            after={"prefect.flow-run.heartbeat"},
            expect={
                "prefect.flow-run.heartbeat",
                "prefect.flow-run.Completed",
                "prefect.flow-run.Failed",
                "prefect.flow-run.Cancelled",
                "prefect.flow-run.Crashed",
            },
            for_each={"prefect.resource.id"},
            posture=Posture.Proactive,
            threshold=1,
            within=timedelta(seconds=after_seconds),
        ),
        actions=[
            ChangeFlowRunState(
                state=StateType.CRASHED, message=f"no heartbeat for {after_seconds} s: the run's process is gone"
            )
        ],
    ).create()


def crash_orphaned_runs() -> list[str]:
    """Mark Crashed every deployment run left Pending or Running, and their unfinished subflows;
    returns their names.

    Only for a server whose workers are all new (``deployments.stack up``): the runs an earlier
    stack's workers had taken died with them, and nothing else would ever end them. The zombie
    automation fires only on heartbeats that stop while the server watches, and the grid's
    dispatcher checks only the cell runs it adopts, so a grid run left Running would stay so for
    good. Scheduled runs stay: the new workers take them. Runs started from a command line (no
    deployment) stay too: their process may outlive a server restart.
    """
    # why: prefect's client only when the stack starts; `deployments.stack status` and `down` do without it
    from prefect.client.orchestration import get_client
    from prefect.client.schemas.filters import (
        FlowRunFilter,
        FlowRunFilterDeploymentId,
        FlowRunFilterParentFlowRunId,
        FlowRunFilterState,
        FlowRunFilterStateType,
    )
    from prefect.client.schemas.objects import StateType
    from prefect.states import Crashed

    unfinished = FlowRunFilterState(type=FlowRunFilterStateType(any_=[StateType.PENDING, StateType.RUNNING]))
    why = "its worker stopped with the previous stack (found unfinished when the stack started again)"
    crashed: dict[Any, str] = {}
    seen: set[Any] = set()

    def crash_all(flt: FlowRunFilter) -> list[Any]:
        ended = []
        while page := [r for r in client.read_flow_runs(flow_run_filter=flt, limit=200) if r.id not in seen]:
            for run in page:
                seen.add(run.id)
                try:
                    client.set_flow_run_state(run.id, state=Crashed(message=why), force=True)
                except Exception as err:  # one refused run must not stop the stack from starting
                    print(f"could not mark {run.name} Crashed: {type(err).__name__}: {err}", file=sys.stderr)
                    continue
                crashed[run.id] = run.name
                ended.append(run.id)
        return ended

    with get_client(sync_client=True) as client:
        ended = crash_all(FlowRunFilter(deployment_id=FlowRunFilterDeploymentId(is_null_=False), state=unfinished))
        while ended:  # the subflows of those runs (an inline grid's cells), to any depth
            ended = crash_all(
                FlowRunFilter(parent_flow_run_id=FlowRunFilterParentFlowRunId(any_=ended), state=unfinished)
            )
    return list(crashed.values())


def setup(pool: str = POOL, source: Path = REPO, crash_orphans: bool = False) -> list[str]:
    """Pool, automation and deployments: everything a fresh server needs; with ``crash_orphans``
    (all workers are new) the runs an earlier stack's workers left unfinished end Crashed."""
    ensure_pool(pool)
    ensure_zombie_automation()
    if crash_orphans:
        for name in crash_orphaned_runs():
            print(f"crashed: {name} (left unfinished by the previous stack)", file=sys.stderr)
    return register(pool, source)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m deployments.register", description=__doc__.split("\n\n")[0])
    p.add_argument("--pool", default=POOL)
    p.add_argument("--source", type=Path, default=REPO, help="the checkout the workers run")
    p.add_argument(
        "--crash-orphans",
        action="store_true",
        help="every worker on this server is new: mark the deployment runs left Pending or Running Crashed",
    )
    a = p.parse_args(argv)
    for name in setup(a.pool, a.source.resolve(), a.crash_orphans):
        print(name)
    return 0


if __name__ == "__main__":
    sys.exit(main())
