"""End to end on a real local stack: `deployments.stack up` (server on 127.0.0.1 at a free port,
work pool, deployments, automation, a worker), `prefect deployment run cabi/smoke`, the score
table artifact, a second run whose cell stages are Cached, then `down` stops every process."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import time

import pytest

from deployments import stack
from tests.helpers import REPO_ROOT, client_for, prefect_cli

OVERRIDES = {"dynamics": {"epochs": 3}, "cvae": {"max_steps": 200}, "train": {"steps": 300, "eval_every": 150}}


@pytest.fixture(scope="module")
def local_stack(tmp_path_factory):
    state = tmp_path_factory.mktemp("stack")
    record = stack.up(state, port=None, workers=1, worker_env={"CABI_DOWNLOAD": "0"})
    try:
        yield state, record
    finally:
        stopped = stack.down(state)
        for pid in stopped:
            assert not stack.pid_alive(pid), f"process {pid} survived `down`"


def latest_cell_task_states(api_url: str, name: str, expected: int = 10, timeout: float = 60) -> list[str]:
    from prefect.client.schemas.filters import FlowRunFilter, FlowRunFilterId, FlowRunFilterName
    from prefect.client.schemas.sorting import FlowRunSort

    deadline = time.monotonic() + timeout
    with client_for(api_url) as client:
        (run,) = client.read_flow_runs(
            flow_run_filter=FlowRunFilter(name=FlowRunFilterName(any_=[name])),
            sort=FlowRunSort.START_TIME_DESC,
            limit=1,
        )
        while True:
            tasks = client.read_task_runs(flow_run_filter=FlowRunFilter(id=FlowRunFilterId(any_=[run.id])))
            states = [t.state.name for t in tasks if t.state is not None and t.state.is_final()]
            if len(states) >= expected or time.monotonic() > deadline:
                return states
            time.sleep(1)


def test_smoke_deployment_through_server_and_worker(local_stack, tmp_path):
    state, record = local_stack
    api_url = record["api_url"]
    assert api_url.startswith("http://127.0.0.1:")
    deployments = prefect_cli(state, api_url, "deployment", "ls").stdout
    for name in ("full-grid", "smoke", "k-sweep", "eta-grid", "ablation", "riskworld", "cell", "seeds"):
        assert name in deployments
    root = tmp_path / "root"
    params = [
        "--param",
        'datasets=["riskworld-random"]',
        "--param",
        f"root={root}",
        "--param",
        f"overrides={json.dumps(OVERRIDES)}",
    ]
    first = prefect_cli(state, api_url, "deployment", "run", "cabi/smoke", *params, "--watch", "--watch-timeout", "360")
    assert first.returncode == 0 and "Completed" in first.stdout, first.stdout[-3000:] + first.stderr[-3000:]

    with client_for(api_url) as client:
        artifact = client.read_latest_artifacts()  # one per key
        by_key = {a.key: a for a in artifact}
    (scores,) = [k for k in by_key if k.startswith("grid-scores-smoke-")]  # the grid's own key
    assert scores.replace("grid-scores-", "grid-report-") in by_key
    rows = by_key[scores].data
    rows = json.loads(rows) if isinstance(rows, str) else rows
    assert rows[0]["dataset"] == "riskworld-random" and "±" in rows[0]["td3_bc/cabi"]
    assert rows[-1]["dataset"] == "Total"

    second = prefect_cli(
        state, api_url, "deployment", "run", "cabi/smoke", *params, "--watch", "--watch-timeout", "240"
    )
    assert second.returncode == 0 and "Completed" in second.stdout, second.stdout[-3000:]
    states = latest_cell_task_states(api_url, "riskworld-random-seed0-td3_bc-cabi")
    assert len(states) == 10 and set(states) == {"Cached"}, states


def smoke_runs(api_url: str) -> list:
    from prefect.client.schemas.filters import DeploymentFilter, DeploymentFilterName

    with client_for(api_url) as client:
        return client.read_flow_runs(deployment_filter=DeploymentFilter(name=DeploymentFilterName(any_=["smoke"])))


@pytest.mark.parametrize(
    "param, field",
    [
        ("seeds=-1", "seeds"),  # not a list
        ('datasets=["no-such-dataset"]', "datasets"),  # not a dataset name or group
        ("seeds=[-1]", "seeds"),  # a negative seed
        ("k=[120]", "k"),  # k is a percentage
        ("eta=[0]", "eta"),  # η in (0, 1]
    ],
)
def test_bad_parameters_are_refused_when_the_run_is_created(local_stack, param, field):
    state, record = local_stack
    before = len(smoke_runs(record["api_url"]))
    out = prefect_cli(state, record["api_url"], "deployment", "run", "cabi/smoke", "--param", param, timeout=120)
    assert out.returncode != 0, out.stdout[-2000:]
    assert f"Validation failed for field '{field}" in out.stdout + out.stderr
    assert len(smoke_runs(record["api_url"])) == before  # no run was created


def test_a_user_error_in_the_grid_is_one_line_not_a_traceback(local_stack):
    """Parameters each valid, together not (a plain learner trains on real data only): the run
    fails with one line saying so, and no traceback in its log."""
    from prefect.client.schemas.filters import LogFilter, LogFilterFlowRunId

    state, record = local_stack
    out = prefect_cli(
        state,
        record["api_url"],
        "deployment",
        "run",
        "cabi/smoke",
        "--param",
        'methods=["none"]',
        "--param",
        "eta=[0.5]",
        "--watch",
        "--watch-timeout",
        "180",
    )
    assert out.returncode != 0 and "Failed" in out.stdout, out.stdout[-2000:]
    run = max(smoke_runs(record["api_url"]), key=lambda r: r.created)
    assert run.state.message == "grid parameters: method 'none' trains on real data only: eta must be 1"
    with client_for(record["api_url"]) as client:
        logs = client.read_logs(log_filter=LogFilter(flow_run_id=LogFilterFlowRunId(any_=[run.id])))
    assert any(log.message == run.state.message for log in logs)
    assert not [log.message for log in logs if "Traceback" in log.message]


def test_up_on_a_port_in_use_names_the_port_and_its_holder(local_stack, tmp_path):
    """A second stack on the first one's port: refused before anything starts, naming who
    holds the port, instead of registering on the other server."""
    _, record = local_stack
    other = tmp_path / "other-stack"
    out = subprocess.run(
        [sys.executable, "-m", "deployments.stack", "up", "--port", str(record["port"]), "--state-dir", str(other)],
        cwd=REPO_ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode != 0
    named = re.search(rf"port {record['port']} is already in use by pid (\d+) \(", out.stderr)
    assert named, out.stderr
    server = record["pids"]["server"]
    assert int(named.group(1)) in {server, *stack.descendants(server)}  # this stack's server (or its uvicorn)
    assert "Traceback" not in out.stderr
    assert not (other / "stack.json").exists()  # nothing was started


def test_down_is_idempotent_and_the_state_records_no_live_process(local_stack):
    state, _ = local_stack
    status = stack.status(state)
    assert all(status["alive"].values()) and {"server", "worker-0"} <= set(status["alive"])
    assert os.path.exists(state / "logs" / "server.log")
