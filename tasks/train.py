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
    # lazy: the data layer and envs are only needed here, not by cabi_core's training code
    from cabi_core.agents import resolve_config
    from cabi_core.datasets import load_dataset
    from cabi_core.envs import make_env
    from cabi_core.mixing import load_imagined
    from cabi_core.training import TrainConfig, save_results, train_offline

    log = _logger()
    ds = load_dataset(task_name, dataset_dir=dataset_dir, file=dataset_file, seed=seed)
    spec = ds.spec
    if eta is None:
        eta = spec.real_ratio(base) if imagined else 1.0
    preset = preset or default_preset(base, spec.domain)
    learner_config = resolve_config(base, preset, **(learner_overrides or {}))
    im = load_imagined(imagined) if imagined else None
    cfg = TrainConfig(steps=steps, batch_size=batch_size, eta=eta, eval_every=eval_every,
                      eval_episodes=eval_episodes, last_evals=last_evals, seed=seed)
    where = run_dir(out, spec.name, base, preset, eta, imagined, steps, seed)
    info = {"dataset": spec.name, "source": ds.source, "path": str(ds.path), "base": base,
            "preset": preset, "imagined": imagined, "learner_overrides": learner_overrides or {}}
    log.info("training %s (%s) on %s: %d real%s transitions, eta=%g, %d steps → %s", base, preset,
             spec.name, len(ds.transitions), f" + {len(im)} imagined" if im is not None else "",
             eta, steps, where)
    learner, result = train_offline(
        base, ds.transitions, env_factory=lambda: make_env(spec.name), train_config=cfg,
        learner_config=learner_config, imagined=im, episode_returns=ds.episode_returns,
        normalizer=spec.normalized_score, checkpoint_path=where / "checkpoint.pt",
        progress=progress, run_info=info,
    )
    summary = {**info, "eta": eta, "seed": seed, "train_config": cfg.model_dump(),
               "learner_config": learner.config.model_dump(mode="json"), "out": str(where)}
    save_results(result, where, summary)
    log.info("%s on %s seed %d: final score %.1f, mean of last %d evals %.1f", base, spec.name, seed,
             result.final_score, min(last_evals, len(result.evals)), result.last_mean_score)
    return {**summary, "final_score": result.final_score, "last_mean_score": result.last_mean_score,
            "evals": len(result.evals), "resumed_from": result.resumed_from}
