"""The training loop, for one learner or a stack of seeds: η-mixed updates, seeded evaluation
every M steps, a checkpoint per seed at every evaluation, and exact resume from the last one.

One run (learner × data × seed) is ``train(learner, sampler, evaluator, config, checkpoint_path)``;
``train_seeds`` runs S seeds of one learner as one stacked computation (``agents/stacked.py``),
each seed still its own run with its own sampler, noise generator, evaluations and checkpoint.
Both are the same loop (:func:`_loop`) over a :class:`_Trainee`: :class:`_Alone` (one learner
drawing its noise from the process-wide RNGs) or :class:`_Stacked` (one torch Generator per seed).

There is one checkpoint format: ``{format, run, step, learner, sampler, rng, evals}`` per seed,
``learner`` in the single learner's ``state_dict`` format and ``rng`` what the process-wide RNGs
hold for that seed, so either layout continues the other's checkpoint. Because the checkpoint
carries the learner's complete state, the sampler's Generator state and the RNG states, and
evaluation runs on its own forked RNG, a run killed at any moment and restarted ends with the same
weights and evaluations as an uninterrupted run (bitwise on CPU with a fixed torch thread count,
in the same layout; across layouts up to float rounding in fp32).

A stack keeps two generations: before a seed's file is replaced it is moved to ``<file>.prev``. A
kill between the seeds' writes leaves some seeds one evaluation ahead; the resume takes the newest
step every seed has. A checkpoint file that cannot be read is set aside with a warning naming it
and never blocks the run: it continues from the other generation or from the start, which gives
the same result. A readable checkpoint of another run is refused, unless ``restart_stale``: then it
is set aside too (and seeds left with no step in common start over). The cell's train stage asks
for that, since its checkpoint path belongs to one stage slot, where another run's file can only
be left over from inputs that have since been recomputed.

What a run trains on and how it is set up is a job (:mod:`cabi_core.training.job`), whose
``train_offline`` / ``train_offline_seeds`` build the learners and samplers and call this loop.
"""

from __future__ import annotations

import json
import logging
import os
import random
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm.auto import tqdm

from cabi_core.agents import STACKED, Learner
from cabi_core.storage.faults import fault_point
from cabi_core.training.checkpoint import (
    UnreadableCheckpoint,
    global_rng_state,
    load_checkpoint,
    previous_generation,
    save_checkpoint,
    seeded_rng_state,
    set_aside,
    set_global_rng_state,
)
from cabi_core.training.evaluation import EvaluationResult
from cabi_core.training.fitting import fitting_states
from cabi_core.training.mixing import MixedSampler
from cabi_core.training.settings import TrainConfig

log = logging.getLogger("cabi.training")

CHECKPOINT_FORMAT = 1

# evaluator(policy, eval_seed) → EvaluationResult
Evaluator = Callable[[Callable[[np.ndarray], np.ndarray], int], EvaluationResult]


@dataclass
class TrainResult:
    steps: int  # updates done so far
    completed: bool  # False when stopped early (stop_after)
    evals: list[dict[str, Any]] = field(default_factory=list)  # every evaluation, in order
    resumed_from: int | None = None  # step of the checkpoint this process started from
    last_evals: int = 10
    # wall seconds of training (updates and evaluations) over every process that trained this
    # run: the earlier ones up to the checkpoint the next continued from, so a price can be
    # checked against a run that was interrupted
    seconds: float = 0.0

    @property
    def final_score(self) -> float | None:
        return self.evals[-1]["score"] if self.evals else None

    @property
    def last_mean_score(self) -> float | None:
        if not self.evals:
            return None
        return float(np.mean([e["score"] for e in self.evals[-self.last_evals :]]))

    def to_dict(self) -> dict[str, Any]:
        return {
            "steps": self.steps,
            "completed": self.completed,
            "final_score": self.final_score,
            "last_mean_score": self.last_mean_score,
            "last_evals": self.last_evals,
            "resumed_from": self.resumed_from,
            "seconds": self.seconds,
            "evals": self.evals,
        }


def derive_seed(*parts: int) -> int:
    """A 32-bit seed from integer parts (e.g. run seed and step), independent across parts."""
    return int(np.random.SeedSequence([int(p) for p in parts]).generate_state(1, dtype=np.uint32)[0])


def run_id(config: TrainConfig, run_info: Mapping[str, Any] | None) -> dict[str, Any]:
    """What a checkpoint must match to be continued: the loop's settings, the seed and the run's
    info. Both layouts (single, stacked seeds) write and check this same id."""
    return {"train": config.run_fields(), "info": dict(run_info or {})}


class CheckpointMismatch(ValueError):
    """A readable checkpoint this run must not continue: another run's, or of an unknown format."""


def load_run_checkpoint(path: Path, run: dict[str, Any]) -> dict[str, Any]:
    """A checkpoint of this run: :class:`~cabi_core.training.checkpoint.UnreadableCheckpoint` if the file
    does not load, :class:`CheckpointMismatch` if its format is unknown or it is another run's."""
    state = load_checkpoint(path)
    if state.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointMismatch(f"{path}: unknown checkpoint format {state.get('format')!r}")
    if state.get("run") != run:
        raise CheckpointMismatch(f"{path} belongs to another run:\n  {state.get('run')}\n  vs {run}")
    return state


def usable_checkpoints(path: Path, run: dict[str, Any], restart_stale: bool = False) -> dict[int, dict[str, Any]]:
    """This run's checkpoints at ``path`` and its previous generation, by step.

    An unreadable file is set aside (``<file>.unreadable``, warning) and skipped; another run's
    is set aside as ``<file>.stale`` if ``restart_stale``, else refused (CheckpointMismatch).
    """
    found: dict[int, dict[str, Any]] = {}
    for candidate in (path, previous_generation(path)):
        if not candidate.exists():
            continue
        try:
            state = load_run_checkpoint(candidate, run)
        except UnreadableCheckpoint as err:
            set_aside(
                candidate,
                "unreadable",
                str(err),
                "training goes on from the other generation if it is usable, else from step 0",
            )
            continue
        except CheckpointMismatch as err:
            if not restart_stale:
                raise
            set_aside(candidate, "stale", f"checkpoint {str(err).splitlines()[0].rstrip(':')}")
            continue
        found[int(state["step"])] = state
    return found


def load_common(paths: Sequence[Path], run_ids: Sequence[dict], restart_stale: bool) -> list[dict] | None:
    """Each seed's checkpoint at the newest step all seeds have (current or previous generation);
    None to start every seed from the beginning. One seed: its newest checkpoint."""
    per_seed = [usable_checkpoints(path, run, restart_stale) for path, run in zip(paths, run_ids, strict=False)]
    if not any(per_seed):
        return None
    common = set.intersection(*(set(f) for f in per_seed))
    if common:
        step = max(common)
        return [f[step] for f in per_seed]
    have = [sorted(f) for f in per_seed]
    if not restart_stale:
        raise ValueError(
            f"the seeds' checkpoints share no step ({have}); remove them to restart, or train the seeds separately"
        )
    log.warning(
        "the checkpoints of seeds trained together share no step (%s, in %s): every seed starts from the beginning",
        have,
        paths[0].parent,
    )
    return None


def seed_everything(seed: int) -> None:
    torch.manual_seed(seed)
    random.seed(seed)
    np.random.seed(seed % 2**32)


class _Trainee:
    """What the loop trains: one learner or a stack of seeds, seen as S ≥ 1 seeds."""

    name: str
    keep_previous: bool  # rotate each checkpoint to ``<file>.prev`` before replacing it
    learners: list[Learner]  # before start: what each seed's checkpoint is loaded into

    def start(self, states: list[dict] | None) -> None:
        """Load each seed's checkpointed learner and RNG state, or seed a fresh start."""
        raise NotImplementedError

    def update(self, batches: list[Any]) -> dict[str, torch.Tensor]:
        """One update of every seed; metrics as per-seed tensors of shape (S,)."""
        raise NotImplementedError

    def member(self, i: int) -> Learner:
        """Seed i as a single learner (to evaluate and checkpoint)."""
        raise NotImplementedError

    def rng_state(self, i: int) -> dict[str, Any]:
        """Seed i's RNG entry of the checkpoint."""
        raise NotImplementedError

    @property
    def trained(self) -> Any:
        """What the caller gets back: the learner, or the stack."""
        raise NotImplementedError


class _Alone(_Trainee):
    """One learner drawing its noise from the process-wide RNGs (seeded from the run's seed)."""

    keep_previous = False

    def __init__(self, learner: Learner, config: TrainConfig) -> None:
        self.learner, self.config, self.name = learner, config, learner.name
        self.learners = [learner]

    def start(self, states: list[dict] | None) -> None:
        if states:
            self.learner.load_state_dict(states[0]["learner"])
            set_global_rng_state(states[0]["rng"])
        else:
            seed_everything(derive_seed(self.config.seed, 0))

    def update(self, batches: list[Any]) -> dict[str, torch.Tensor]:
        return {k: v[None] for k, v in self.learner.update(batches[0]).items()}

    def member(self, i: int) -> Learner:
        return self.learner

    def rng_state(self, i: int) -> dict[str, Any]:
        return global_rng_state()

    @property
    def trained(self) -> Learner:
        return self.learner


class _Stacked(_Trainee):
    """Seeds as one stacked computation, each drawing its noise from its own torch Generator; its
    checkpointed RNG state is the one a single-seed run would hold (``seeded_rng_state``)."""

    keep_previous = True

    def __init__(self, learners: Sequence[Learner], configs: Sequence[TrainConfig], precision: str) -> None:
        self.name = learners[0].name
        if self.name not in STACKED:
            raise ValueError(f"learner {self.name!r} has no stacked implementation (have {sorted(STACKED)})")
        self.learners, self.configs, self.precision = list(learners), list(configs), precision
        self.generators = [torch.Generator().manual_seed(derive_seed(c.seed, 0)) for c in configs]
        self.stack: Any = None

    def start(self, states: list[dict] | None) -> None:
        for learner, gen, state in zip(self.learners, self.generators, states or [], strict=False):
            learner.load_state_dict(state["learner"])
            gen.set_state(state["rng"]["torch"])
        self.stack = STACKED[self.name](self.learners, self.generators, precision=self.precision)

    def update(self, batches: list[Any]) -> dict[str, torch.Tensor]:
        return self.stack.update(batches)

    def member(self, i: int) -> Learner:
        return self.stack.member(i)

    def rng_state(self, i: int) -> dict[str, Any]:
        return seeded_rng_state(derive_seed(self.configs[i].seed, 0), self.generators[i].get_state())

    @property
    def trained(self) -> Any:
        return self.stack


def _check(samplers: Sequence[MixedSampler], configs: Sequence[TrainConfig], n: int) -> None:
    if not n or len(samplers) != n or len(configs) != n:
        raise ValueError("training needs one sampler and one config per learner")
    if any(c.shared() != configs[0].shared() for c in configs):
        raise ValueError("seeds trained together must share every training setting but the seed")
    if len({c.seed for c in configs}) != n:
        raise ValueError("the seeds trained together must differ")
    if (configs[0].batch_size, configs[0].eta) != (samplers[0].batch_size, samplers[0].eta):
        raise ValueError("sampler batch size / eta differ from the training config")


def _save(path: Path, state: dict, keep_previous: bool) -> None:
    if keep_previous and path.exists():
        os.replace(path, previous_generation(path))
        fault_point("checkpoint")
    save_checkpoint(state, path)


def _loop(
    trainee: _Trainee,
    samplers: Sequence[MixedSampler],
    evaluator: Evaluator,
    configs: Sequence[TrainConfig],
    paths: Sequence[Path] | None,
    infos: Sequence[Mapping[str, Any]],
    stop_after: int | None,
    progress: bool,
    on_eval: Callable[[int, dict[str, Any]], None] | None,
    restart_stale: bool,
) -> list[TrainResult]:
    """Run (or continue) every seed to ``configs[0].steps`` updates; one TrainResult per seed."""
    n, c0 = len(configs), configs[0]
    run_ids = [run_id(c, info) for c, info in zip(configs, infos, strict=False)]
    states = None
    if paths is not None:
        states = fitting_states(load_common(paths, run_ids, restart_stale), trainee.learners, paths)
    evals: list[list[dict[str, Any]]] = [[] for _ in range(n)]
    step, resumed_from, before = 0, None, 0.0
    if states is not None:
        for sampler, state in zip(samplers, states, strict=False):
            sampler.load_state_dict(state["sampler"])
        step = resumed_from = int(states[0]["step"])
        evals = [list(s["evals"]) for s in states]
        before = float(states[0].get("seconds", 0.0))  # absent from checkpoints that predate it
    trainee.start(states)
    started = time.perf_counter()

    def seconds() -> float:
        return before + time.perf_counter() - started

    def results(completed: bool) -> list[TrainResult]:
        return [TrainResult(step, completed, e, resumed_from, c0.last_evals, seconds()) for e in evals]

    bar = tqdm(
        total=c0.steps,
        initial=step,
        disable=not progress,
        mininterval=1.0,
        dynamic_ncols=True,
        desc=trainee.name if n == 1 else f"{trainee.name} x{n}",
    )
    try:
        while step < c0.steps:
            metrics = trainee.update([s.sample() for s in samplers])
            fault_point("update")
            step += 1
            bar.update(1)
            if step % c0.eval_every == 0 or step == c0.steps:
                for i, config in enumerate(configs):
                    member = trainee.member(i)
                    result = evaluator(member.act, derive_seed(config.seed, 1, step))
                    record = {"step": step, **result.to_dict(), "train": {k: float(v[i]) for k, v in metrics.items()}}
                    evals[i].append(record)
                    if paths is not None:
                        _save(
                            paths[i],
                            {
                                "format": CHECKPOINT_FORMAT,
                                "run": run_ids[i],
                                "step": step,
                                "learner": member.state_dict(),
                                "sampler": samplers[i].state_dict(),
                                "rng": trainee.rng_state(i),
                                "evals": evals[i],
                                "seconds": seconds(),
                            },
                            trainee.keep_previous,
                        )
                    if on_eval is not None:
                        on_eval(i, record)
                bar.set_postfix(score=f"{sum(e[-1]['score'] for e in evals) / n:.1f}")
                if stop_after is not None and step >= stop_after and step < c0.steps:
                    return results(False)
    finally:
        bar.close()
    return results(True)


def train(
    learner: Learner,
    sampler: MixedSampler,
    evaluator: Evaluator,
    config: TrainConfig,
    *,
    checkpoint_path: str | Path | None = None,
    stop_after: int | None = None,
    progress: bool = True,
    run_info: Mapping[str, Any] | None = None,
    on_eval: Callable[[dict[str, Any]], None] | None = None,
    restart_stale: bool = False,
) -> TrainResult:
    """Run (or continue) one training run to ``config.steps`` updates.

    ``stop_after``: return after the first checkpoint at or beyond that step (simulates a kill).
    ``run_info``: JSON-able description stored in (and checked against) the checkpoint.
    ``restart_stale``: set another run's checkpoint aside and start fresh instead of refusing it.
    ``on_eval``: called with each evaluation record after its checkpoint is written (progress
    reporting; it must not touch the learner or any RNG).
    """
    _check([sampler], [config], 1)
    paths = [Path(checkpoint_path)] if checkpoint_path is not None else None
    report = (lambda i, record: on_eval(record)) if on_eval is not None else None
    return _loop(
        _Alone(learner, config),
        [sampler],
        evaluator,
        [config],
        paths,
        [run_info or {}],
        stop_after,
        progress,
        report,
        restart_stale,
    )[0]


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
    """Run (or continue) S seeds stacked to ``configs[i].steps`` updates; returns the stack and one
    :class:`TrainResult` per seed. ``learners`` are freshly built and prepared single learners
    (their weights are the initial ones unless a checkpoint is found); ``configs`` differ only in
    ``seed``. ``on_eval(i, record)`` is called after seed i's checkpoint at each evaluation."""
    if not learners:
        raise ValueError("train_seeds needs at least one learner")
    trainee = _Stacked(learners, configs, precision)
    _check(samplers, configs, len(learners))
    paths = [Path(p) for p in checkpoint_paths] if checkpoint_paths is not None else None
    infos = list(run_infos) if run_infos is not None else [{}] * len(learners)
    results = _loop(trainee, samplers, evaluator, configs, paths, infos, stop_after, progress, on_eval, restart_stale)
    return trainee.trained, results


def save_results(result: TrainResult, out_dir: str | Path, extra: Mapping[str, Any] | None = None) -> Path:
    """Write ``results.json`` (summary, every evaluation) and ``curve.csv`` (step, score,
    mean_return) into ``out_dir``; returns the JSON path."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    payload = {**dict(extra or {}), **result.to_dict()}
    tmp = out / ".results.json.tmp"
    tmp.write_text(json.dumps(payload, indent=2, default=str))
    tmp.replace(out / "results.json")
    lines = ["step,score,mean_return,std_return"]
    lines += [f"{e['step']},{e['score']:.6g},{e['mean_return']:.6g},{e['std_return']:.6g}" for e in result.evals]
    (out / "curve.csv").write_text("\n".join(lines) + "\n")
    return out / "results.json"
