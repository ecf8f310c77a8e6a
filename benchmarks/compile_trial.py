"""Whether the CPU's eager paths gain from fused Adam or ``torch.compile`` (inductor): the paper-size
ensemble step, eager against compiled, and each learner's update, eager against fused Adam
against compiled networks with fused Adam; hopper's shapes, on ``--threads`` threads.

    .venv/bin/python benchmarks/compile_trial.py [--what ensemble td3_bc iql bcq] [--rounds 9]
    .venv/bin/python benchmarks/compile_trial.py --stacked-bf16 [--what td3_bc iql bcq]

``--stacked-bf16`` times each learner's 5-seed bf16 stack as training runs it (Adam's fused
kernel) against the same stack with the seeds' own Adam kernel, and with compiled networks
(BCQ at door's shapes, the others at hopper's).

The variants of one item are built in one process and timed in alternating windows, so a machine
shared with other work slows them alike; each ratio is the median over rounds of a variant's rate
against the eager one's in the same round. Prints one JSON line per item. The eager paths stay
unless a variant is faster here at equal results (fused Adam and inductor change float rounding,
so they would need their own accuracy guard first).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

# why: benchmarks.gpu_cell's probes are reused; the checkout must be importable from any cwd
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch
from benchmarks.gpu_cell import _learner_step, learner_trainee

from cabi_core.models.dynamics import (
    DynamicsConfig,
    GaussianEnsemble,
    _make_optimiser,
    _train_step,
    training_precision,
)

CPU = torch.device("cpu")


def window(step: Callable[[], Any], n: int) -> float:
    t0 = time.perf_counter()
    for _ in range(n):
        step()
    return n / (time.perf_counter() - t0)


def alternate(steps: dict[str, Callable[[], Any]], n: int, rounds: int) -> dict[str, dict[str, float]]:
    """Each variant's median rate and its median ratio to the first variant in the same round."""
    for step in steps.values():
        for _ in range(3):
            step()
    rates: dict[str, list[float]] = {name: [] for name in steps}
    for _ in range(rounds):
        for name, step in steps.items():
            rates[name].append(window(step, n))
    first = rates[next(iter(steps))]
    return {
        name: {
            "median": statistics.median(r),
            "ratio": statistics.median([a / b for a, b in zip(r, first, strict=True)]),
        }
        for name, r in rates.items()
    }


def ensemble_step(compiled: bool) -> Callable[[], float]:
    cfg = DynamicsConfig()
    precision = training_precision(cfg)
    torch.manual_seed(0)
    net = GaussianEnsemble(14, 12, cfg)  # hopper: obs 11 + act 3 in, obs 11 + reward out
    if compiled:
        net.compile()
    opt = _make_optimiser(net, cfg)
    gen = torch.Generator().manual_seed(0)
    x = torch.randn(cfg.ensemble_size, cfg.batch_size, 14, generator=gen)
    y = torch.randn(cfg.ensemble_size, cfg.batch_size, 12, generator=gen)
    return lambda: _train_step(net, opt, x, y, cfg, precision)


def learner_steps(base: str) -> dict[str, Callable[[], Any]]:
    steps = {v: _learner_step(CPU, base, (11, 3), 0, v) for v in ("eager", "fused")}
    steps["compiled+fused"] = _learner_step(CPU, base, (11, 3), 0, "compiled")
    return steps


def stacked_bf16_steps(base: str, seeds: int = 5) -> dict[str, Callable[[], Any]]:
    """The bf16 seed stack as training runs it (Adam's fused kernel), against the same stack with
    the seeds' own Adam kernel put back, and with its networks compiled (inductor)."""
    from cabi_core.agents.stacked import StackedMLP

    shape = (39, 28) if base == "bcq" else (11, 3)

    def build(variant: str) -> Callable[[], Any]:
        stack, step = learner_trainee(CPU, base, shape, seeds, "bf16")
        for value in vars(stack).values():
            if variant == "seeds' Adam" and isinstance(value, torch.optim.Adam):
                for group in value.param_groups:
                    group["fused"], group["foreach"] = None, None
            if variant == "compiled" and isinstance(value, StackedMLP):
                value.compile()
        return step

    return {variant: build(variant) for variant in ("fused Adam (kept)", "seeds' Adam", "compiled")}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--what", nargs="+", default=["ensemble", "td3_bc", "iql", "bcq"])
    p.add_argument("--rounds", type=int, default=9)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--stacked-bf16", action="store_true", help="the learners' 5-seed bf16 stacks instead")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    for what in args.what:
        if args.stacked_bf16 and what != "ensemble":
            steps = stacked_bf16_steps(what)
            n = 4 if what == "bcq" else 20
        elif what == "ensemble":
            steps = {"eager": ensemble_step(False), "compiled": ensemble_step(True)}
            n = 25
        else:
            steps = learner_steps(what)
            n = 10 if what == "bcq" else 100
        t0 = time.perf_counter()
        for step in steps.values():
            step()  # compiles here, outside the timing
        compile_s = time.perf_counter() - t0
        result = alternate(steps, n, args.rounds)
        print(json.dumps({what: result, "first_call_s": round(compile_s, 1), "threads": args.threads}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
