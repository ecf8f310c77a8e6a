"""A trial, not kept: does keeping freed tensor memory (glibc ``mallopt``) speed up training?

    .venv/bin/python benchmarks/allocator_trial.py [--rounds 3] [--seconds 4] [--threads 1]
        [--what ensemble td3_bc iql td3_bc_stack5] [--data FILE --rows 20000 --epochs 15]

Why it was a candidate: glibc serves a multi-megabyte allocation with a fresh ``mmap`` (or trims
the heap's free top) and the kernel zeroes each 4 KiB page on first touch, so a step that frees
and reallocates its activations and casts pays page faults every step. With ``M_MMAP_THRESHOLD``
32 MiB, ``M_TRIM_THRESHOLD`` 1 GiB and ``M_TOP_PAD`` 64 MiB the freed memory is reused instead.

Each item runs in fresh subprocesses, with and without the settings, the order flipped every
round; a ratio is the median over rounds of kept against plain in the same round. Items: the
paper-size ensemble step as ``fit_dynamics`` takes it, a TD3_BC and an IQL update alone, 5 TD3_BC
seeds stacked in bf16, and with ``--data`` the real ``fit_dynamics`` on the first ``--rows`` rows of
a D4RL-layout file (forward, ``--epochs`` epochs; its own samples/s). Prints rates, page faults per
unit and peak memory, then one JSON line. The allocator never changes a computed value.
"""

from __future__ import annotations

import argparse
import ctypes
import ctypes.util
import json
import os
import resource
import statistics
import subprocess
import sys
import time
from collections.abc import Callable

ITEMS = ("ensemble", "td3_bc", "iql", "td3_bc_stack5")
OBS, ACT = 11, 3
SETTINGS = {-3: 32 << 20, -1: 1 << 30, -2: 64 << 20}  # M_MMAP_THRESHOLD, M_TRIM_THRESHOLD, M_TOP_PAD


def keep_freed_memory() -> bool:
    name = ctypes.util.find_library("c")
    if name is None:
        return False
    libc = ctypes.CDLL(name)
    return all(libc.mallopt(param, value) == 1 for param, value in SETTINGS.items())


def unit_step(item: str) -> tuple[Callable[[], object], int, str]:
    """(one unit of work, seed-units it counts, unit name)."""
    import numpy as np
    import torch

    from cabi_core.agents import STACKED, make_learner
    from cabi_core.models.dynamics import DynamicsConfig, GaussianEnsemble, _make_optimiser, _train_step
    from cabi_core.models.dynamics import training_precision as dynamics_precision
    from cabi_core.training.mixing import MixedSampler
    from flows.grid.pricing import _synthetic

    if item == "ensemble":
        cfg = DynamicsConfig()
        net = GaussianEnsemble(OBS + ACT, OBS + 1, cfg)
        opt, precision = _make_optimiser(net, cfg), dynamics_precision(cfg)
        x, y = torch.randn(7, 256, OBS + ACT), torch.randn(7, 256, OBS + 1)
        return (lambda: _train_step(net, opt, x, y, cfg, precision)), 1, f"steps/s ({precision})"
    real, imagined = _synthetic(OBS, ACT, 100_000, 0), _synthetic(OBS, ACT, 50_000, 1)
    base, seeds = ("td3_bc", 5) if item == "td3_bc_stack5" else (item, 1)
    agents = [make_learner(base, OBS, ACT, None, seed=s) for s in range(seeds)]
    for agent in agents:
        agent.prepare(real, episode_returns=np.array([0.0, 1000.0]))
    samplers = [MixedSampler(real, imagined, eta=0.7, batch_size=256, seed=s) for s in range(seeds)]
    if seeds == 1:
        return (lambda: agents[0].update(samplers[0].sample())), 1, "updates/s"
    stack = STACKED[base](agents, [torch.Generator().manual_seed(s) for s in range(seeds)], precision="bf16")
    return (lambda: stack.update([s.sample() for s in samplers])), seeds, "seed-updates/s"


def worker(args: argparse.Namespace) -> None:
    import torch

    torch.set_num_threads(args.threads)
    kept = keep_freed_memory() if args.keep else False
    if args.worker == "fit_dynamics":
        from cabi_core.datasets.d4rl import qlearning_transitions, read_d4rl_file
        from cabi_core.models.dynamics import DynamicsConfig, fit_dynamics

        data = qlearning_transitions(read_d4rl_file(args.data)).take(slice(0, args.rows))
        before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
        _, report = fit_dynamics(data, "forward", DynamicsConfig(epochs=args.epochs), seed=0)
        steps = report.epochs_run * -(-report.train_samples // 256)
        faults = (resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before) / max(steps, 1)
        rate, unit = report.samples_per_second, f"samples/s ({report.precision})"
    else:
        step, per_unit, unit = unit_step(args.worker)
        for _ in range(5):
            step()
        before, n, t0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt, 0, time.perf_counter()
        while time.perf_counter() - t0 < args.seconds:
            step()
            n += 1
        rate = n * per_unit / (time.perf_counter() - t0)
        faults = (resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before) / max(n, 1)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(json.dumps({"rate": rate, "unit": unit, "faults": faults, "peak_mib": peak, "kept": kept}))


def run_arm(args: argparse.Namespace, item: str, keep: bool) -> dict:
    cmd = [sys.executable, __file__, "--worker", item, "--seconds", str(args.seconds), "--threads", str(args.threads)]
    cmd += ["--keep"] if keep else []
    if args.data:
        cmd += ["--data", args.data, "--rows", str(args.rows), "--epochs", str(args.epochs)]
    env = {**os.environ, "OMP_NUM_THREADS": str(args.threads)}
    out = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--seconds", type=float, default=4.0, help="measuring time per run")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--what", nargs="+", default=list(ITEMS), choices=ITEMS)
    ap.add_argument("--data", help="a D4RL-layout HDF5 file: adds the real fit_dynamics")
    ap.add_argument("--rows", type=int, default=20_000)
    ap.add_argument("--epochs", type=int, default=15)
    ap.add_argument("--worker", help=argparse.SUPPRESS)
    ap.add_argument("--keep", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        worker(args)
        return
    from cabi_core.hardware import detect

    items = [*args.what, *(["fit_dynamics"] if args.data else [])]
    runs: dict[str, dict[str, list[dict]]] = {item: {"plain": [], "kept": []} for item in items}
    for r in range(args.rounds):
        for item in items:
            for keep in (False, True) if r % 2 == 0 else (True, False):
                runs[item]["kept" if keep else "plain"].append(run_arm(args, item, keep))
    print(f"{detect().summary()}; {args.threads} thread(s); {args.rounds} rounds; load {os.getloadavg()[0]:.1f}")
    print(f"{'item':<15}{'unit':<22}{'plain':>9}{'kept':>9}{'ratio':>7}{'faults/unit':>17}{'peak MiB':>15}")
    summary = {}
    for item, arms in runs.items():
        med = {arm: statistics.median(run["rate"] for run in arm_runs) for arm, arm_runs in arms.items()}
        ratio = statistics.median(k["rate"] / p["rate"] for k, p in zip(arms["kept"], arms["plain"], strict=True))
        faults = {arm: statistics.median(run["faults"] for run in arm_runs) for arm, arm_runs in arms.items()}
        peak = {arm: max(run["peak_mib"] for run in arm_runs) for arm, arm_runs in arms.items()}
        unit = arms["kept"][0]["unit"]
        summary[item] = {"unit": unit, "median": med, "ratio": ratio, "faults": faults, "peak_mib": peak}
        print(
            f"{item:<15}{unit:<22}{med['plain']:>9.1f}{med['kept']:>9.1f}{ratio:>7.2f}"
            f"{faults['plain']:>9.0f} / {faults['kept']:<5.0f}{peak['plain']:>8.0f} / {peak['kept']:<5.0f}"
        )
    print(json.dumps({"hardware": detect().to_dict(), "threads": args.threads, "items": summary}))


if __name__ == "__main__":
    main()
