"""Peak memory of one CABI cell at 2M transitions (the target: <= 4 GiB).

    .venv/bin/python benchmarks/cell_memory.py [--rows 2000000] [--task halfcheetah-medium-expert]
    .venv/bin/python benchmarks/cell_memory.py --stacked 5 [--task door-cloned] [--rows 1000000]

Writes a synthetic D4RL-layout file of ``--rows`` transitions with the task's shapes (halfcheetah:
17-d states, 6-d actions; random values: memory does not depend on them), then runs the whole cell,
``python -m flows.single``, on it in a subprocess with everything that sets memory at the paper's
size — the 2M real rows, 60 000 start states per direction per round, the 2M FIFO model buffer
filled, batch 256 — and the compute budgets that do not (epochs, CVAE and learner steps, hidden
widths) shrunk so the run takes minutes. Prints the largest resident set of the cell's processes
(``getrusage(RUSAGE_CHILDREN)``: the flow process or the Prefect server it starts, whichever is
larger) and the ratio to 4 GiB.

``--stacked S`` measures the one place where the stacked seed layout holds more than a cell: its
training task, which keeps S cells' imagined buffers (each up to the 2M FIFO) beside one shared
copy of the real data. The earlier stages run cell by cell, as in the single layout.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
SHRUNK = [
    "dynamics.epochs=1",
    "dynamics.hidden_units=64",
    "cvae.max_steps=200",
    "cvae.hidden_units=64",
    "train.steps=2000",
    "train.eval_every=1000",
    "train.eval_episodes=1",
    "train.final_eval_episodes=1",
]


def synthetic_file(path: Path, rows: int, obs_dim: int, act_dim: int, horizon: int) -> None:
    from cabi_core.datasets.d4rl import write_d4rl_file

    rng = np.random.default_rng(0)
    timeouts = np.zeros(rows, bool)
    timeouts[horizon - 1 :: horizon] = True
    write_d4rl_file(
        path,
        {
            "observations": rng.standard_normal((rows, obs_dim), dtype=np.float32),
            "actions": rng.uniform(-1, 1, (rows, act_dim)).astype(np.float32),
            "rewards": rng.standard_normal(rows, dtype=np.float32),
            "terminals": np.zeros(rows, bool),
            "timeouts": timeouts,
        },
        compression=None,
    )


def stacked_train_peak(args: argparse.Namespace, spec) -> None:
    """What ``train-agents-stacked`` holds: one real dataset shared by S seeds, each seed's own
    full imagined buffer, sampler and networks; then 20 stacked updates (memory does not grow with more). Peak RSS of this process."""
    import torch

    from cabi_core.agents import STACKED, default_preset, make_learner
    from cabi_core.training.mixing import MixedSampler
    from flows.grid.pricing import _synthetic

    torch.set_num_threads(args.threads)
    base = args.base or ("bcq" if spec.domain == "adroit" else "td3_bc")
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
    real = _synthetic(spec.obs_dim, spec.act_dim, args.rows)
    imagined = [_synthetic(spec.obs_dim, spec.act_dim, args.imagined, seed=1 + s) for s in range(args.stacked)]
    learners = [
        make_learner(base, spec.obs_dim, spec.act_dim, default_preset(base, spec.domain), seed=s)
        for s in range(args.stacked)
    ]
    for learner in learners:
        learner.prepare(real, episode_returns=np.array([0.0, 1.0]))
    samplers = [MixedSampler(real, im, eta=0.5, batch_size=256, seed=s) for s, im in enumerate(imagined)]
    stack = STACKED[base](learners, [torch.Generator().manual_seed(s) for s in range(args.stacked)])
    t0 = time.monotonic()
    for _ in range(20):
        stack.update([s.sample() for s in samplers])
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
    row_bytes = 4 * (2 * spec.obs_dim + spec.act_dim + 2)
    print(
        f"{spec.name} {base}: {args.stacked} seeds stacked, {args.rows:,} real rows shared, "
        f"{args.imagined:,} imagined rows per seed ({row_bytes} B/row); 20 updates in {time.monotonic() - t0:.0f} s"
    )
    print(
        f"peak resident set {peak:.2f} GiB ({peak / args.stacked:.2f} GiB per cell, "
        f"{peak / args.stacked / 4:.2f} of the 4 GiB per-cell target); interpreter + torch {before:.2f} GiB"
    )
    print(
        json.dumps(
            {
                "task": spec.name,
                "base": base,
                "seeds": args.stacked,
                "rows": args.rows,
                "imagined_per_seed": args.imagined,
                "peak_gib": peak,
                "per_cell_gib": peak / args.stacked,
            }
        )
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rows", type=int, default=2_000_000)
    ap.add_argument("--task", default="halfcheetah-medium-expert")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument(
        "--stacked",
        type=int,
        default=0,
        metavar="S",
        help="measure instead the train stage of S seeds stacked (seed_layout=stacked)",
    )
    ap.add_argument("--imagined", type=int, default=2_000_000, help="imagined rows per seed (--stacked)")
    ap.add_argument("--base", help="learner for --stacked (default: the task's)")
    ap.add_argument("--stacked-worker", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    from cabi_core.datasets.registry import get_spec

    spec = get_spec(args.task)
    if args.stacked_worker:
        stacked_train_peak(args, spec)
        return
    if args.stacked:
        cmd = [sys.executable, __file__, "--stacked-worker", *sys.argv[1:]]
        out = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True)
        if out.returncode != 0:
            raise SystemExit(f"the measurement failed ({out.returncode}):\n{out.stderr[-3000:]}")
        print(out.stdout, end="")
        return
    with tempfile.TemporaryDirectory(prefix="cabi-mem-") as tmp:
        data = Path(tmp) / f"{spec.name}.hdf5"
        synthetic_file(data, args.rows, spec.obs_dim, spec.act_dim, spec.horizon)
        cmd = [
            sys.executable,
            "-m",
            "flows.single",
            "--task",
            spec.name,
            "--dataset-file",
            str(data),
            "--root",
            str(Path(tmp) / "root"),
            "--threads",
            str(args.threads),
        ]
        for item in SHRUNK:
            cmd += ["--set", item]
        t0 = time.monotonic()
        out = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True)
        wall = time.monotonic() - t0
        if out.returncode != 0:
            raise SystemExit(f"the cell failed ({out.returncode}):\n{out.stdout[-3000:]}\n{out.stderr[-3000:]}")
        result = json.loads(out.stdout.strip().splitlines()[-1])
    peak_gib = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 2**20  # KiB → GiB
    print(f"{spec.name}: {args.rows:,} real rows, paper rollout amounts and 2M FIFO; shrunk budgets {SHRUNK}")
    print(f"peak resident set {peak_gib:.2f} GiB ({peak_gib / 4:.2f} of the 4 GiB target), cell wall {wall:.0f} s")
    print(json.dumps({"rows": args.rows, "peak_gib": peak_gib, "wall_seconds": wall, "score": result.get("score")}))


if __name__ == "__main__":
    main()
