"""Server and worker faults on a real local stack (slow: minutes, `-m slow`).

1. A worker killed (SIGKILL, with its flow-run processes) mid-grid: the zombie automation marks
   the orphaned runs Crashed within minutes; a new worker and a re-triggered grid finish it, the
   finished stages Cached and the interrupted training resumed from its checkpoint.
2. The server killed and restarted mid-grid (same SQLite database): the grid, re-triggered if it
   did not survive, completes.
"""

from __future__ import annotations

import json
import signal
import time
from pathlib import Path

import pytest

from cabi_core.storage import store
from deployments import stack
from tests.helpers import client_for, prefect_cli

pytestmark = pytest.mark.slow

LONG_TRAIN = {"dynamics": {"epochs": 3}, "cvae": {"max_steps": 200}, "train": {"steps": 4000, "eval_every": 500}}


def params(root: Path, seeds: str) -> list[str]:
    return [
        "--param",
        'datasets=["riskworld-random"]',
        "--param",
        f"seeds={seeds}",
        "--param",
        "mode=dispatch",
        "--param",
        f"root={root}",
        "--param",
        f"overrides={json.dumps(LONG_TRAIN)}",
    ]


def trigger(state: Path, api_url: str, args: list[str], watch: bool) -> str:
    extra = ["--watch", "--watch-timeout", "600"] if watch else []
    out = prefect_cli(state, api_url, "deployment", "run", "cabi/smoke", *args, *extra, timeout=700)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    return out.stdout


def run_states(api_url: str) -> dict[str, str]:
    with client_for(api_url) as client:
        return {r.name: r.state.name for r in client.read_flow_runs(limit=200) if r.state is not None}


def wait_for(predicate, timeout: float, every: float = 2.0, what: str = "condition"):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(every)
    raise TimeoutError(f"{what} not reached within {timeout:.0f} s")


@pytest.fixture
def fresh_stack(tmp_path):
    state = tmp_path / "stack"
    record = stack.up(state, port=None, workers=1)
    try:
        yield state, record
    finally:
        for pid in stack.down(state):
            assert not stack.pid_alive(pid)


def test_worker_killed_mid_grid_then_zombies_crash_and_the_grid_resumes(fresh_stack, tmp_path):
    state, record = fresh_stack
    api_url, root = record["api_url"], tmp_path / "root"
    trigger(state, api_url, params(root, "[0, 1]"), watch=False)
    checkpoints = root / "riskworld-random" / "checkpoints"
    wait_for(lambda: any(checkpoints.rglob("*.pt")), 400, what="a training checkpoint")
    stack.kill_tree(stack.read_stack(state)["pids"]["worker-0"], signal.SIGKILL)  # its flow runs too

    def crashed():
        states = run_states(api_url)
        running = [n for n, s in states.items() if s == "Running"]
        return not running and any(s == "Crashed" for s in states.values())

    wait_for(crashed, 420, every=5, what="zombie runs marked Crashed")
    stack.restart(state, "worker-0")
    trigger(state, api_url, params(root, "[0, 1]"), watch=True)
    resumed = []
    for seed in (0, 1):
        train = store.open_root(root / "riskworld-random" / f"seed{seed}.zarr", mode="r")["train"]
        (slot,) = list(train.group_keys())
        resumed.append(train[slot].attrs["summary"]["resumed_from"])
    assert any(r for r in resumed), resumed  # at least the killed training resumed from its checkpoint


def test_server_restarted_mid_grid_and_the_grid_completes(fresh_stack, tmp_path):
    state, record = fresh_stack
    api_url, root = record["api_url"], tmp_path / "root"
    trigger(state, api_url, params(root, "[0]"), watch=False)
    wait_for(lambda: (root / "riskworld-random" / "seed0.zarr").exists(), 300, what="the first stage")
    stack.stop_pid(stack.read_stack(state)["pids"]["server"])
    time.sleep(5)
    stack.restart(state, "server")
    trigger(state, api_url, params(root, "[0]"), watch=True)  # a re-triggered grid is not blocked
    states = run_states(api_url)
    assert any(n.startswith("riskworld-random-seed0") and s == "Completed" for n, s in states.items()), states
