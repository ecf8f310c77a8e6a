"""The training loop: η-mixed updates, seeded evaluation every M steps, a checkpoint at every
evaluation, and exact resume from the last checkpoint.

One run (learner × data × seed) is ``train(learner, sampler, evaluator, config, checkpoint_path)``.
If ``checkpoint_path`` (or its previous generation, which the stacked-seed loop keeps) holds a
checkpoint of the same run, training continues from the newest; because
the checkpoint carries the learner's complete state (networks, targets, optimisers, schedules,
update counter), the sampler's Generator state and every process-wide RNG state, and evaluation
runs on its own forked RNG, a run killed at any moment and restarted ends with the same weights
and evaluations as an uninterrupted run (bitwise on CPU with a fixed torch thread count).

A checkpoint file that cannot be read is set aside with a warning naming it and never blocks the
run: it continues from the other generation or from the start, which gives the same result. A
readable checkpoint of another run is refused, unless ``restart_stale``: then it is set aside
too. The cell's train stage asks for that, since its checkpoint path belongs to one stage slot,
where another run's file can only be left over from inputs that have since been recomputed.

``train_offline`` is the convenience entry point used by the flow: real (+ imagined) data, an
environment factory and a normaliser in, a :class:`TrainResult` out.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict
from tqdm.auto import tqdm

from cabi_core.agents import Learner, LearnerConfig, make_learner
from cabi_core.checkpoint import (UnreadableCheckpoint, global_rng_state, load_checkpoint, previous_generation,
                                  save_checkpoint, set_aside, set_global_rng_state)
from cabi_core.faults import fault_point
from cabi_core.evaluation import EnvFactory, EvaluationResult, Normalizer, evaluate
from cabi_core.mixing import MixedSampler
from cabi_core.transitions import Transitions

CHECKPOINT_FORMAT = 1

# evaluator(policy, eval_seed) → EvaluationResult
Evaluator = Callable[[Callable[[np.ndarray], np.ndarray], int], EvaluationResult]


class TrainConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    steps: int = 1_000_000
    batch_size: int = 256
    eta: float = 1.0
    eval_every: int = 5000
    eval_episodes: int = 10
    last_evals: int = 10  # the result's "mean of the last few evaluations"
    seed: int = 0


@dataclass
class TrainResult:
    steps: int  # updates done so far
    completed: bool  # False when stopped early (stop_after)
    evals: list[dict[str, Any]] = field(default_factory=list)  # every evaluation, in order
    resumed_from: int | None = None  # step of the checkpoint this process started from
    last_evals: int = 10

    @property
    def final_score(self) -> float | None:
        return self.evals[-1]["score"] if self.evals else None

    @property
    def last_mean_score(self) -> float | None:
        if not self.evals:
            return None
        return float(np.mean([e["score"] for e in self.evals[-self.last_evals:]]))

    def to_dict(self) -> dict[str, Any]:
        return {
            "steps": self.steps,
            "completed": self.completed,
            "final_score": self.final_score,
            "last_mean_score": self.last_mean_score,
            "last_evals": self.last_evals,
            "resumed_from": self.resumed_from,
            "evals": self.evals,
        }


def derive_seed(*parts: int) -> int:
    """A 32-bit seed from integer parts (e.g. run seed and step), independent across parts."""
    return int(np.random.SeedSequence([int(p) for p in parts]).generate_state(1, dtype=np.uint32)[0])


def run_id(config: TrainConfig, run_info: Mapping[str, Any] | None) -> dict[str, Any]:
    """What a checkpoint must match to be continued: the training config and the run's info.
    Both layouts (single, stacked seeds) write and check this same id."""
    return {"train": config.model_dump(mode="json"), "info": dict(run_info or {})}


class CheckpointMismatch(ValueError):
    """A readable checkpoint this run must not continue: another run's, or of an unknown format."""


def load_run_checkpoint(path: Path, run: dict[str, Any]) -> dict[str, Any]:
    """A checkpoint of this run: :class:`~cabi_core.checkpoint.UnreadableCheckpoint` if the file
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
            set_aside(candidate, "unreadable", f"checkpoint {err}")
            continue
        except CheckpointMismatch as err:
            if not restart_stale:
                raise
            set_aside(candidate, "stale", f"checkpoint {str(err).splitlines()[0].rstrip(':')}")
            continue
        found[int(state["step"])] = state
    return found


def seed_everything(seed: int) -> None:
    import random

    torch.manual_seed(seed)
    random.seed(seed)
    np.random.seed(seed % 2**32)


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
    """Run (or continue) a training run to ``config.steps`` updates.

    ``stop_after``: return after the first checkpoint at or beyond that step (simulates a kill).
    ``run_info``: JSON-able description stored in (and checked against) the checkpoint.
    ``restart_stale``: set another run's checkpoint aside and start fresh instead of refusing it.
    ``on_eval``: called with each evaluation record after its checkpoint is written (progress
    reporting; it must not touch the learner or any RNG).
    """
    if (config.batch_size, config.eta) != (sampler.batch_size, sampler.eta):
        raise ValueError("sampler batch size / eta differ from the training config")
    ckpt = Path(checkpoint_path) if checkpoint_path is not None else None
    run = run_id(config, run_info)
    step, evals, resumed_from = 0, [], None
    found = usable_checkpoints(ckpt, run, restart_stale) if ckpt is not None else {}
    if found:
        state = found[max(found)]
        learner.load_state_dict(state["learner"])
        sampler.load_state_dict(state["sampler"])
        set_global_rng_state(state["rng"])
        step, evals, resumed_from = int(state["step"]), list(state["evals"]), int(state["step"])
    else:
        seed_everything(derive_seed(config.seed, 0))

    bar = tqdm(total=config.steps, initial=step, disable=not progress, desc=learner.name,
               mininterval=1.0, dynamic_ncols=True)
    if evals:
        bar.set_postfix(score=f"{evals[-1]['score']:.1f}", refresh=False)
    metrics: dict[str, torch.Tensor] = {}
    try:
        while step < config.steps:
            metrics = learner.update(sampler.sample())
            fault_point("update")
            step += 1
            bar.update(1)
            if step % config.eval_every == 0 or step == config.steps:
                result = evaluator(learner.act, derive_seed(config.seed, 1, step))
                record = {"step": step, **result.to_dict(),
                          "train": {k: float(v) for k, v in metrics.items()}}
                evals.append(record)
                bar.set_postfix(score=f"{record['score']:.1f}")
                if ckpt is not None:
                    save_checkpoint(
                        {
                            "format": CHECKPOINT_FORMAT,
                            "run": run,
                            "step": step,
                            "learner": learner.state_dict(),
                            "sampler": sampler.state_dict(),
                            "rng": global_rng_state(),
                            "evals": evals,
                        },
                        ckpt,
                    )
                if on_eval is not None:
                    on_eval(record)
                if stop_after is not None and step >= stop_after and step < config.steps:
                    return TrainResult(step, False, evals, resumed_from, config.last_evals)
    finally:
        bar.close()
    return TrainResult(step, True, evals, resumed_from, config.last_evals)


def build_run(
    base: str,
    real: Transitions,
    imagined: Transitions | None,
    train_config: TrainConfig,
    learner_config: str | Mapping[str, Any] | LearnerConfig | None = None,
    episode_returns: np.ndarray | None = None,
) -> tuple[Learner, MixedSampler]:
    """A run's learner (initialised from its seed, preprocessing fitted on the real data) and
    its η-mixed sampler: the one recipe both the single and the stacked-seed layout start from."""
    from cabi_core.agents import resolve_config

    cfg = resolve_config(base, learner_config)
    if "max_steps" in type(cfg).model_fields:
        cfg = cfg.model_copy(update={"max_steps": train_config.steps})
    c = train_config
    learner = make_learner(base, real.obs_dim, real.act_dim, cfg, seed=derive_seed(c.seed, 2))
    learner.prepare(real, episode_returns)
    sampler = MixedSampler(real, imagined, eta=c.eta, batch_size=c.batch_size, seed=derive_seed(c.seed, 3))
    return learner, sampler


def make_evaluator(env_factory: EnvFactory, episodes: int, normalizer: Normalizer | None) -> Evaluator:
    def evaluator(policy, eval_seed: int) -> EvaluationResult:
        return evaluate(policy, env_factory, episodes=episodes, seed=eval_seed, normalizer=normalizer)

    return evaluator


def train_offline(
    base: str,
    real: Transitions,
    *,
    env_factory: EnvFactory,
    train_config: TrainConfig,
    learner_config: str | Mapping[str, Any] | LearnerConfig | None = None,
    imagined: Transitions | None = None,
    episode_returns: np.ndarray | None = None,
    normalizer: Normalizer | None = None,
    checkpoint_path: str | Path | None = None,
    stop_after: int | None = None,
    progress: bool = True,
    run_info: Mapping[str, Any] | None = None,
    on_eval: Callable[[dict[str, Any]], None] | None = None,
    restart_stale: bool = False,
) -> tuple[Learner, TrainResult]:
    """Build the learner (IQL's cosine schedule set to the run's length), fit its preprocessing
    on the real data, and train it on the η mix with seeded evaluations."""
    learner, sampler = build_run(base, real, imagined, train_config, learner_config, episode_returns)
    evaluator = make_evaluator(env_factory, train_config.eval_episodes, normalizer)
    result = train(learner, sampler, evaluator, train_config, checkpoint_path=checkpoint_path,
                   stop_after=stop_after, progress=progress, run_info=run_info, on_eval=on_eval,
                   restart_stale=restart_stale)
    return learner, result


def save_results(result: TrainResult, out_dir: str | Path, extra: Mapping[str, Any] | None = None) -> Path:
    """Write ``results.json`` (summary, every evaluation) and ``curve.csv`` (step, score,
    mean_return) into ``out_dir``; returns the JSON path."""
    import json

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
