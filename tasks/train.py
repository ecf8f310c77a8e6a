"""Prefect task: train one base learner on a registry dataset (optionally η-mixed with an
imagined buffer), evaluating and checkpointing as it goes. Thin: load → cabi_core → write.

A rerun with the same arguments resumes from ``<out>/checkpoint.pt`` (or, if the run finished,
replays nothing and returns the stored result after one checkpoint load).
"""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Any

from prefect import get_run_logger, task
from prefect.cache_policies import NONE


def _logger():
    """The Prefect run logger inside a run; a plain logger when the task is called via ``.fn``."""
    try:
        return get_run_logger()
    except Exception:  # MissingContextError outside a flow/task run
        import logging

        return logging.getLogger("cabi.train")


def default_preset(base: str, domain: str) -> str:
    from cabi_core.agents import DEFAULT_PRESET

    if base == "iql":
        return "adroit" if domain == "adroit" else "mujoco"
    return DEFAULT_PRESET[base]


def run_dir(out: str, name: str, base: str, preset: str, eta: float, imagined: str | None,
            steps: int, seed: int) -> Path:
    tag = f"{base}-{preset}-eta{eta:g}-{steps}"
    if imagined:
        tag += "-im" + hashlib.sha1(str(Path(imagined).resolve()).encode()).hexdigest()[:8]
    return Path(out) / name / tag / f"seed{seed}"


@task(name="train-agent", cache_policy=NONE, persist_result=False)
def train_agent_task(
    task_name: str,
    base: str,
    *,
    seed: int,
    steps: int = 1_000_000,
    eta: float | None = None,
    imagined: str | None = None,
    preset: str | None = None,
    learner_overrides: dict[str, Any] | None = None,
    batch_size: int = 256,
    eval_every: int = 5000,
    eval_episodes: int = 10,
    last_evals: int = 10,
    out: str = "runs/train",
    dataset_dir: str | None = None,
    dataset_file: str | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    from cabi_core.training import train_offline

    log = _logger()
    run = _RunSetup(task_name, base, seed, steps, eta, imagined, preset, learner_overrides, batch_size,
                    eval_every, eval_episodes, last_evals, out, dataset_dir, dataset_file)
    where = run.where(seed)
    run.log_start(log, [seed])
    learner, result = train_offline(
        base, run.data.transitions, env_factory=run.env_factory, train_config=run.config(seed),
        learner_config=run.learner_config, imagined=run.imagined, episode_returns=run.data.episode_returns,
        normalizer=run.spec.normalized_score, checkpoint_path=where / "checkpoint.pt",
        progress=progress, run_info=run.info,
    )
    return run.finish(log, seed, learner.config, result)


class _RunSetup:
    """What a single-seed and a stacked-seed training task share: the dataset, η, the learner
    config, the run directory per seed and the stored summary."""

    def __init__(self, task_name, base, seed, steps, eta, imagined, preset, learner_overrides, batch_size,
                 eval_every, eval_episodes, last_evals, out, dataset_dir, dataset_file) -> None:
        # lazy: the data layer and envs are only needed here, not by cabi_core's training code
        from cabi_core.agents import resolve_config
        from cabi_core.datasets import load_dataset
        from cabi_core.envs import make_env
        from cabi_core.mixing import load_imagined
        from cabi_core.training import TrainConfig

        self.load = lambda s: load_dataset(task_name, dataset_dir=dataset_dir, file=dataset_file, seed=s)
        self.data = self.load(seed)
        self.spec = spec = self.data.spec
        self.eta = eta if eta is not None else (spec.real_ratio(base) if imagined else 1.0)
        self.base, self.steps, self.out, self.imagined_path = base, steps, out, imagined
        self.preset = preset or default_preset(base, spec.domain)
        self.learner_config = resolve_config(base, self.preset, **(learner_overrides or {}))
        self.imagined = load_imagined(imagined) if imagined else None
        self.config = lambda s: TrainConfig(steps=steps, batch_size=batch_size, eta=self.eta, eval_every=eval_every,
                                            eval_episodes=eval_episodes, last_evals=last_evals, seed=s)
        self.env_factory = lambda: make_env(spec.name)
        self.last_evals = last_evals
        self.info = {"dataset": spec.name, "source": self.data.source, "path": str(self.data.path), "base": base,
                     "preset": self.preset, "imagined": imagined, "learner_overrides": learner_overrides or {}}

    def where(self, seed: int) -> Path:
        return run_dir(self.out, self.spec.name, self.base, self.preset, self.eta, self.imagined_path,
                       self.steps, seed)

    def log_start(self, log, seeds: list[int]) -> None:
        im = self.imagined
        log.info("training %s (%s) on %s: %d real%s transitions, eta=%g, %d steps, seeds %s → %s", self.base,
                 self.preset, self.spec.name, len(self.data.transitions),
                 f" + {len(im)} imagined" if im is not None else "", self.eta, self.steps, seeds,
                 self.where(seeds[0]).parent)

    def finish(self, log, seed: int, learner_config, result, extra: dict | None = None) -> dict[str, Any]:
        from cabi_core.training import save_results

        summary = {**self.info, "eta": self.eta, "seed": seed, "train_config": self.config(seed).model_dump(),
                   "learner_config": learner_config.model_dump(mode="json"), "out": str(self.where(seed)),
                   **(extra or {})}
        save_results(result, self.where(seed), summary)
        log.info("%s on %s seed %d: final score %.1f, mean of last %d evals %.1f", self.base, self.spec.name,
                 seed, result.final_score, min(self.last_evals, len(result.evals)), result.last_mean_score)
        return {**summary, "final_score": result.final_score, "last_mean_score": result.last_mean_score,
                "evals": len(result.evals), "resumed_from": result.resumed_from}


@task(name="train-agent-seeds", cache_policy=NONE, persist_result=False)
def train_seeds_task(
    task_name: str,
    base: str,
    *,
    seeds: list[int],
    steps: int = 1_000_000,
    eta: float | None = None,
    imagined: str | None = None,
    preset: str | None = None,
    learner_overrides: dict[str, Any] | None = None,
    precision: str = "auto",
    batch_size: int = 256,
    eval_every: int = 5000,
    eval_episodes: int = 10,
    last_evals: int = 10,
    out: str = "runs/train",
    dataset_dir: str | None = None,
    dataset_file: str | None = None,
    progress: bool = True,
) -> list[dict[str, Any]]:
    """Several seeds of one learner trained together (one stacked computation); each seed's
    checkpoint, results.json and curve.csv land where its single-seed run would put them, so a
    single-seed rerun of any seed continues from it."""
    from cabi_core.hardware import choose_precision, detect
    from cabi_core.seed_training import train_offline_seeds

    log = _logger()
    run = _RunSetup(task_name, base, seeds[0], steps, eta, imagined, preset, learner_overrides, batch_size,
                    eval_every, eval_episodes, last_evals, out, dataset_dir, dataset_file)
    chosen = choose_precision(precision, guard_passed=False)  # the bf16 learner guard is pending
    real = [run.load(s).transitions for s in seeds] if run.data.source == "generated" else run.data.transitions
    run.log_start(log, list(seeds))
    log.info("stacked seeds %s in %s on %s", list(seeds), chosen, detect().summary())
    stack, results = train_offline_seeds(
        base, real, seeds, env_factory=run.env_factory, train_config=run.config(seeds[0]),
        learner_config=run.learner_config, imagined=run.imagined, episode_returns=run.data.episode_returns,
        normalizer=run.spec.normalized_score, checkpoint_paths=[run.where(s) / "checkpoint.pt" for s in seeds],
        precision=chosen, progress=progress, run_infos=[run.info] * len(seeds),
    )
    layout = {"layout": "stacked", "seeds_together": list(seeds), "precision": chosen,
              "hardware": detect().to_dict()}
    return [run.finish(log, s, stack.config, r, layout) for s, r in zip(seeds, results)]
