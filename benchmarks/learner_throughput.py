"""Updates per second of each base learner (batch 256, sampling from an η-mixed buffer included),
on 1 thread, on 2 threads, and as two single-thread processes side by side.

    .venv/bin/python benchmarks/learner_throughput.py [--seconds 4] [--learners td3_bc bcq iql]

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


def worker(learner: str, threads: int, seconds: float, start_at: float, obs_dim: int, act_dim: int,
           batch: int, preset: str | None) -> None:
    import numpy as np
    import torch

    torch.set_num_threads(threads)
    from cabi_core.agents import make_learner
    from cabi_core.mixing import MixedSampler
    from cabi_core.transitions import Transitions

    rng = np.random.default_rng(0)

    def buf(n):
        return Transitions(rng.standard_normal((n, obs_dim)), rng.uniform(-1, 1, (n, act_dim)),
                           rng.standard_normal(n), rng.standard_normal((n, obs_dim)),
                           (rng.random(n) < 0.01).astype(np.float32))

    real = buf(100_000)
    agent = make_learner(learner, obs_dim, act_dim, preset, seed=0)
    agent.prepare(real, episode_returns=np.array([0.0, 1000.0]))
    sampler = MixedSampler(real, buf(50_000), eta=0.7, batch_size=batch, seed=0)
    for _ in range(3):  # warm-up
        agent.update(sampler.sample())
    while time.time() < start_at:
        time.sleep(0.005)
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        agent.update(sampler.sample())
        n += 1
    dt = time.perf_counter() - t0
    print(json.dumps({"learner": learner, "threads": threads, "updates": n, "seconds": dt,
                      "updates_per_s": n / dt}))


def launch(args, learner: str, threads: int, start_at: float) -> subprocess.Popen:
    cmd = [sys.executable, __file__, "--worker", learner, str(threads), str(args.seconds), str(start_at),
           "--obs-dim", str(args.obs_dim), "--act-dim", str(args.act_dim), "--batch", str(args.batch)]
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
    args = ap.parse_args()
    if args.worker:
        name, threads, seconds, start_at = args.worker
        worker(name, int(threads), float(seconds), float(start_at), args.obs_dim, args.act_dim,
               args.batch, args.preset)
        return

    print(f"batch {args.batch}, obs {args.obs_dim}, act {args.act_dim}, eta 0.7, {args.seconds:g}s each; "
          f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} CPUs")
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
        print(f"{learner:8s} {row['threads_1']:10.1f} {row['threads_2']:10.1f} {each:>24s}; {sum(pair):7.1f}",
              flush=True)
    print(json.dumps({"updates_per_s": results}))


if __name__ == "__main__":
    main()
