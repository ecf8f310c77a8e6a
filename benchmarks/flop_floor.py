"""The least time a paper-budget cell can take on this CPU: its matmul work at the CPU's peak.

    .venv/bin/python benchmarks/flop_floor.py [--task hopper-medium] [--rows N] [--preset paper]
        [--threads 2] [--stack 5]

Why: the target is a paper-budget cell in <= 4 h on 2 cores. Whether that is a matter of
engineering or of hardware is decided by arithmetic, not by tuning. This script

1. counts the floating-point work of one unit of each stage by running the real stage code once
   under ``torch.utils.flop_counter.FlopCounterMode`` (matmuls only: mm, addmm, bmm, baddbmm; the
   element-wise work is left out, so the figures are lower bounds): one ensemble training step,
   one CVAE step, one imagination rollout step per direction, one learner update (the mean of two,
   for TD3_BC's delayed actor) and, with ``--stack``, one stacked update of that many seeds;
2. measures this CPU's peak matmul rate on ``--threads`` threads, fp32 and bf16 (the best of a few
   square ``mm`` sizes, the most favourable case for the hardware);
3. multiplies the counts by the cell's budgets exactly as ``--plan`` does
   (``flows.grid.pricing.stage_seconds``) and prints each stage's floor at the fp32 and the bf16
   peak, and the cell's total against the 4-hour target.

Environment steps (evaluations) are not matmul work and count zero here. Prints a table and one
JSON line.
"""

from __future__ import annotations

import argparse
import json
import time

import torch
from torch.utils.flop_counter import FlopCounterMode


def counted(fn) -> float:
    """Matmul FLOPs of one call of ``fn``."""
    with FlopCounterMode(display=False) as counter:
        fn()
    return float(counter.get_total_flops())


def peak_gflops(dtype: torch.dtype, seconds: float = 1.5) -> float:
    """The best sustained ``mm`` rate over a few square sizes (GFLOP/s)."""
    best = 0.0
    for n in (512, 1024, 2048):
        a, b = torch.randn(n, n).to(dtype), torch.randn(n, n).to(dtype)
        a @ b
        reps, t0 = 0, time.perf_counter()
        while time.perf_counter() - t0 < seconds / 3:
            a @ b
            reps += 1
        best = max(best, 2 * n**3 * reps / (time.perf_counter() - t0) / 1e9)
    return best


def stage_flops(cfg, stack: int) -> dict[str, float]:
    """FLOPs per unit of each stage, with the units ``pricing.stage_seconds`` counts in."""
    from cabi_core.datasets.registry import get_spec
    from cabi_core.imagination import ImaginationModels, imagine
    from cabi_core.models.cvae import fit_rollout_policy
    from cabi_core.models.dynamics import GaussianEnsemble, _make_optimiser, _train_step, fit_dynamics
    from flows.grid.pricing import _one_step, _synthetic, probe_learners

    spec = get_spec(cfg.task)
    o, a = spec.obs_dim, spec.act_dim
    dyn = cfg.dynamics
    data = _synthetic(o, a, 4 * dyn.batch_size + 200)
    out: dict[str, float] = {}
    if cfg.imagination is not None:
        net = GaussianEnsemble(o + a, o + 1, dyn)
        opt = _make_optimiser(net, dyn)
        x = torch.randn(dyn.ensemble_size, dyn.batch_size, o + a)
        y = torch.randn(dyn.ensemble_size, dyn.batch_size, o + 1)
        out["ensemble_step"] = counted(lambda: _train_step(net, opt, x, y, dyn, "fp32"))
        small = dyn.model_copy(update={"epochs": 1, "early_stop_patience": None})
        fwd, _ = fit_dynamics(data, "forward", small, seed=0)
        bwd, _ = fit_dynamics(data, "backward", small, seed=1)
        steps = 20
        cv = cfg.cvae.model_copy(update={"max_steps": steps, "eval_every": 10**6, "patience": None})
        fitted = []
        out["cvae_step"] = counted(lambda: fitted.append(fit_rollout_policy(data, "forward", 1.0, cv, seed=0))) / steps
        pf, pb = fitted[0][0], fit_rollout_policy(data, "backward", 1.0, cv, seed=1)[0]
        im = _one_step(cfg.imagination)
        models = ImaginationModels(fwd, bwd, pf, pb)
        out["imagination_step"] = counted(lambda: imagine(data, models, im, seed=0)) / len(im.directions)
    (learner,), (sampler,) = probe_learners(cfg, data, 1)
    out["learner_update"] = counted(lambda: [learner.update(sampler.sample()) for _ in range(2)]) / 2
    if stack > 1:
        from cabi_core.agents import STACKED, stackable

        if stackable(cfg.base):
            learners, samplers = probe_learners(cfg, data, stack)
            seeds = STACKED[cfg.base](learners, [torch.Generator().manual_seed(i) for i in range(stack)])
            out["stacked_seed_update"] = counted(
                lambda: [seeds.update([s.sample() for s in samplers]) for _ in range(2)]
            ) / (2 * stack)
    return out


def floor_seconds(cfg, rows: int, flops: dict[str, float], gflops: float) -> dict[str, float]:
    """Each stage's matmul work at ``gflops``, in the stage layout ``--plan`` prints."""
    from flows.grid.pricing import Rates, stage_seconds

    peak = gflops * 1e9

    def rate(key: str) -> float:
        return peak / flops[key] if flops.get(key) else float("inf")

    rates = Rates(
        ensemble_steps=rate("ensemble_step"),
        cvae_steps=rate("cvae_step"),
        imagination_step_s=flops.get("imagination_step", 0.0) / peak,
        learner_updates=rate("learner_update"),
        env_steps=float("inf"),
    )
    return stage_seconds(cfg, rows, rates)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--task", default="hopper-medium")
    ap.add_argument("--rows", type=int, help="transitions (default: D4RL's size for the task)")
    ap.add_argument("--preset", default="paper")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--stack", type=int, default=5, help="seeds in the stacked-update count (0: skip)")
    a = ap.parse_args(argv)

    torch.set_num_threads(a.threads)
    from cabi_core.hardware import detect
    from flows.grid import GridParams
    from flows.grid.pricing import dataset_rows

    cfg = GridParams(datasets=[a.task], seeds=[0], preset=a.preset).cells()[0]
    rows = a.rows or dataset_rows(a.task)[0]
    flops = stage_flops(cfg, a.stack)
    peaks = {"fp32": peak_gflops(torch.float32), "bf16": peak_gflops(torch.bfloat16)}
    floors = {p: floor_seconds(cfg, rows, flops, g) for p, g in peaks.items()}

    print(
        f"{cfg.task} ({rows:,} rows), preset {a.preset}, base {cfg.base}; {detect().summary()}; {a.threads} thread(s)"
    )
    print("work per unit (matmul GFLOP): " + ", ".join(f"{k} {v / 1e9:.3f}" for k, v in flops.items()))
    print(
        f"peak mm on {a.threads} thread(s): fp32 {peaks['fp32']:.0f} GFLOP/s, bf16 {peaks['bf16']:.0f} GFLOP/s "
        f"({peaks['bf16'] / peaks['fp32']:.2f}x)"
    )
    print(f"{'stage':<20} {'floor at fp32 peak':>20} {'floor at bf16 peak':>20}")
    for stage in floors["fp32"]:
        print(f"{stage:<20} {floors['fp32'][stage] / 3600:18.2f} h {floors['bf16'][stage] / 3600:18.2f} h")
    totals = {p: sum(f.values()) for p, f in floors.items()}
    print(
        f"{'cell':<20} {totals['fp32'] / 3600:18.2f} h {totals['bf16'] / 3600:18.2f} h   "
        f"(target 4 h: {totals['bf16'] / 14400:.2f}x of it at the bf16 peak)"
    )
    print(
        json.dumps(
            {
                "task": cfg.task,
                "rows": rows,
                "threads": a.threads,
                "flops_per_unit": flops,
                "peak_gflops": peaks,
                "floor_seconds": floors,
                "total_seconds": totals,
            }
        )
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
