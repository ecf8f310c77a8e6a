"""Updates per second of each single learner with its optimiser steps taken as the learners take
them (``agents.base.step``: the gradient of the optimiser's own parameters alone) against the
zero_grad / backward / step form, interleaved in one process so both see the same machine load.

    .venv/bin/python benchmarks/update_step.py [--learners td3_bc iql bcq] [--rounds 7] [--updates 40]

Both forms compute the same updates (bitwise: the gradients of the optimiser's parameters are the
same arithmetic); ``backward`` also computes the gradients of every network a loss runs through
(the critic under an actor's loss), which the next step throws away. Shapes default to hopper
(obs 11, act 3), batch 256, the learners' default MuJoCo presets; 1 thread. Prints each learner's
median updates/s of both forms and their ratio, and one JSON line.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from collections.abc import Callable

import numpy as np
import torch

from cabi_core.agents import bcq, default_preset, iql, make_learner, td3_bc
from cabi_core.agents.base import Batch, step
from cabi_core.hardware import detect
from cabi_core.transitions import Transitions

MODULES = {"td3_bc": td3_bc, "iql": iql, "bcq": bcq}


def backward_step(optimizer: torch.optim.Optimizer, loss: torch.Tensor) -> None:
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    optimizer.step()


def batch(obs_dim: int, act_dim: int, rows: int, rng: np.random.Generator) -> Batch:
    def f(*shape: int) -> torch.Tensor:
        return torch.as_tensor(rng.standard_normal(shape).astype(np.float32))

    return Batch(f(rows, obs_dim), f(rows, act_dim).clamp(-1, 1), f(rows), f(rows, obs_dim), torch.zeros(rows))


def rate(name: str, form: Callable, learner, batches: list[Batch]) -> float:
    MODULES[name].step = form  # the learner module's own name for the step
    started = time.perf_counter()
    for b in batches:
        learner.update(b)
    return len(batches) / (time.perf_counter() - started)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--learners", nargs="+", default=list(MODULES), choices=list(MODULES))
    p.add_argument("--rounds", type=int, default=7)
    p.add_argument("--updates", type=int, default=40, help="updates per form per round")
    p.add_argument("--obs-dim", type=int, default=11)
    p.add_argument("--act-dim", type=int, default=3)
    a = p.parse_args()
    torch.set_num_threads(1)
    rng = np.random.default_rng(0)
    print(f"{detect().summary()}; 1 thread; median of {a.rounds} interleaved rounds")
    rows = []
    for name in a.learners:
        cfg = default_preset(name, "mujoco")
        learners = {form: make_learner(name, a.obs_dim, a.act_dim, cfg, seed=0) for form in ("step", "backward")}
        batches = [batch(a.obs_dim, a.act_dim, 256, rng) for _ in range(a.updates)]
        first = batches[0]
        data = Transitions(
            *(
                getattr(first, f).numpy()
                for f in ("observations", "actions", "rewards", "next_observations", "terminals")
            )
        )
        for learner in learners.values():
            learner.prepare(data, np.array([0.0, 100.0]))  # state statistics, reward scale
        rates: dict[str, list[float]] = {"step": [], "backward": []}
        rate(name, step, learners["step"], batches[:4])  # warm-up of both
        rate(name, backward_step, learners["backward"], batches[:4])
        for r in range(a.rounds):
            order = ("step", "backward") if r % 2 == 0 else ("backward", "step")
            for form in order:
                fn = step if form == "step" else backward_step
                rates[form].append(rate(name, fn, learners[form], batches))
        MODULES[name].step = step
        med = {form: statistics.median(v) for form, v in rates.items()}
        row = {"learner": name, **{f"{k}_updates_per_s": v for k, v in med.items()}}
        row["ratio"] = med["step"] / med["backward"]
        rows.append(row)
        print(
            f"{name:7s} own-gradient step {med['step']:7.1f}/s   backward {med['backward']:7.1f}/s   {row['ratio']:.3f}x"
        )
    print(json.dumps({"hardware": detect().to_dict(), "rows": rows}))


if __name__ == "__main__":
    main()
