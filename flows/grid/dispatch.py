"""Running a grid's units: as threads of the grid's own run (``inline``) or as runs of the cell
deployments that any worker on the pool takes (``dispatch``).

Dispatch creates one deployment run per unit (a cell, or stacked seeds), all up front (or
``parallelism`` at a time), then reads all their states in one request per ``poll_seconds``
instead of one poller per cell, which is what overloads a SQLite server. A run that Crashed or
was failed by the API is created again, up to ``cell_retries`` times; its cached stages make that
cheap. A re-triggered grid waits on the runs an earlier grid left queued or running instead of
duplicating them, except runs that cannot finish by themselves:

- a run left Pending for ``stuck_seconds`` (its worker died while submitting it; no heartbeat
  ever starts, so nothing marks it Crashed);
- a run left Running without a heartbeat for ``lost_seconds`` (the machine, or the server, stopped
  under it: the zombie automation only fires on heartbeats that stop while the server watches,
  so a run whose heartbeats stopped before the server restarted stays Running for good).

Both are marked Crashed with a message saying why, and their unit is created again.
"""

from __future__ import annotations

import contextvars
import json
import time
from concurrent.futures import ThreadPoolExecutor, as_completed
from datetime import UTC, datetime, timedelta
from typing import Any, cast

from prefect.client.orchestration import get_client
from prefect.client.schemas.filters import (
    FlowRunFilter,
    FlowRunFilterDeploymentId,
    FlowRunFilterId,
    FlowRunFilterState,
    FlowRunFilterStateType,
)
from prefect.client.schemas.objects import FlowRun, StateType
from prefect.deployments import run_deployment
from prefect.events.filters import EventFilter, EventNameFilter, EventOccurredFilter, EventResourceFilter
from prefect.exceptions import ObjectNotFound
from prefect.runtime import flow_run
from prefect.states import Crashed, State

from cabi_core.imagination import ImaginationConfig
from cabi_core.pipeline.config import CellConfig
from cabi_core.pipeline.layout import cell_id, cell_store
from cabi_core.storage import store
from flows.grid.parameters import GridParams
from flows.grid.progress import Outcome, unit_label
from flows.grid.sharing import imagine_with
from flows.single import cell_flow, cell_run_name, seeds_flow, seeds_run_name
from flows.transient import is_transient_error, is_transient_state, with_retries
from tasks.run_log import run_logger

PAGE = 200  # the API's page limit for flow runs
EVENTS_PAGE = 50  # and for events
HEARTBEAT_EVENT = "prefect.flow-run.heartbeat"


# ---- inline ---------------------------------------------------------------------------------------


def inline_all(
    units: list[list[CellConfig]], root: str, params: GridParams, parallelism: int, outcome: Outcome
) -> None:
    """The units as subflows of this run, ``parallelism`` at a time in threads."""
    cells = [c for unit in units for c in unit]
    with ThreadPoolExecutor(max_workers=parallelism) as pool:
        futures = {
            pool.submit(
                contextvars.copy_context().run, _inline, unit, root, params, outcome, imagine_with(unit, cells)
            ): unit
            for unit in units
        }
        for future in as_completed(futures):
            try:
                summaries = future.result()
            except Exception as err:  # one failed cell must not lose the others' results
                outcome.failed(futures[future], f"{type(err).__name__}: {err}")
            else:
                outcome.completed(summaries)


def _inline(
    unit: list[CellConfig], root: str, params: GridParams, outcome: Outcome, shared: list[ImaginationConfig]
) -> list[dict[str, Any]]:
    def run() -> list[dict[str, Any]]:
        outcome.began(unit)
        if len(unit) == 1:
            return [
                cell_flow(
                    cell=unit[0],
                    root=root,
                    dataset_dir=params.dataset_dir,
                    device=params.device,
                    record_episode=params.record_episode,
                    imagine_with=shared,
                )
            ]
        return seeds_flow(
            cells=unit,
            root=root,
            dataset_dir=params.dataset_dir,
            precision=params.seed_precision,
            device=params.device,
            record_episode=params.record_episode,
            imagine_with=shared,
        )

    def count() -> None:
        outcome.retried += 1

    return with_retries(run, what=unit_label(unit), attempts=params.cell_retries + 1, log=run_logger(), on_retry=count)


# ---- dispatch -------------------------------------------------------------------------------------


def dispatch_all(units: list[list[CellConfig]], root: str, params: GridParams, outcome: Outcome) -> None:
    """Every unit as a deployment run, until each has ended (see the module docstring)."""
    with get_client(sync_client=True) as client:
        Dispatcher(client, root, params, outcome).run(units)


class Dispatcher:
    """The runs this grid waits on (``pending``: run id → unit and attempt) and the runs an
    earlier grid left that it may adopt (``leftover``: by parameters)."""

    def __init__(self, client: Any, root: str, params: GridParams, outcome: Outcome) -> None:
        self.client, self.root, self.params, self.outcome = client, root, params, outcome
        self.log = run_logger()
        self.grid_id = flow_run.get_id() or "local"
        self.pending: dict[Any, tuple[list[CellConfig], int]] = {}
        self.leftover: dict[str, Any] = {}
        self.adopted = 0
        self.cells: list[CellConfig] = []

    def run(self, units: list[list[CellConfig]]) -> None:
        params = self.params
        self.cells = [c for unit in units for c in unit]
        self.leftover = with_retries(
            lambda: adoptable_runs(
                self.client, [params.cell_deployment, params.seeds_deployment], params.lost_seconds, self.log
            ),
            what="read the runs still queued",
            log=self.log,
        )
        queue = list(reversed(units))
        in_flight = params.parallelism or len(units)  # None: every unit's run exists from the start
        while queue or self.pending:
            while queue and len(self.pending) < in_flight:
                self.submit(queue.pop(), 0)
            time.sleep(params.poll_seconds)
            runs = with_retries(
                lambda: _read_runs(self.client, list(self.pending)), what="read the cells' runs", log=self.log
            )
            for run in runs:
                self.settle(run)
        if self.adopted:
            self.log.info("%d units were waited on in runs an earlier grid had left queued or running", self.adopted)

    def parameters(self, unit: list[CellConfig]) -> tuple[str, dict[str, Any]]:
        """The deployment that runs ``unit`` and its run's parameters."""
        parameters: dict[str, Any]
        if len(unit) == 1:
            name, parameters = self.params.cell_deployment, {"cell": unit[0].model_dump(mode="json")}
        else:
            name = self.params.seeds_deployment
            parameters = {"cells": [c.model_dump(mode="json") for c in unit], "precision": self.params.seed_precision}
        parameters.update(root=self.root, dataset_dir=self.params.dataset_dir)
        if self.params.device != "auto":  # auto is the flows' default: earlier grids' runs stay adoptable
            parameters["device"] = self.params.device
        if self.params.record_episode:  # likewise: runs without a recording keep their parameters
            parameters["record_episode"] = True
        shared = imagine_with(unit, self.cells)
        if shared:  # likewise: a grid without a sweep keeps its runs' parameters
            parameters["imagine_with"] = [im.model_dump(mode="json") for im in shared]
        return name, parameters

    def submit(self, unit: list[CellConfig], attempt: int) -> None:
        """Adopt an earlier grid's run of ``unit`` (first attempt only), else create one."""
        name, parameters = self.parameters(unit)
        waiting = self.leftover.pop(parameters_key(parameters), None) if attempt == 0 else None
        if waiting is not None:
            self.pending[waiting.id] = (unit, attempt)
            self.adopted += 1
            return
        key = "-".join([self.grid_id, *(cell_id(c) for c in unit), str(attempt)])
        run_name = cell_run_name(unit[0]) if len(unit) == 1 else seeds_run_name(unit)
        run = with_retries(
            lambda: cast(
                FlowRun,
                run_deployment(
                    name=name,
                    timeout=0,
                    as_subflow=True,
                    flow_run_name=run_name,
                    idempotency_key=key,  # a lost answer cannot create two runs
                    parameters=parameters,
                ),
            ),
            what=f"create the run of {unit_label(unit)}",
            log=self.log,
        )
        _name_tracking_task(self.client, run, run_name, self.log)
        self.pending[run.id] = (unit, attempt)

    def settle(self, run: Any) -> None:
        """Act on one polled run: give up a stuck one, record a final one, retry a transient end."""
        if run.id not in self.pending:
            return
        if stuck_pending(run, self.params.stuck_seconds):
            run.state = give_up(
                self.client,
                run,
                f"Pending for more than {self.params.stuck_seconds:.0f} s: its worker died while submitting it",
                self.log,
            )
        if run.state is not None and run.state.is_running():  # a worker has it: its clock starts
            self.outcome.began(self.pending[run.id][0])
        if run.state is None or not run.state.is_final():
            return
        unit, attempt = self.pending.pop(run.id)
        if run.state.is_completed():
            self.outcome.completed([cell_summary(cell, self.root) for cell in unit])
        elif is_transient_state(run.state) and attempt < self.params.cell_retries:
            self.outcome.retried += 1
            self.log.warning(
                "%s: run %s ended %s (%s); creating it again",
                unit_label(unit),
                run.name,
                run.state.name,
                (run.state.message or "")[:200],
            )
            self.submit(unit, attempt + 1)
        else:
            self.outcome.failed(unit, f"flow run {run.name} ended {run.state.name}: {run.state.message or ''}")


def _name_tracking_task(client: Any, run: Any, name: str, log: Any) -> None:
    """Prefect tracks a dispatched run in the grid by a task run named after the deployment
    ('cabi-cell/cell-3'); give it the cell's name, as the run itself has."""
    if getattr(run, "parent_task_run_id", None) is None:
        return
    try:
        client.set_task_run_name(run.parent_task_run_id, name)
    except Exception as err:  # a name is a convenience: the grid goes on without it
        log.warning("task run of %s not renamed: %s", name, err)


def _age_seconds(when: datetime | None) -> float:
    return float("inf") if when is None else (datetime.now(UTC) - when).total_seconds()


def stuck_pending(run: Any, stuck_seconds: float) -> bool:
    """Pending (a worker took the run) for ``stuck_seconds`` without starting: that worker died
    while submitting it, and no heartbeat will ever mark it Crashed."""
    state = run.state
    if state is None or not state.is_pending() or state.timestamp is None:
        return False
    return _age_seconds(state.timestamp) > stuck_seconds


def give_up(client: Any, run: Any, why: str, log: Any) -> Any:
    """Mark a run that cannot finish Crashed (so the dashboard says so, and a late start is
    refused) and return that state; the dispatcher then creates the unit's run again."""
    state: State[Any] = Crashed(message=why)
    log.warning("run %s: %s", run.name, why)
    try:
        client.set_flow_run_state(run.id, state=state, force=True)
    except Exception as err:  # the API busy: the run stays as it was there, the grid goes on anyway
        log.warning("run %s could not be marked Crashed: %s", run.name, err)
    return state


def parameters_key(parameters: dict[str, Any]) -> str:
    return json.dumps(parameters, sort_keys=True, default=str)


def unfinished_runs(client: Any, deployments: list[str]) -> list[Any]:
    """Runs of the cell deployments that are still scheduled, pending or running."""
    ids = []
    for name in deployments:
        try:
            ids.append(client.read_deployment_by_name(name).id)
        except ObjectNotFound:  # e.g. the seeds deployment on a server registered before it existed
            continue
    if not ids:
        return []
    flt = FlowRunFilter(
        deployment_id=FlowRunFilterDeploymentId(any_=ids),
        state=FlowRunFilterState(
            type=FlowRunFilterStateType(any_=[StateType.SCHEDULED, StateType.PENDING, StateType.RUNNING])
        ),
    )
    runs, offset = [], 0
    while True:
        page = client.read_flow_runs(flow_run_filter=flt, limit=PAGE, offset=offset)
        runs += page
        offset += len(page)
        if len(page) < PAGE:
            return runs


def lost_running(client: Any, runs: list[Any], lost_seconds: float, log: Any) -> list[Any]:
    """The Running runs among ``runs`` with no heartbeat in the last ``lost_seconds`` that have
    also been Running that long (a run that only just started has sent none yet). Where the
    heartbeats cannot be read, none is taken for lost: crashing a live run would be worse."""
    since = datetime.now(UTC) - timedelta(seconds=lost_seconds)
    candidates = [
        r
        for r in runs
        if r.state is not None and r.state.is_running() and _age_seconds(r.state.timestamp) > lost_seconds
    ]
    alive: set[str] = set()
    for start in range(0, len(candidates), EVENTS_PAGE):
        chunk = [f"prefect.flow-run.{r.id}" for r in candidates[start : start + EVENTS_PAGE]]
        flt = EventFilter(
            occurred=EventOccurredFilter(since=since),
            event=EventNameFilter(name=[HEARTBEAT_EVENT]),
            resource=EventResourceFilter(id=chunk, distinct=True),
        )  # one event per run at most
        try:
            page = client.read_events(filter=flt, limit=EVENTS_PAGE)
        except Exception as err:
            if is_transient_error(err):
                raise  # with_retries reads again
            log.warning("heartbeats unreadable (%s): runs left Running are waited on", err)
            return []
        alive.update(e.resource.id for e in page.events)
    return [r for r in candidates if f"prefect.flow-run.{r.id}" not in alive]


def adoptable_runs(client: Any, deployments: list[str], lost_seconds: float, log: Any) -> dict[str, Any]:
    """The runs an earlier grid left that this grid may wait on, by their parameters; the Running
    ones whose process is gone are marked Crashed instead, so their units are created again."""
    runs = unfinished_runs(client, deployments)
    lost = {r.id for r in lost_running(client, runs, lost_seconds, log)}
    for run in runs:
        if run.id in lost:
            give_up(
                client,
                run,
                f"Running without a heartbeat for more than {lost_seconds:.0f} s: its process "
                "is gone (the machine or the Prefect server stopped under it)",
                log,
            )
    return {parameters_key(r.parameters): r for r in runs if r.id not in lost}


def _read_runs(client: Any, ids: list[Any]) -> list[Any]:
    runs = []
    for start in range(0, len(ids), PAGE):
        chunk = ids[start : start + PAGE]
        runs += client.read_flow_runs(flow_run_filter=FlowRunFilter(id=FlowRunFilterId(any_=chunk)), limit=PAGE)
    return runs


def cell_summary(cell: CellConfig, root: str) -> dict[str, Any]:
    """A dispatched cell's summary, read back from the store (the truth), not from Prefect."""
    group = store.open_root(cell_store(root, cell.task, cell.seed), mode="r")[f"results/{cell_id(cell)}"]
    return dict(group.attrs["summary"])
