"""Soak: the grid through a real server and worker, with the worker killed now and then.

    python -m deployments.soak [--datasets paper] [--seeds 0 1 2 3 4] [--preset quick]
                               [--chaos 90] [--kills 3] [--attempts 6] [--root DIR] [--dataset-dir DIR]

Starts a private stack (server on a free 127.0.0.1 port, one worker), triggers the grid, and every
``--chaos`` seconds (``--kills`` times in all) SIGKILLs the worker with its flow-run processes,
the grid run's own process included, and starts a new one. The grid itself creates a new run
for a cell whose run Crashed (``cell_retries``); when the grid run itself crashed, or failed
while still making progress, it is triggered again, up to ``--attempts`` times, and waits on the
cell runs the crashed one left queued. Cells whose dataset is missing fail with the data
layer's error and are not retried. Prints one JSON report: cells completed and
failed (from the store), grid attempts, worker kills survived, flow runs Crashed, wall time.
Not part of the test run: it takes as long as the grid takes.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path
from typing import Any

from cabi_core.pipeline.config import PRESETS
from cabi_core.reporting import tables
from deployments import stack
from flows.grid import expand_datasets

TERMINAL = {"Completed", "Failed", "Crashed", "Cancelled"}


def prefect_command(state: Path, api_url: str, *args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "prefect", *args],
        env=stack.prefect_env(state, api_url),
        cwd=stack.REPO,
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def flow_run_id(stdout: str) -> str:
    for line in stdout.splitlines():
        if "UUID:" in line:
            return line.split("UUID:")[1].strip()
    raise RuntimeError(f"no flow-run id in:\n{stdout}")


def flow_run_states(api_url: str) -> dict[str, Any]:
    out = subprocess.run(
        [
            sys.executable,
            "-c",
            "import json; from prefect.client.orchestration import get_client\n"
            "runs, offset = [], 0\n"
            "with get_client(sync_client=True) as c:\n"
            "    while True:\n"
            "        page = c.read_flow_runs(limit=200, offset=offset)\n"
            "        runs += page; offset += len(page)\n"
            "        if len(page) < 200: break\n"
            "print(json.dumps({str(r.id): [r.name, r.state.name if r.state else None] for r in runs}))",
        ],
        env={**os.environ, "PREFECT_API_URL": api_url},
        capture_output=True,
        text=True,
        timeout=120,
    )
    if out.returncode != 0:
        raise RuntimeError(f"reading flow runs failed:\n{out.stderr[-2000:]}")
    return json.loads(out.stdout)


def _cells_in_store(root: Path) -> int:
    return len(tables.cell_results(root))


def soak(args: argparse.Namespace) -> dict[str, Any]:
    state = Path(tempfile.mkdtemp(prefix="cabi-soak-"))
    root = Path(args.root or state / "root")
    record = stack.up(state, port=None, workers=1)
    api_url = record["api_url"]
    started = time.monotonic()
    kills = attempts = 0
    final = None
    params = [
        "--param",
        f"datasets={json.dumps(args.datasets)}",
        "--param",
        f"seeds={json.dumps(args.seeds)}",
        "--param",
        f"preset={args.preset}",
        "--param",
        f"root={root}",
        "--param",
        "mode=dispatch",
    ]
    if args.dataset_dir:
        params += ["--param", f"dataset_dir={args.dataset_dir}"]
    interrupted = False
    try:
        while attempts < args.attempts:
            attempts += 1
            done_before = _cells_in_store(root)
            out = prefect_command(state, api_url, "deployment", "run", "cabi/full-grid", *params)
            if out.returncode != 0:
                raise RuntimeError(out.stdout + out.stderr)
            grid_id = flow_run_id(out.stdout)
            last_kill = last_report = time.monotonic()
            while True:
                time.sleep(5)
                if time.monotonic() - last_report > 60:  # a soak stopped early still leaves its figures
                    last_report = time.monotonic()
                    print(
                        f"soak: {last_report - started:.0f} s, grid attempt {attempts}, {kills} kills, "
                        f"{_cells_in_store(root)} cells in the store",
                        file=sys.stderr,
                        flush=True,
                    )
                try:
                    final = flow_run_states(api_url).get(grid_id, [None, None])[1]
                except RuntimeError:  # the server busy for a moment: ask again at the next poll
                    continue
                if final in TERMINAL:
                    break
                if args.chaos and kills < args.kills and time.monotonic() - last_kill > args.chaos:
                    stack.kill_tree(stack.read_stack(state)["pids"]["worker-0"], signal.SIGKILL)
                    kills += 1
                    time.sleep(2)
                    stack.restart(state, "worker-0")
                    last_kill = time.monotonic()
            # Completed: done. Failed: the grid retried its cells' crashes itself, so what failed is
            # real (missing data) unless this attempt still made progress. Crashed: the grid's own
            # process was killed; trigger it again.
            if final == "Completed" or (final != "Crashed" and _cells_in_store(root) == done_before):
                break
    except KeyboardInterrupt:  # stopped by hand: still report what was reached
        interrupted = True
    finally:
        states = flow_run_states(api_url)
        stack.down(state)
    expected = len(args.datasets_expanded) * len(args.seeds)
    done = _cells_in_store(root)
    cell_runs = Counter(n for n, _ in states.values() if n and not n.startswith("grid-"))
    return {
        "cells_expected": expected,
        "cells_completed": done,
        "cells_not_completed": expected - done,
        "grid_attempts": attempts,
        "grid_final_state": final,
        "worker_kills_survived": kills,
        "flow_runs_crashed": sum(1 for _, s in states.values() if s == "Crashed"),
        "flow_runs_total": len(states),
        "flow_runs_failed": sum(1 for _, s in states.values() if s == "Failed"),
        "cell_runs_beyond_the_first": sum(n - 1 for n in cell_runs.values()),
        "wall_seconds": round(time.monotonic() - started, 1),
        "interrupted": interrupted,
        "root": str(root),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m deployments.soak", description=__doc__.split("\n\n")[0])
    p.add_argument("--datasets", nargs="+", default=["paper"])
    p.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2, 3, 4])
    p.add_argument("--preset", choices=list(PRESETS), default="quick")
    p.add_argument("--chaos", type=float, default=90.0, help="seconds between worker kills (0: none)")
    p.add_argument("--kills", type=int, default=3, help="worker kills in all")
    p.add_argument("--attempts", type=int, default=6)
    p.add_argument("--root")
    p.add_argument("--dataset-dir")
    a = p.parse_args(argv)
    a.datasets_expanded = expand_datasets(a.datasets)
    print(json.dumps(soak(a), indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
