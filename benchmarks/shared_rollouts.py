"""A k sweep's imagination rolled out once against once per k: wall time on this machine.

    .venv/bin/python benchmarks/shared_rollouts.py [--threads 2] [--batch 2000] [--k 10 20 50 100]

The second study's amounts for halfcheetah-random (horizons 3 + 3, a FIFO of 20 start-state
batches' worth of samples, here ``--batch`` start states per direction per round), paper-size
models with random weights (the speed of a forward pass does not depend on what was learnt) on a
hopper-shaped synthetic dataset. The baseline imagines each k alone, as every k's own stage did
before its cells shared rollouts; ours is ``imagine_together``, one rollout for the k whose FIFO
keeps the most rounds. Both run in this process, and the buffers are checked equal sample for
sample. Rounds are independent of k (the filter draws no random number), so the expected ratio is
the sum of the k values' rounds over the largest; the measured one says what the filters' own
copies cost on top. Prints a table and one JSON line.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from imagination_throughput import dataset, models

from cabi_core.hardware import detect
from cabi_core.imagination import ImaginationConfig, imagine, imagine_together


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--batch", type=int, default=2000, help="start states per direction per round")
    ap.add_argument("--k", type=float, nargs="+", default=[10, 20, 50, 100])
    ap.add_argument("--rows", type=int, default=100_000)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    data, m = dataset(args.rows), models()
    configs = [
        ImaginationConfig(keep_percent=k, rollout_batch=args.batch, capacity=20 * args.batch, rounds=200)
        for k in args.k
    ]
    print(f"hardware: {detect().summary()}; torch threads {args.threads}; {args.batch} start states per round")
    alone, seconds = [], []
    for config in configs:
        t0 = time.perf_counter()
        alone.append(imagine(data, m, config, seed=0))
        seconds.append(time.perf_counter() - t0)
        print(f"k = {config.keep_percent:g}: {config.effective_rounds()} rounds alone, {seconds[-1]:.1f} s")
    t0 = time.perf_counter()
    together = imagine_together(data, m, configs, seed=0)
    shared = time.perf_counter() - t0
    for a, b in zip(alone, together, strict=True):
        assert np.array_equal(a.next_observations, b.next_observations) and np.array_equal(a.rewards, b.rewards)
    rounds = [c.effective_rounds() for c in configs]
    expected = sum(rounds) / max(rounds)
    print(f"each k alone: {sum(seconds):.1f} s; one rollout for all: {shared:.1f} s ({max(rounds)} rounds)")
    print(f"speed-up {sum(seconds) / shared:.2f}x (rounds alone / rounds together: {expected:.2f}x); buffers equal")
    print(
        json.dumps(
            {
                "k": args.k,
                "rounds": rounds,
                "alone_seconds": seconds,
                "together_seconds": shared,
                "speedup": sum(seconds) / shared,
                "rounds_ratio": expected,
                "batch": args.batch,
                "threads": args.threads,
                "hardware": detect().to_dict(),
            }
        )
    )


if __name__ == "__main__":
    main()
