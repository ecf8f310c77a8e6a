"""A training job: one base learner trained on offline data, for one seed or several seeds at once.

The job is handed down whole, so the two callers (a cell's train stage and a learner-alone run)
describe what they train in the same object and share one set-up path (:func:`build_run`) and one
entry per layout: :func:`train_offline` trains the job's one seed as a plain learner,
:func:`train_offline_seeds` trains all its seeds as one stacked computation. What every seed of a
job shares (the learner and its config, the environment, the normaliser, the device) is on
:class:`TrainingJob`; what each seed owns (its settings with the seed, its data, its checkpoint,
the run info its checkpoint is checked against) is a :class:`SeedRun`. A seed of a stack is built
exactly as the same seed alone, from its own :class:`SeedRun`, so a stacked seed and the seed
trained alone start from the same weights and data.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from cabi_core.agents import Learner, LearnerConfig, make_learner, resolve_config
from cabi_core.training.evaluation import EnvFactory, EvaluationResult, Normalizer, evaluate
from cabi_core.training.loop import Evaluator, TrainResult, derive_seed, train, train_seeds
from cabi_core.training.mixing import MixedSampler
from cabi_core.training.settings import TrainConfig, TrainSettings
from cabi_core.transitions import Transitions

# a preset's name, a mapping of fields, or a built config; None: the learner's default preset
LearnerChoice = str | Mapping[str, Any] | LearnerConfig | None


@dataclass(frozen=True)
class SeedRun:
    """One seed's own part of a job: its settings (with its seed), the real and imagined data it
    samples, the episode returns its preprocessing may scale by, where it checkpoints, and the
    JSON-able run info its checkpoint carries and is checked against."""

    config: TrainConfig
    real: Transitions
    imagined: Transitions | None = None
    episode_returns: np.ndarray | None = None
    checkpoint: Path | None = None
    info: Mapping[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class TrainingJob:
    """What is trained, for which seeds, and how. ``precision`` is a stack's (fp32 or bf16);
    ``restart_stale`` sets another run's checkpoint aside instead of refusing it (see
    :func:`cabi_core.training.loop.train`)."""

    base: str
    seeds: tuple[SeedRun, ...]
    env_factory: EnvFactory
    learner_config: LearnerChoice = None
    normalizer: Normalizer | None = None
    device: torch.device | None = None
    precision: str = "fp32"
    progress: bool = True
    restart_stale: bool = False

    def __post_init__(self) -> None:
        if not self.seeds:
            raise ValueError("a training job needs at least one seed")

    @classmethod
    def on_data(
        cls,
        base: str,
        real: Transitions | Sequence[Transitions],
        train: TrainSettings,
        seeds: Sequence[int] | None = None,
        *,
        imagined: Transitions | Sequence[Transitions | None] | None = None,
        episode_returns: np.ndarray | Sequence[np.ndarray] | None = None,
        checkpoints: Sequence[str | Path | None] | None = None,
        infos: Sequence[Mapping[str, Any]] | None = None,
        **shared: Any,
    ) -> TrainingJob:
        """A job from its parts: ``real``, ``imagined`` and ``episode_returns`` are each one value
        for every seed or a list or tuple with one per seed. ``seeds`` None: ``train``'s own seed
        (a :class:`TrainConfig`) or seed 0. ``shared``: the job's other fields."""
        if seeds is None:
            seeds = [train.seed if isinstance(train, TrainConfig) else 0]
        n = len(seeds)
        parts = zip(
            [train.for_seed(int(s)) for s in seeds],
            per_seed(real, n),
            per_seed(imagined, n),
            per_seed(episode_returns, n),
            per_seed(list(checkpoints) if checkpoints is not None else None, n),
            per_seed(list(infos) if infos is not None else {}, n),
            strict=True,
        )
        runs = tuple(
            SeedRun(c, r, im, ret, Path(p) if p is not None else None, dict(info)) for c, r, im, ret, p, info in parts
        )
        return cls(base=base, seeds=runs, **shared)

    @property
    def eval_episodes(self) -> int:
        return self.seeds[0].config.eval_episodes

    def checkpoints(self) -> list[Path] | None:
        """Every seed's checkpoint path, or None when the job keeps none."""
        paths = [s.checkpoint for s in self.seeds]
        if all(p is None for p in paths):
            return None
        if any(p is None for p in paths):
            raise ValueError("either every seed of a job keeps a checkpoint or none does")
        return [p for p in paths if p is not None]


def per_seed(value: Any, n: int) -> list[Any]:
    """One value for every seed, or already a list or tuple with one per seed."""
    if isinstance(value, (list, tuple)):
        if len(value) != n:
            raise ValueError(f"{len(value)} values given for {n} seeds")
        return list(value)
    return [value] * n


def build_run(job: TrainingJob, seed: SeedRun) -> tuple[Learner, MixedSampler]:
    """A seed's learner (initialised from its seed, preprocessing fitted on its real data) and its
    η-mixed sampler: the one recipe both layouts start from. Both are built on the CPU and then put
    on the job's device (default the CPU), so a seed starts from the same weights on every device."""
    device = job.device or torch.device("cpu")
    c = seed.config
    cfg = resolve_config(job.base, job.learner_config)
    if "max_steps" in type(cfg).model_fields:  # IQL's cosine schedule spans the run
        cfg = cfg.model_copy(update={"max_steps": c.steps})
    learner = make_learner(job.base, seed.real.obs_dim, seed.real.act_dim, cfg, seed=derive_seed(c.seed, 2))
    learner.prepare(seed.real, seed.episode_returns)
    learner.to(device)
    sampler = MixedSampler(
        seed.real, seed.imagined, eta=c.eta, batch_size=c.batch_size, seed=derive_seed(c.seed, 3), device=device
    )
    return learner, sampler


def make_evaluator(env_factory: EnvFactory, episodes: int, normalizer: Normalizer | None) -> Evaluator:
    def evaluator(policy: Callable[[np.ndarray], np.ndarray], eval_seed: int) -> EvaluationResult:
        return evaluate(policy, env_factory, episodes=episodes, seed=eval_seed, normalizer=normalizer)

    return evaluator


def train_offline(
    job: TrainingJob,
    *,
    on_eval: Callable[[dict[str, Any]], None] | None = None,
    stop_after: int | None = None,
) -> tuple[Learner, TrainResult]:
    """Train (or continue) the job's one seed as a plain learner on its η mix, with seeded
    evaluations. ``on_eval(record)`` follows each evaluation's checkpoint; ``stop_after`` returns
    after the first checkpoint at or beyond that step (a kill, for tests)."""
    if len(job.seeds) != 1:
        raise ValueError(f"train_offline trains one seed; this job has {len(job.seeds)} (train_offline_seeds)")
    seed = job.seeds[0]
    learner, sampler = build_run(job, seed)
    result = train(
        learner,
        sampler,
        make_evaluator(job.env_factory, job.eval_episodes, job.normalizer),
        seed.config,
        checkpoint_path=seed.checkpoint,
        stop_after=stop_after,
        progress=job.progress,
        run_info=seed.info,
        on_eval=on_eval,
        restart_stale=job.restart_stale,
    )
    return learner, result


def train_offline_seeds(
    job: TrainingJob,
    *,
    on_eval: Callable[[int, dict[str, Any]], None] | None = None,
    stop_after: int | None = None,
) -> tuple[Any, list[TrainResult]]:
    """Train (or continue) every seed of the job as one stacked computation; returns the stack and
    one result per seed, in order. ``on_eval(i, record)`` follows seed i's checkpoint."""
    runs = [build_run(job, seed) for seed in job.seeds]
    return train_seeds(
        [learner for learner, _ in runs],
        [sampler for _, sampler in runs],
        make_evaluator(job.env_factory, job.eval_episodes, job.normalizer),
        [seed.config for seed in job.seeds],
        checkpoint_paths=job.checkpoints(),
        precision=job.precision,
        stop_after=stop_after,
        progress=job.progress,
        run_infos=[seed.info for seed in job.seeds],
        on_eval=on_eval,
        restart_stale=job.restart_stale,
    )
