"""Updates per second of each base learner (batch 256, sampling from an η-mixed buffer included),
on 1 thread, on 2 threads, and as two single-thread processes side by side (the plain layouts);
then, for learners with a stacked implementation, S seeds trained as one batched computation in
one process on 2 threads, fp32 and bf16, as total seed-updates/s and the ratio against the best
plain layout (the target: >= 3x).

    .venv/bin/python benchmarks/learner_throughput.py [--seconds 4] [--learners td3_bc bcq iql] [--stack 5]

Every measurement runs in a fresh subprocess (clean thread settings); the side-by-side pair starts
measuring at the same wall-clock instant. Shapes default to hopper (obs 11, act 3); presets are
the defaults (td3_bc paper, bcq paper, iql mujoco). Prints a table and one JSON line.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time


def worker(
    learner: str,
    threads: int,
    seconds: float,
    start_at: float,
    obs_dim: int,
    act_dim: int,
    batch: int,
    preset: str | None,
    stack: int = 0,
    precision: str = "fp32",
) -> None:
    import numpy as np
    import torch

    torch.set_num_threads(threads)
    from cabi_core.agents import make_learner
    from cabi_core.training.mixing import MixedSampler
    from cabi_core.transitions import Transitions

    rng = np.random.default_rng(0)

    def buf(n):
        return Transitions(
            rng.standard_normal((n, obs_dim)),
            rng.uniform(-1, 1, (n, act_dim)),
            rng.standard_normal(n),
            rng.standard_normal((n, obs_dim)),
            (rng.random(n) < 0.01).astype(np.float32),
        )

    real, imagined = buf(100_000), buf(50_000)
    seeds = range(max(stack, 1))
    agents = [make_learner(learner, obs_dim, act_dim, preset, seed=s) for s in seeds]
    for agent in agents:
        agent.prepare(real, episode_returns=np.array([0.0, 1000.0]))
    samplers = [MixedSampler(real, imagined, eta=0.7, batch_size=batch, seed=s) for s in seeds]
    if stack:
        from cabi_core.agents import STACKED

        stacked = STACKED[learner](agents, [torch.Generator().manual_seed(s) for s in seeds], precision=precision)

        def step() -> None:
            stacked.update([s.sample() for s in samplers])
    else:

        def step() -> None:
            agents[0].update(samplers[0].sample())

    for _ in range(3):  # warm-up
        step()
    while time.time() < start_at:
        time.sleep(0.005)
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        step()
        n += 1
    dt = time.perf_counter() - t0
    print(
        json.dumps(
            {
                "learner": learner,
                "threads": threads,
                "updates": n,
                "seconds": dt,
                "updates_per_s": n * max(stack, 1) / dt,
            }
        )
    )


def launch(
    args, learner: str, threads: int, start_at: float, stack: int = 0, precision: str = "fp32"
) -> subprocess.Popen:
    cmd = [
        sys.executable,
        __file__,
        "--worker",
        learner,
        str(threads),
        str(args.seconds),
        str(start_at),
        "--obs-dim",
        str(args.obs_dim),
        "--act-dim",
        str(args.act_dim),
        "--batch",
        str(args.batch),
        "--as-stack",
        str(stack),
        "--precision",
        precision,
    ]
    env = {**os.environ, "OMP_NUM_THREADS": str(threads)}
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True, env=env)


def collect(procs) -> list[float]:
    rates = []
    for p in procs:
        out, _ = p.communicate()
        if p.returncode != 0:
            raise RuntimeError(f"benchmark worker failed ({p.returncode})")
        rates.append(json.loads(out.strip().splitlines()[-1])["updates_per_s"])
    return rates


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=4.0, help="measuring time per run")
    ap.add_argument("--learners", nargs="+", default=["td3_bc", "bcq", "iql"])
    ap.add_argument("--obs-dim", type=int, default=11)
    ap.add_argument("--act-dim", type=int, default=3)
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--startup", type=float, default=8.0, help="seconds allowed for import + warm-up")
    ap.add_argument("--worker", nargs=4, metavar=("LEARNER", "THREADS", "SECONDS", "START_AT"))
    ap.add_argument("--preset")
    ap.add_argument("--stack", type=int, default=5, help="seeds per stacked run (0: skip the stacked rows)")
    ap.add_argument("--as-stack", type=int, default=0, help=argparse.SUPPRESS)
    ap.add_argument("--precision", default="fp32", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        name, threads, seconds, start_at = args.worker
        worker(
            name,
            int(threads),
            float(seconds),
            float(start_at),
            args.obs_dim,
            args.act_dim,
            args.batch,
            args.preset,
            args.as_stack,
            args.precision,
        )
        return
    from cabi_core.hardware import detect

    print(f"hardware: {detect().summary()}")

    print(
        f"batch {args.batch}, obs {args.obs_dim}, act {args.act_dim}, eta 0.7, {args.seconds:g}s each; "
        f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} CPUs"
    )
    print(f"{'learner':8s} {'1 thread':>10s} {'2 threads':>10s} {'2 procs x 1 thread (each; total)':>34s}")
    results = []
    for learner in args.learners:
        row = {"learner": learner}
        for threads in (1, 2):
            row[f"threads_{threads}"] = collect([launch(args, learner, threads, time.time() + args.startup)])[0]
        start = time.time() + args.startup
        pair = collect([launch(args, learner, 1, start), launch(args, learner, 1, start)])
        row["side_by_side"] = pair
        row["side_by_side_total"] = sum(pair)
        results.append(row)
        each = " / ".join(f"{r:.1f}" for r in pair)
        print(
            f"{learner:8s} {row['threads_1']:10.1f} {row['threads_2']:10.1f} {each:>24s}; {sum(pair):7.1f}", flush=True
        )
    from cabi_core.agents import stackable

    best_plain = {r["learner"]: max(r["threads_1"], r["threads_2"], r["side_by_side_total"]) for r in results}
    stacked_rows = [name for name in args.learners if stackable(name)] if args.stack else []
    if stacked_rows:
        print(f"\n{args.stack} seeds stacked per process: total seed-updates/s (x the best plain layout)")
    for learner in stacked_rows:
        row = {"learner": learner, "seeds": args.stack}
        for precision in ("fp32", "bf16"):
            rate = collect([launch(args, learner, 2, time.time() + args.startup, args.stack, precision)])[0]
            start = time.time() + args.startup
            pair = sum(
                collect(
                    [
                        launch(args, learner, 1, start, args.stack, precision),
                        launch(args, learner, 1, start, args.stack, precision),
                    ]
                )
            )
            row[precision], row[f"{precision}_pair"] = rate, pair
            row[f"{precision}_ratio"], row[f"{precision}_pair_ratio"] = (
                rate / best_plain[learner],
                pair / best_plain[learner],
            )
        next(r for r in results if r["learner"] == learner)["stacked"] = row
        for precision in ("fp32", "bf16"):
            print(
                f"{learner:8s} {precision}: one process x 2 threads {row[precision]:7.1f} "
                f"({row[precision + '_ratio']:.2f}x); two processes x 1 thread {row[precision + '_pair']:7.1f} "
                f"({row[precision + '_pair_ratio']:.2f}x)",
                flush=True,
            )
    print(json.dumps({"updates_per_s": results}))


if __name__ == "__main__":
    main()
