"""Prefect task of the learner-alone flow (``flows.train``): train one base learner on a registry
dataset (optionally η-mixed with an imagined buffer) for one seed, or several seeds as one stacked
computation. Thin: the run's set-up and what it writes are ``cabi_core.pipeline.train_stage``'s.

A rerun with the same arguments resumes from each seed's ``checkpoint.pt`` (or, if the run
finished, replays nothing and returns the stored result after one checkpoint load).
"""

from __future__ import annotations

from typing import Any

from prefect import task
from prefect.cache_policies import NONE

from cabi_core.pipeline.train_stage import TrainRequest, train_request
from tasks.run_log import run_logger


@task(name="train-learner", cache_policy=NONE, persist_result=False)
def train_learner_task(
    request: TrainRequest | dict, seeds: list[int], precision: str = "auto", progress: bool = True
) -> list[dict[str, Any]]:
    """Each seed's summary; several seeds train stacked, each kept where its own run keeps it."""
    return train_request(request, seeds, precision=precision, progress=progress, log=run_logger())
