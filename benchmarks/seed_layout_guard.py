"""The accuracy guard of the stacked-seed layout: the same seeds trained alone (the plain
implementation) and stacked (fp32, bf16), on real data, and whether their scores differ.

    .venv/bin/python benchmarks/seed_layout_guard.py --task hopper-medium \
        --dataset-file DIR/hopper-medium.hdf5 [--base td3_bc] [--seeds 0 1 2 3 4] \
        [--steps 20000] [--eval-every 5000] [--eval-episodes 5] [--precision fp32 bf16] [--threads 1] \
        [--jobs 1]

Each layout trains every seed from scratch with the same TrainConfig. Reported per layout: each
seed's final score and mean of the last evaluations, their mean ± std, wall time, and a
two-sided permutation test of the difference in mean final score against the plain layout
(all C(2n, n) splits of the pooled scores, so it is exact; no distributional assumption). The
guard passes when p > 0.05 for both the final and the last-mean scores. Wall times are from one
run each on a possibly shared machine (and, with ``--jobs 2``, beside another layout): the
throughput figures belong to learner_throughput.py.
Prints a table and one JSON line.
"""

from __future__ import annotations

import argparse
import itertools
import json
import time

import numpy as np


def permutation_p(a: list[float], b: list[float]) -> float:
    """Two-sided exact permutation p-value of mean(a) - mean(b)."""
    pooled = np.asarray(a + b, dtype=np.float64)
    n, observed = len(a), abs(np.mean(a) - np.mean(b))
    hits = total = 0
    for idx in itertools.combinations(range(len(pooled)), n):
        mask = np.zeros(len(pooled), bool)
        mask[list(idx)] = True
        hits += abs(pooled[mask].mean() - pooled[~mask].mean()) >= observed - 1e-12
        total += 1
    return hits / total


def _train_layout(a: argparse.Namespace, layout: str) -> dict:
    """One layout's seeds ("single" or "stacked-<precision>"): final and last-mean scores, wall time.
    Runs in its own process when ``--jobs`` > 1, so it sets its own thread count."""
    import torch

    torch.set_num_threads(a.threads)
    from cabi_core.agents import default_preset
    from cabi_core.datasets import load_dataset
    from cabi_core.envs import make_env
    from cabi_core.training.job import TrainingJob, train_offline, train_offline_seeds
    from cabi_core.training.settings import TrainConfig

    data = load_dataset(a.task, file=a.dataset_file, dataset_dir=a.dataset_dir, progress=False)
    spec = data.spec
    config = TrainConfig(
        steps=a.steps, eval_every=a.eval_every, eval_episodes=a.eval_episodes, last_evals=a.last_evals, seed=a.seeds[0]
    )
    shared = {
        "env_factory": lambda: make_env(spec.name),
        "learner_config": default_preset(a.base, spec.domain),
        "normalizer": spec.normalized_score,
        "progress": False,
    }

    def job(seeds: list[int], **fields: object) -> TrainingJob:
        return TrainingJob.on_data(
            a.base, data.transitions, config, seeds, episode_returns=data.episode_returns, **shared, **fields
        )

    started = time.perf_counter()
    if layout == "single":
        results = [train_offline(job([s]))[1] for s in a.seeds]
    else:
        _, results = train_offline_seeds(job(a.seeds, precision=layout.removeprefix("stacked-")))
    return {
        "seconds": time.perf_counter() - started,
        "rows": len(data.transitions),
        "task": spec.name,
        "final": [r.final_score for r in results],
        "last_mean": [r.last_mean_score for r in results],
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--task", required=True)
    p.add_argument("--dataset-file")
    p.add_argument("--dataset-dir")
    p.add_argument("--base", default="td3_bc", choices=["td3_bc", "iql", "bcq"])
    p.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2, 3, 4])
    p.add_argument("--steps", type=int, default=20_000)
    p.add_argument("--eval-every", type=int, default=5_000)
    p.add_argument("--eval-episodes", type=int, default=5)
    p.add_argument("--last-evals", type=int, default=3)
    p.add_argument("--precision", nargs="+", default=["fp32", "bf16"], choices=["fp32", "bf16"])
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--jobs", type=int, default=1, help="layouts trained at once, each in its own process")
    a = p.parse_args(argv)

    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    from cabi_core.hardware import detect

    names = ["single", *(f"stacked-{precision}" for precision in a.precision)]
    if a.jobs > 1:
        with ProcessPoolExecutor(a.jobs, mp_context=multiprocessing.get_context("spawn")) as pool:
            futures = {name: pool.submit(_train_layout, a, name) for name in names}
            layouts = {name: f.result() for name, f in futures.items()}
    else:
        layouts = {name: _train_layout(a, name) for name in names}
    first = layouts["single"]

    base_final, base_last = first["final"], first["last_mean"]
    print(
        f"{a.base} on {first['task']} ({first['rows']} rows), seeds {a.seeds}, {a.steps} steps, "
        f"{a.threads} thread(s) x {a.jobs} job(s), {detect().summary()}"
    )
    print(
        f"{'layout':<14} {'final (per seed)':<44} {'mean ± std':>14} {'last-mean':>14} {'p final':>8} "
        f"{'p last':>7} {'wall s':>7}"
    )
    report = {"task": first["task"], "base": a.base, "seeds": a.seeds, "steps": a.steps, "layouts": {}}
    for name, layout in layouts.items():
        final, last = layout["final"], layout["last_mean"]
        p_final = 1.0 if name == "single" else permutation_p(final, base_final)
        p_last = 1.0 if name == "single" else permutation_p(last, base_last)
        print(
            f"{name:<14} {' '.join(f'{x:6.1f}' for x in final):<44} "
            f"{np.mean(final):6.1f} ± {np.std(final):5.1f} {np.mean(last):6.1f} ± {np.std(last):5.1f} "
            f"{p_final:8.3f} {p_last:7.3f} {layout['seconds']:7.0f}"
        )
        report["layouts"][name] = {
            "final": final,
            "last_mean": last,
            "p_final": float(p_final),
            "p_last": float(p_last),
            "seconds": round(layout["seconds"], 1),
        }
    passed = {
        n: bool(v["p_final"] > 0.05 and v["p_last"] > 0.05) for n, v in report["layouts"].items() if n != "single"
    }
    report["guard_passed"] = passed
    print("guard (p > 0.05 on both):", passed)
    print(json.dumps(report))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
