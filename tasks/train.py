"""Prefect task: train one base learner on a registry dataset (optionally η-mixed with an
imagined buffer), evaluating and checkpointing as it goes. Thin: load → cabi_core → write.

A rerun with the same arguments resumes from ``<out>/checkpoint.pt`` (or, if the run finished,
replays nothing and returns the stored result after one checkpoint load).
"""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Any, Literal

from prefect import get_run_logger, task
from prefect.cache_policies import NONE
from pydantic import BaseModel, ConfigDict, Field

from cabi_core.agents import dataset_overrides, default_preset


def _logger():
    """The Prefect run logger inside a run; a plain logger when the task is called via ``.fn``."""
    try:
        return get_run_logger()
    except Exception:  # MissingContextError outside a flow/task run
        import logging

        return logging.getLogger("cabi.train")


def run_dir(out: str, name: str, base: str, preset: str, eta: float, imagined: str | None,
            steps: int, seed: int) -> Path:
    tag = f"{base}-{preset}-eta{eta:g}-{steps}"
    if imagined:
        tag += "-im" + hashlib.sha1(str(Path(imagined).resolve()).encode()).hexdigest()[:8]
    return Path(out) / name / tag / f"seed{seed}"


class TrainRequest(BaseModel):
    """One learner-alone run, validated at the edge (flows.train builds it from its arguments)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    task: str
    base: Literal["td3_bc", "bcq", "iql"]
    steps: int = Field(1_000_000, ge=1)
    eta: float | None = Field(None, gt=0, le=1, description="None: 1, or Table 7's with an imagined buffer")
    imagined: str | None = None
    preset: str | None = None
    learner_overrides: dict[str, Any] = Field(default_factory=dict)
    batch_size: int = Field(256, ge=1)
    eval_every: int = Field(5000, ge=1)
    eval_episodes: int = Field(10, ge=1)
    last_evals: int = Field(10, ge=1)
    out: str = "runs/train"
    dataset_dir: str | None = None
    dataset_file: str | None = None


@task(name="train-agent", cache_policy=NONE, persist_result=False)
def train_agent_task(request: TrainRequest | dict, seed: int, progress: bool = True) -> dict[str, Any]:
    from cabi_core.training import train_offline

    log = _logger()
    run = _RunSetup(TrainRequest.model_validate(request), seed)
    where = run.where(seed)
    run.log_start(log, [seed])
    learner, result = train_offline(
        run.r.base, run.data.transitions, env_factory=run.env_factory, train_config=run.config(seed),
        learner_config=run.learner_config, imagined=run.imagined, episode_returns=run.data.episode_returns,
        normalizer=run.spec.normalized_score, checkpoint_path=where / "checkpoint.pt",
        progress=progress, run_info=run.info,
    )
    return run.finish(log, seed, learner.config, result)


@task(name="train-agent-seeds", cache_policy=NONE, persist_result=False)
def train_seeds_task(request: TrainRequest | dict, seeds: list[int], precision: str = "auto",
                     progress: bool = True) -> list[dict[str, Any]]:
    """Several seeds of one learner trained together (one stacked computation); each seed's
    checkpoint, results.json and curve.csv land where its single-seed run would put them, so a
    single-seed rerun of any seed continues from it."""
    from cabi_core.hardware import choose_precision, detect
    from cabi_core.seed_training import train_offline_seeds

    log = _logger()
    run = _RunSetup(TrainRequest.model_validate(request), seeds[0])
    chosen = choose_precision(precision, guard_passed=False)  # the bf16 learner guard is pending
    real = [run.load(s).transitions for s in seeds] if run.data.source == "generated" else run.data.transitions
    run.log_start(log, list(seeds))
    log.info("stacked seeds %s in %s on %s", list(seeds), chosen, detect().summary())
    stack, results = train_offline_seeds(
        run.r.base, real, seeds, env_factory=run.env_factory, train_config=run.config(seeds[0]),
        learner_config=run.learner_config, imagined=run.imagined, episode_returns=run.data.episode_returns,
        normalizer=run.spec.normalized_score, checkpoint_paths=[run.where(s) / "checkpoint.pt" for s in seeds],
        precision=chosen, progress=progress, run_infos=[run.info] * len(seeds),
    )
    layout = {"layout": "stacked", "seeds_together": list(seeds), "precision": chosen,
              "hardware": detect().to_dict()}
    return [run.finish(log, s, stack.config, r, layout) for s, r in zip(seeds, results)]


class _RunSetup:
    """What a single-seed and a stacked-seed run share: the dataset, η, the learner config, the
    run directory per seed and the stored summary."""

    def __init__(self, request: TrainRequest, seed: int) -> None:
        # lazy: the data layer and envs are only needed here, not by cabi_core's training code
        from cabi_core.agents import resolve_config
        from cabi_core.datasets import load_dataset
        from cabi_core.envs import make_env
        from cabi_core.mixing import load_imagined

        r = self.r = request
        self.load = lambda s: load_dataset(r.task, dataset_dir=r.dataset_dir, file=r.dataset_file, seed=s)
        self.data = self.load(seed)
        self.spec = spec = self.data.spec
        self.eta = r.eta if r.eta is not None else (spec.real_ratio(r.base) if r.imagined else 1.0)
        self.preset = r.preset or default_preset(r.base, spec.domain)
        self.learner_config = resolve_config(
            r.base, self.preset, **{**dataset_overrides(r.base, self.preset, spec.name), **r.learner_overrides})
        self.imagined = load_imagined(r.imagined) if r.imagined else None
        self.env_factory = lambda: make_env(spec.name)
        self.info = {"dataset": spec.name, "source": self.data.source, "path": str(self.data.path),
                     "base": r.base, "preset": self.preset, "imagined": r.imagined,
                     "learner_overrides": dict(r.learner_overrides)}

    def config(self, seed: int):
        from cabi_core.training import TrainConfig

        r = self.r
        return TrainConfig(steps=r.steps, batch_size=r.batch_size, eta=self.eta, eval_every=r.eval_every,
                           eval_episodes=r.eval_episodes, last_evals=r.last_evals, seed=seed)

    def where(self, seed: int) -> Path:
        return run_dir(self.r.out, self.spec.name, self.r.base, self.preset, self.eta, self.r.imagined,
                       self.r.steps, seed)

    def log_start(self, log, seeds: list[int]) -> None:
        im = self.imagined
        log.info("training %s (%s) on %s: %d real%s transitions, eta=%g, %d steps, seeds %s → %s", self.r.base,
                 self.preset, self.spec.name, len(self.data.transitions),
                 f" + {len(im)} imagined" if im is not None else "", self.eta, self.r.steps, seeds,
                 self.where(seeds[0]).parent)

    def finish(self, log, seed: int, learner_config, result, extra: dict | None = None) -> dict[str, Any]:
        from cabi_core.training import save_results

        summary = {**self.info, "eta": self.eta, "seed": seed, "train_config": self.config(seed).model_dump(),
                   "learner_config": learner_config.model_dump(mode="json"), "out": str(self.where(seed)),
                   **(extra or {})}
        save_results(result, self.where(seed), summary)
        log.info("%s on %s seed %d: final score %.1f, mean of last %d evals %.1f", self.r.base, self.spec.name,
                 seed, result.final_score, min(self.r.last_evals, len(result.evals)), result.last_mean_score)
        return {**summary, "final_score": result.final_score, "last_mean_score": result.last_mean_score,
                "evals": len(result.evals), "resumed_from": result.resumed_from}
