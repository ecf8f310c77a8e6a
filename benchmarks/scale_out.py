"""Scale-out in dispatch mode: the same small grid finished by 1 worker and by k workers.

    .venv/bin/python benchmarks/scale_out.py [--workers 1 2] [--seeds 0 1 2 3 4 5] [--datasets riskworld-random]

For each worker count it starts a private stack (server on a free 127.0.0.1 port, deployments,
no default workers), then ``k`` process workers with ``--limit 1`` each (one cell at a time, one
torch thread: a worker stands for one core, or one machine), and runs the grid in dispatch mode
from this process's side (``python -m flows.grid --mode dispatch``): the grid run only waits on
its cells, so it holds no worker slot. Every worker count gets a fresh artefact root, so nothing
is Cached. Prints the wall time per worker count, the speed-up against 1 worker, the cells
found in the store, and the cores the server and the workers themselves used meanwhile (CPU
seconds over wall; the flow runs' own work excluded): the orchestration share ``--plan`` sets
aside on the machine that runs the server.

The model: a cell is a chain of stages on one thread; cells share nothing but the root (leases
keep two workers off one stage), so k workers on k free cores take ⌈cells / k⌉ cell times, plus
the per-run start-up (Python, Prefect, the dataset) that every cell pays wherever it runs.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from deployments import stack


def cpu_seconds(pids: list[int]) -> float:
    """User + system CPU seconds the processes have used so far (gone ones count 0)."""
    tick = os.sysconf("SC_CLK_TCK")
    total = 0.0
    for pid in pids:
        try:
            with open(f"/proc/{pid}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
        except OSError:
            continue
        total += (int(fields[11]) + int(fields[12])) / tick  # utime, stime
    return total


def orchestration_pids(record: dict) -> list[int]:
    """The server with everything it started, and each worker itself (its flow runs are the work)."""
    server = record["pids"]["server"]
    workers = [pid for name, pid in record["pids"].items() if name.startswith("worker-")]
    return [server, *stack.descendants(server), *workers]


def one(workers: int, args: argparse.Namespace) -> dict:
    state = Path(tempfile.mkdtemp(prefix=f"cabi-scale{workers}-"))
    root = state / "root"
    record = stack.up(state, port=None, workers=0)
    try:
        for i in range(workers):
            stack.record_process(
                record, f"worker-{i}", stack.start_worker(state, record["api_url"], record["pool"], i, limit=1)
            )
            stack._write_stack(state, record)
        env = stack.prefect_env(state, record["api_url"])
        cmd = [
            sys.executable,
            "-m",
            "flows.grid",
            "--mode",
            "dispatch",
            "--preset",
            args.preset,
            "--datasets",
            *args.datasets,
            "--seeds",
            *map(str, args.seeds),
            "--root",
            str(root),
        ]
        watched = orchestration_pids(record)
        cpu0, t0 = cpu_seconds(watched), time.monotonic()
        out = subprocess.run(cmd, env=env, cwd=stack.REPO, capture_output=True, text=True, timeout=args.timeout)
        wall = time.monotonic() - t0
        orchestration = cpu_seconds(watched) - cpu0
        if out.returncode != 0:
            raise RuntimeError(f"grid with {workers} workers failed:\n{out.stdout[-3000:]}\n{out.stderr[-3000:]}")
        from cabi_core.reporting import tables

        cells = len(tables.cell_results(root))
    finally:
        stack.down(state)
    return {"workers": workers, "wall_seconds": wall, "cells": cells, "orchestration_cores": orchestration / wall}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--workers", nargs="+", type=int, default=[1, 2])
    ap.add_argument("--datasets", nargs="+", default=["riskworld-random"])
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2, 3, 4, 5])
    ap.add_argument("--preset", default="quick")
    ap.add_argument("--timeout", type=float, default=1800)
    args = ap.parse_args()
    print(
        f"{len(args.datasets) * len(args.seeds)} cells ({args.preset}); {os.cpu_count()} CPUs; "
        f"load average {os.getloadavg()[0]:.2f}",
        flush=True,
    )
    rows = []
    for k in args.workers:
        rows.append(one(k, args))
        base = rows[0]["wall_seconds"]
        r = rows[-1]
        print(
            f"{k} worker(s): {r['wall_seconds']:.0f} s wall, {r['cells']} cells in the store, "
            f"speed-up {base / r['wall_seconds']:.2f}x (ideal {k / rows[0]['workers']:.0f}x); "
            f"server and workers used {r['orchestration_cores']:.2f} cores",
            flush=True,
        )
    print(json.dumps({"scale_out": rows}))


if __name__ == "__main__":
    main()
