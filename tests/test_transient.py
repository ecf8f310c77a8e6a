"""Orchestration faults are retried one level above Prefect's own request retries: a stage call,
a cell's run, the dispatcher's reads; real errors are not retried. These are the faults the
soak found (SQLite's "database is locked" answered as 503 under load)."""

from __future__ import annotations

import uuid
from datetime import UTC
from types import SimpleNamespace

import httpx
import pytest
from prefect.exceptions import PrefectHTTPStatusError
from prefect.states import Completed, Crashed, Failed

from flows import transient
from flows.transient import is_transient_error, is_transient_state, with_retries


def api_error(status: int, path: str = "/api/task_runs/") -> PrefectHTTPStatusError:
    request = httpx.Request("POST", f"http://127.0.0.1:4200{path}")
    response = httpx.Response(status, request=request, json={"exception_message": "Service Unavailable"})
    try:
        response.raise_for_status()
    except httpx.HTTPStatusError as err:
        return PrefectHTTPStatusError.from_httpx_error(err)
    raise AssertionError("no error raised")


@pytest.fixture
def waits(monkeypatch):
    slept: list[float] = []
    monkeypatch.setattr(transient, "_sleep", slept.append)
    return slept


def test_which_errors_and_states_are_transient():
    assert is_transient_error(api_error(503)) and is_transient_error(api_error(429))
    assert is_transient_error(httpx.ConnectError("refused"))
    assert not is_transient_error(api_error(404)) and not is_transient_error(api_error(422))
    assert not is_transient_error(FileNotFoundError("hopper-medium.hdf5"))
    assert is_transient_state(Crashed(message="worker killed"))
    assert is_transient_state(Failed(message=f"Flow run encountered an exception: {api_error(503)}"))
    assert not is_transient_state(Failed(message="DatasetNotFoundError: pen-human: no file"))
    assert not is_transient_state(Completed()) and not is_transient_state(None)


def test_a_transient_error_is_retried_with_growing_waits(waits):
    calls = []

    def flaky():
        calls.append(1)
        if len(calls) < 3:
            raise api_error(503)
        return "done"

    assert with_retries(flaky, what="stage", first_wait=2.0) == "done"
    assert len(calls) == 3 and waits == [2.0, 4.0]


def test_a_real_error_is_not_retried_and_retries_end(waits):
    def broken():
        raise ValueError("k must be in [0, 100]")

    with pytest.raises(ValueError):
        with_retries(broken, what="stage")
    assert waits == []

    def always_busy():
        raise api_error(503)

    with pytest.raises(PrefectHTTPStatusError):
        with_retries(always_busy, what="stage", attempts=3)
    assert waits == [5.0, 10.0]


def test_a_cell_whose_stage_call_hits_a_busy_api_still_completes(tmp_path, monkeypatch, waits, prefect_harness):
    """One 503 on creating the evaluate stage's task run: the stage is called again and the cell
    completes, with each of its stages run once."""
    from flows import single
    from tests.helpers import STAGES, run_cell, task_states, tiny_cell

    real = single.evaluate_task
    calls = []

    def busy_once(*args, **kwargs):
        calls.append(1)
        if len(calls) == 1:
            raise api_error(503)
        return real(*args, **kwargs)

    monkeypatch.setattr(single, "evaluate_task", busy_once)
    _summary, run = run_cell(tiny_cell(seed=3), tmp_path)
    assert len(calls) == 2 and waits == [5.0]
    states = task_states(run, STAGES)
    assert sum(states.values()) == STAGES and states[("evaluate", "Completed")] == 1, states


@pytest.fixture
def no_server(monkeypatch):
    """The dispatcher's client, for tests whose API reads are all scripted."""
    import contextlib

    from flows.grid import dispatch

    monkeypatch.setattr(dispatch, "get_client", lambda **_: contextlib.nullcontext(SimpleNamespace()))


class FakeDispatch:
    """run_deployment and the API's run reads, scripted: each cell's runs end in the given states."""

    def __init__(self, script: dict[str, list]):
        self.script = script
        self.created: list[tuple[str, str]] = []  # (cell label, idempotency key)
        self.names: list[str] = []  # the flow-run name each run was created with
        self.runs: dict[uuid.UUID, SimpleNamespace] = {}

    def run_deployment(self, *, parameters, idempotency_key, flow_run_name=None, **_):
        label = parameters["cell"]["task"]
        state = self.script[label].pop(0)
        run = SimpleNamespace(id=uuid.uuid4(), name=f"{label}-{len(self.created)}", state=state)
        self.created.append((label, idempotency_key))
        self.names.append(flow_run_name)
        self.runs[run.id] = run
        return run

    def read_runs(self, client, ids):
        return [self.runs[i] for i in ids]


def summary(cell) -> dict:
    """What a finished cell's results group holds, as far as the grid reads it."""
    from cabi_core.pipeline.layout import cell_id

    return {"task": cell.task, "label": cell.label, "cell_id": cell_id(cell), "score": 1.0, "last_mean_score": 1.0}


def test_dispatch_creates_a_crashed_or_api_failed_cell_again_but_not_a_real_failure(monkeypatch, no_server):
    from flows.grid import GridParams, Outcome, dispatch

    params = GridParams(
        datasets=["hopper-medium", "door-human", "pen-human"],
        seeds=[0],
        preset="quick",
        mode="dispatch",
        poll_seconds=0.01,
        cell_retries=2,
    )
    cells = params.cells()
    labels = {c.task: c.label for c in cells}
    fake = FakeDispatch(
        {
            "hopper-medium": [Crashed(message="worker killed"), Completed()],
            "door-human": [
                Failed(message=str(api_error(503))),
                Failed(message=str(api_error(503))),
                Failed(message=str(api_error(503))),
            ],
            "pen-human": [Failed(message="DatasetNotFoundError: pen-human")],
        }
    )
    monkeypatch.setattr(dispatch, "run_deployment", fake.run_deployment)
    monkeypatch.setattr(dispatch, "_read_runs", fake.read_runs)
    monkeypatch.setattr(dispatch, "adoptable_runs", lambda client, names, lost, log: {})
    monkeypatch.setattr(dispatch, "cell_summary", lambda cell, root: summary(cell))
    outcome = Outcome()
    dispatch.dispatch_all([[c] for c in cells], "/unused", params, outcome)

    assert [s["task"] for s in outcome.summaries] == ["hopper-medium"]
    assert sorted(f["cell"] for f in outcome.failures) == sorted([labels["door-human"], labels["pen-human"]])
    assert outcome.retried == 1 + 2  # hopper once; door-human until its retries ran out; pen-human never
    keys = [k for label, k in fake.created if label == "door-human"]
    assert len(keys) == 3 and len(set(keys)) == 3  # a new idempotency key per attempt
    # each run is created under its cell's name, not a random one
    assert set(fake.names) == {
        "hopper-medium-seed0-td3_bc-cabi",
        "door-human-seed0-bcq-cabi",
        "pen-human-seed0-bcq-cabi",
    }


def test_a_retriggered_grid_waits_on_the_runs_an_earlier_grid_left_queued(monkeypatch, no_server):
    """The earlier grid crashed after creating its cells' runs; they are still queued. The new
    grid adopts the run of the cell whose parameters match instead of creating a second one."""
    from flows.grid import GridParams, Outcome, dispatch

    params = GridParams(
        datasets=["hopper-medium", "door-human"], seeds=[0], preset="quick", mode="dispatch", poll_seconds=0.01
    )
    cells = params.cells()
    fake = FakeDispatch({"door-human": [Completed()]})
    queued = SimpleNamespace(id=uuid.uuid4(), name="left-by-an-earlier-grid", state=Completed())
    fake.runs[queued.id] = queued
    hopper = next(c for c in cells if c.task == "hopper-medium")
    left = {
        dispatch.parameters_key({"cell": hopper.model_dump(mode="json"), "root": "/r", "dataset_dir": None}): queued
    }
    monkeypatch.setattr(dispatch, "run_deployment", fake.run_deployment)
    monkeypatch.setattr(dispatch, "_read_runs", fake.read_runs)
    monkeypatch.setattr(dispatch, "adoptable_runs", lambda client, names, lost, log: dict(left))
    monkeypatch.setattr(dispatch, "cell_summary", lambda cell, root: summary(cell))
    outcome = Outcome()
    dispatch.dispatch_all([[c] for c in cells], "/r", params, outcome)
    assert [label for label, _ in fake.created] == ["door-human"]  # hopper's queued run was adopted
    assert sorted(s["task"] for s in outcome.summaries) == ["door-human", "hopper-medium"]


def test_a_run_stuck_pending_after_its_worker_died_is_given_up_and_created_again(monkeypatch):
    """A worker killed while submitting a run leaves it Pending for good (no heartbeat ever
    starts, so nothing marks it Crashed); the dispatcher marks it Crashed and creates it again."""
    import contextlib
    from datetime import datetime, timedelta

    from prefect.states import Pending

    from flows.grid import GridParams, Outcome, dispatch

    stuck = Pending(message="Submitting")
    stuck.timestamp = datetime.now(UTC) - timedelta(hours=1)
    fresh = Pending()
    marked = []
    client = SimpleNamespace(set_flow_run_state=lambda run_id, state, force: marked.append((run_id, state.name)))
    monkeypatch.setattr(dispatch, "get_client", lambda **_: contextlib.nullcontext(client))
    params = GridParams(datasets=["hopper-medium"], seeds=[0], preset="quick", mode="dispatch", poll_seconds=0.01)
    fake = FakeDispatch({"hopper-medium": [stuck, Completed()]})
    monkeypatch.setattr(dispatch, "run_deployment", fake.run_deployment)
    monkeypatch.setattr(dispatch, "_read_runs", fake.read_runs)
    monkeypatch.setattr(dispatch, "adoptable_runs", lambda client, names, lost, log: {})
    monkeypatch.setattr(dispatch, "cell_summary", lambda cell, root: summary(cell))
    outcome = Outcome()
    dispatch.dispatch_all([[c] for c in params.cells()], "/r", params, outcome)
    assert len(fake.created) == 2 and outcome.retried == 1
    assert [name for _, name in marked] == ["Crashed"]
    assert [s["task"] for s in outcome.summaries] == ["hopper-medium"]
    assert not dispatch.stuck_pending(SimpleNamespace(state=fresh), 600)  # a run just taken is not stuck


def send_event(name: str, resource: str) -> None:
    """One event to the server the client settings name now (the process's own events worker
    keeps the server it first connected to, so a test that changes servers sends its own)."""
    import asyncio

    from prefect.events import Event
    from prefect.events.clients import PrefectEventsClient

    async def send() -> None:
        async with PrefectEventsClient() as events:
            await events.emit(Event(event=name, resource={"prefect.resource.id": resource}))

    asyncio.run(send())


def test_a_run_left_running_by_a_stopped_machine_is_crashed_and_created_again(monkeypatch, prefect_server):
    """The machine (and its Prefect server) stopped under a running cell; restarted, the server
    still shows it Running, and the zombie automation never fires on heartbeats that stopped
    before it came up. A re-triggered grid marks that run Crashed and creates its cell again
    instead of waiting on it for good; a run that only just started, or that still sends
    heartbeats, is adopted."""
    import time

    from prefect.client.orchestration import get_client
    from prefect.events.filters import EventFilter, EventNameFilter, EventResourceFilter
    from prefect.states import Running

    from flows.grid import GridParams, Outcome, dispatch

    lost_seconds = 8.0
    params = GridParams(
        datasets=["hopper-medium", "door-human", "pen-human"],
        seeds=[0],
        preset="quick",
        mode="dispatch",
        poll_seconds=0.01,
        lost_seconds=lost_seconds,
        cell_deployment="cabi-cell/cell-zombie-test",
    )
    cells = {c.task: c for c in params.cells()}
    with get_client(sync_client=True) as client:
        deployment_id = client.create_deployment(
            flow_id=client.create_flow_from_name("cabi-cell"), name="cell-zombie-test"
        )

        def running(task: str):
            parameters = {"cell": cells[task].model_dump(mode="json"), "root": "/r", "dataset_dir": None}
            run = client.create_flow_run_from_deployment(deployment_id, parameters=parameters)
            client.set_flow_run_state(run.id, Running(), force=True)
            return run

        lost, beating = running("hopper-medium"), running("pen-human")  # the server stamps the state now
        started = time.monotonic()
        time.sleep(lost_seconds / 2)
        beat = f"prefect.flow-run.{beating.id}"
        send_event(dispatch.HEARTBEAT_EVENT, beat)
        for _ in range(100):  # the server stores events a moment after they arrive
            heard = EventFilter(
                event=EventNameFilter(name=[dispatch.HEARTBEAT_EVENT]), resource=EventResourceFilter(id=[beat])
            )  # `until` defaults to now
            if client.read_events(filter=heard, limit=1).events:
                break
            time.sleep(0.1)
        else:
            raise AssertionError("the server never stored the heartbeat")
        time.sleep(max(0.0, started + lost_seconds + 0.5 - time.monotonic()))  # both Running for longer
        fresh = running("door-human")  # started a moment ago: no heartbeat due yet

        fake = FakeDispatch({"hopper-medium": [Completed()]})
        for run in (fresh, beating):
            fake.runs[run.id] = SimpleNamespace(id=run.id, name=run.name, state=Completed())
        monkeypatch.setattr(dispatch, "run_deployment", fake.run_deployment)
        monkeypatch.setattr(dispatch, "_read_runs", fake.read_runs)
        monkeypatch.setattr(dispatch, "cell_summary", lambda cell, root: summary(cell))
        outcome = Outcome()
        dispatch.Dispatcher(client, "/r", params, outcome).run([[c] for c in cells.values()])

        assert [label for label, _ in fake.created] == ["hopper-medium"]  # created again, not waited on
        assert sorted(s["task"] for s in outcome.summaries) == ["door-human", "hopper-medium", "pen-human"]
        state = client.read_flow_run(lost.id).state
        assert state.is_crashed() and "without a heartbeat" in state.message
        assert client.read_flow_run(fresh.id).state.is_running()  # adopted and left alone
        assert client.read_flow_run(beating.id).state.is_running()


def test_a_dispatched_units_clock_starts_when_a_poll_first_finds_it_running(monkeypatch, no_server):
    """All runs are created at once, but a unit still queued for a worker is owed its whole price:
    its clock starts at the poll that first sees it Running, and a later poll does not restart it."""
    from prefect.states import Running, Scheduled

    from cabi_core.pipeline.layout import cell_id
    from flows.grid import GridParams, GridProgress, Outcome, dispatch

    params = GridParams(
        datasets=["hopper-medium", "door-human"], seeds=[0], preset="quick", mode="dispatch", poll_seconds=0.01
    )
    cells = {c.task: c for c in params.cells()}
    states = {  # what each poll reads, in order: door-human waits two polls for a worker
        "hopper-medium": [Running(), Running(), Running(), Completed()],
        "door-human": [Scheduled(), Scheduled(), Running(), Running(), Completed()],
    }
    fake = FakeDispatch({task: [Scheduled()] for task in states})
    polls: list[int] = []
    label_of: dict = {}

    def read_runs(client, ids):
        polls.append(len(polls))
        for i in ids:
            run = fake.runs[i]
            task = label_of.setdefault(i, run.name.rsplit("-", 1)[0])
            run.state = states[task].pop(0)
        return [fake.runs[i] for i in ids]

    units = [[cells["hopper-medium"]], [cells["door-human"]]]
    progress = GridProgress(units, parallelism=2, key=None, planned=[10.0, 10.0], already=set())
    began_at: dict[str, list[int]] = {}
    original = progress.began
    monkeypatch.setattr(
        progress, "began", lambda ids: (began_at.setdefault(ids[0], []).append(len(polls)), original(ids))
    )
    monkeypatch.setattr(dispatch, "run_deployment", fake.run_deployment)
    monkeypatch.setattr(dispatch, "_read_runs", read_runs)
    monkeypatch.setattr(dispatch, "adoptable_runs", lambda client, names, lost, log: {})
    monkeypatch.setattr(dispatch, "cell_summary", lambda cell, root: summary(cell))
    outcome = Outcome(progress=progress)
    dispatch.dispatch_all(units, "/unused", params, outcome)

    hopper, door = (cell_id(cells[t]) for t in ("hopper-medium", "door-human"))
    assert began_at[hopper][0] == 1 and began_at[door][0] == 3  # the first poll that read Running
    assert len(began_at[door]) == 2 and sorted(progress.started) == [0, 1]  # seen twice, started once
    assert sorted(s["task"] for s in outcome.summaries) == ["door-human", "hopper-medium"]
