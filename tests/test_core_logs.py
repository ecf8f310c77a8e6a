"""What the Prefect-free core logs inside a run reaches that run's page on the dashboard."""

from __future__ import annotations

import logging

from prefect import flow, task
from prefect.client.orchestration import get_client
from prefect.client.schemas.filters import LogFilter, LogFilterFlowRunId
from prefect.logging.handlers import APILogHandler

from tasks.run_log import forward_core_logs


@task
def warn_like_the_store(text: str) -> None:
    logging.getLogger("cabi.store").warning(text)


@flow
def run_that_warns(text: str) -> None:
    warn_like_the_store(text)
    logging.getLogger("cabi.training").warning(text + " (flow)")


def test_core_warnings_are_filed_with_their_run(prefect_harness):
    forward_core_logs()  # a second call adds no second handler
    assert sum(isinstance(h, APILogHandler) for h in logging.getLogger("cabi").handlers) == 1
    state = run_that_warns("group stage/slot cannot be read", return_state=True)
    APILogHandler().flush()
    run_id = state.state_details.flow_run_id
    with get_client(sync_client=True) as client:  # the session's server holds other tests' logs too
        mine = client.read_logs(log_filter=LogFilter(flow_run_id=LogFilterFlowRunId(any_=[run_id])), limit=200)
    messages = {entry.message for entry in mine}
    assert "group stage/slot cannot be read" in messages
    assert "group stage/slot cannot be read (flow)" in messages
    assert any(entry.task_run_id is not None for entry in mine if entry.message == "group stage/slot cannot be read")


def test_core_logs_outside_a_run_stay_off_the_api(recwarn):
    logging.getLogger("cabi.store").warning("outside any run")
    assert not [w for w in recwarn if "API" in str(w.message)]
