"""Several seeds of one run trained as one stacked computation, each still its own run.

``train_seeds`` is :func:`cabi_core.training.train` for S seeds at once: one batched update per
step (see ``agents/stacked.py``), each seed with its own sampler, noise generator, evaluations and
checkpoint. A seed's checkpoint is exactly the file ``train`` writes for that seed (same format,
run id and RNG entries), so the unit of checkpointing and caching stays one seed: ``train`` can
continue a seed stopped here and ``train_seeds`` can take up seeds started alone. Continuing in
the same layout is bitwise exact on CPU with a fixed thread count; switching layout continues the
same run up to float rounding (fp32) — bf16 is a different computation altogether.

Checkpoints keep two generations: before a seed's file is replaced it is moved to ``<file>.prev``.
A kill between the seeds' writes leaves some seeds one evaluation ahead; the resume takes the
newest step every seed has, so the seeds always restart together from one consistent state. An
unreadable generation is set aside (``training.usable_checkpoints``) and the other one counts;
seeds left with no step in common are refused, unless ``restart_stale``: then every seed starts
from the beginning (the same result, a run being deterministic), with a warning.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import torch
from tqdm.auto import tqdm

from cabi_core.agents import Learner
from cabi_core.agents.bcq import BCQSeeds
from cabi_core.agents.iql import IQLSeeds
from cabi_core.agents.td3_bc import TD3BCSeeds
from cabi_core.checkpoint import previous_generation, save_checkpoint, seeded_rng_state
from cabi_core.faults import fault_point
from cabi_core.mixing import MixedSampler
from cabi_core.training import (CHECKPOINT_FORMAT, Evaluator, TrainConfig, TrainResult, derive_seed, run_id,
                                 usable_checkpoints)

log = logging.getLogger("cabi.seed_training")

# learner name → its stacked implementation
STACKED: dict[str, Callable[..., Any]] = {"td3_bc": TD3BCSeeds, "iql": IQLSeeds, "bcq": BCQSeeds}


# Learners whose stacked update beats their plain layout in fp32 too. BCQ's matmuls are already
# large (B·n candidate rows through 750-wide layers), and its fp32 stack measured 0.76-0.84x the
# plain layout (benchmarks/learner_throughput.py --learners bcq --obs-dim 39 --act-dim 28): only
# its bf16 stack is faster (1.7-1.9x).
FASTER_STACKED_IN_FP32 = frozenset({"td3_bc", "iql"})


def stackable(name: str) -> bool:
    return name in STACKED


def worth_stacking(name: str, precision: str) -> bool:
    """Whether training this learner's seeds stacked in ``precision`` is faster than alone."""
    return stackable(name) and (precision == "bf16" or name in FASTER_STACKED_IN_FP32)


def _load_common(paths: Sequence[Path], run_ids: Sequence[dict], restart_stale: bool) -> list[dict] | None:
    """Each seed's checkpoint at the newest step all seeds have (current or previous generation);
    None to start every seed from the beginning."""
    per_seed = [usable_checkpoints(path, run, restart_stale) for path, run in zip(paths, run_ids)]
    if not any(per_seed):
        return None
    common = set.intersection(*(set(f) for f in per_seed))
    if common:
        step = max(common)
        return [f[step] for f in per_seed]
    have = [sorted(f) for f in per_seed]
    if not restart_stale:
        raise ValueError(f"the seeds' checkpoints share no step ({have}); "
                         "remove them to restart, or train the seeds separately")
    log.warning("the checkpoints of seeds trained together share no step (%s, in %s): every seed starts "
                "from the beginning", have, paths[0].parent)
    return None


def _save(path: Path, state: dict) -> None:
    if path.exists():
        os.replace(path, previous_generation(path))
        fault_point("checkpoint")
    save_checkpoint(state, path)


def train_seeds(
    learners: Sequence[Learner],
    samplers: Sequence[MixedSampler],
    evaluator: Evaluator,
    configs: Sequence[TrainConfig],
    *,
    checkpoint_paths: Sequence[str | Path] | None = None,
    precision: str = "fp32",
    stop_after: int | None = None,
    progress: bool = True,
    run_infos: Sequence[Mapping[str, Any]] | None = None,
    on_eval: Callable[[int, dict[str, Any]], None] | None = None,
    restart_stale: bool = False,
) -> tuple[Any, list[TrainResult]]:
    """Run (or continue) S seeds to ``configs[i].steps`` updates; returns the stack and one
    :class:`TrainResult` per seed. ``learners`` are freshly built and prepared single learners
    (their weights are the initial ones unless a checkpoint is found); ``configs`` differ only in
    ``seed``. ``on_eval(i, record)`` is called after seed i's checkpoint at each evaluation.
    ``restart_stale``: checkpoints of another run, or seeds with no step in common, start every
    seed fresh (with a warning) instead of being refused."""
    n = len(learners)
    if not n or len(samplers) != n or len(configs) != n:
        raise ValueError("train_seeds needs one sampler and one config per learner")
    name = learners[0].name
    if name not in STACKED:
        raise ValueError(f"learner {name!r} has no stacked implementation (have {sorted(STACKED)})")
    shared = {k: v for k, v in configs[0].model_dump().items() if k != "seed"}
    if any({k: v for k, v in c.model_dump().items() if k != "seed"} != shared for c in configs):
        raise ValueError("seeds trained together must share every training setting but the seed")
    if len({c.seed for c in configs}) != n:
        raise ValueError("the seeds trained together must differ")
    c0 = configs[0]
    if (c0.batch_size, c0.eta) != (samplers[0].batch_size, samplers[0].eta):
        raise ValueError("sampler batch size / eta differ from the training config")

    paths = [Path(p) for p in checkpoint_paths] if checkpoint_paths is not None else None
    infos = list(run_infos) if run_infos is not None else [{}] * n
    run_ids = [run_id(c, info) for c, info in zip(configs, infos)]
    generators = [torch.Generator().manual_seed(derive_seed(c.seed, 0)) for c in configs]
    step, evals, resumed_from = 0, [[] for _ in range(n)], None
    states = _load_common(paths, run_ids, restart_stale) if paths is not None else None
    if states is not None:
        for learner, sampler, gen, state in zip(learners, samplers, generators, states):
            learner.load_state_dict(state["learner"])
            sampler.load_state_dict(state["sampler"])
            gen.set_state(state["rng"]["torch"])
        step = resumed_from = int(states[0]["step"])
        evals = [list(s["evals"]) for s in states]
    stack = STACKED[name](learners, generators, precision=precision)

    bar = tqdm(total=c0.steps, initial=step, disable=not progress, desc=f"{name} x{n}",
               mininterval=1.0, dynamic_ncols=True)
    metrics: dict[str, torch.Tensor] = {}
    try:
        while step < c0.steps:
            metrics = stack.update([s.sample() for s in samplers])
            fault_point("update")
            step += 1
            bar.update(1)
            if step % c0.eval_every == 0 or step == c0.steps:
                for i, config in enumerate(configs):
                    member = stack.member(i)
                    result = evaluator(member.act, derive_seed(config.seed, 1, step))
                    record = {"step": step, **result.to_dict(),
                              "train": {k: float(v[i]) for k, v in metrics.items()}}
                    evals[i].append(record)
                    if paths is not None:
                        _save(paths[i], {
                            "format": CHECKPOINT_FORMAT,
                            "run": run_ids[i],
                            "step": step,
                            "learner": member.state_dict(),
                            "sampler": samplers[i].state_dict(),
                            "rng": seeded_rng_state(derive_seed(config.seed, 0), generators[i].get_state()),
                            "evals": evals[i],
                        })
                    if on_eval is not None:
                        on_eval(i, record)
                scores = [e[-1]["score"] for e in evals]
                bar.set_postfix(score=f"{sum(scores) / n:.1f}")
                if stop_after is not None and step >= stop_after and step < c0.steps:
                    return stack, [TrainResult(step, False, e, resumed_from, c0.last_evals) for e in evals]
    finally:
        bar.close()
    return stack, [TrainResult(step, True, e, resumed_from, c0.last_evals) for e in evals]


def train_offline_seeds(
    base: str,
    real: Any,
    seeds: Sequence[int],
    *,
    env_factory: Any,
    train_config: TrainConfig,
    learner_config: Any = None,
    imagined: Any = None,
    episode_returns: Any = None,
    normalizer: Any = None,
    checkpoint_paths: Sequence[str | Path] | None = None,
    precision: str = "fp32",
    stop_after: int | None = None,
    progress: bool = True,
    run_infos: Sequence[Mapping[str, Any]] | None = None,
    on_eval: Callable[[int, dict[str, Any]], None] | None = None,
    restart_stale: bool = False,
) -> tuple[Any, list[TrainResult]]:
    """:func:`cabi_core.training.train_offline` for several seeds trained together: each seed is
    built exactly as its single-seed run would be (:func:`~cabi_core.training.build_run`).
    ``real``, ``imagined`` and ``episode_returns`` are each one value for all seeds or a list with
    one per seed (generated datasets; each grid cell's own imagined buffer)."""
    from cabi_core.training import build_run, make_evaluator

    configs = [train_config.model_copy(update={"seed": int(s)}) for s in seeds]

    def per_seed(value: Any) -> list[Any]:
        return list(value) if isinstance(value, (list, tuple)) else [value] * len(configs)

    runs = [build_run(base, r, im, c, learner_config, ret)
            for r, im, ret, c in zip(per_seed(real), per_seed(imagined), per_seed(episode_returns), configs)]
    return train_seeds([r[0] for r in runs], [r[1] for r in runs],
                       make_evaluator(env_factory, train_config.eval_episodes, normalizer), configs,
                       checkpoint_paths=checkpoint_paths, precision=precision, stop_after=stop_after,
                       progress=progress, run_infos=run_infos, on_eval=on_eval, restart_stale=restart_stale)
