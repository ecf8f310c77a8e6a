"""Prefect flow: one base learner alone on a registry dataset, with or without a CABI buffer.

    python -m flows.train --task hopper-expert --base td3_bc --seed 0
    python -m flows.train --task door-human --base bcq --steps 200000 --seed 1
    python -m flows.train --task hopper-medium --base iql --imagined runs/x.zarr/imagination --eta 0.7 --seed 0
    python -m flows.train --task hopper-expert --base td3_bc --seed 0 1 2 3 4 --threads 2   # seeds stacked

Several seeds of a learner with a stacked implementation train together as one batched
computation where that is faster (``cabi_core.training.loop``'s loop over a stack of seeds); each seed still gets its own directory, checkpoint
and results, exactly where its single-seed run would put them (``--layout single`` runs the seeds
one after another instead). ``--precision auto`` (default) stays fp32 until the bf16 learner guard
has passed; ``--precision bf16`` forces it where the CPU has bf16 units.

η defaults to 1 (the plain learner) without --imagined and to the dataset's Table 7 value with
it. Results go to ``<out>/<dataset>/<base>-<preset>-eta<η>-<steps>[-im<hash>]/seed<S>/``: results.json
(final score, mean of the last evaluations, every evaluation), curve.csv, checkpoint.pt. Rerunning
the same command after a crash resumes from the checkpoint.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path
from typing import Any, Literal

import torch
from prefect import flow
from prefect.runtime import flow_run
from pydantic import Field, field_validator

from cabi_core.agents import choose_learner, stackable, worth_stacking
from cabi_core.datasets.errors import DatasetError
from cabi_core.datasets.registry import get_spec
from cabi_core.hardware import choose_precision
from cabi_core.pipeline.train_stage import TrainRequest
from cabi_core.reporting.cell_page import train_summary
from cabi_core.training.settings import Seed
from flows.cli_types import error_line, seed_int, thread_count
from flows.command_line import check_dataset, json_or_text
from flows.model_cli import MappingFlag, add_model_flags, flow_signature, given_fields
from flows.server import ServerUnreachable, command_server
from tasks.train import train_learner_task


class TrainJob(TrainRequest):
    """A learner-alone command whole: the training request (data, learner, budget, evaluation,
    folder), its seeds and how they train. The flow's parameters and the command line's flags are
    both generated from these fields."""

    seed: list[Seed] = Field(min_length=1, description="one seed, or several to train together")
    layout: Literal["auto", "single", "stacked"] = Field(
        "auto", description="several seeds: stacked in one computation (auto: where that is faster) or one by one"
    )
    precision: Literal["auto", "fp32", "bf16"] = Field(
        "auto", description="stacked seeds' arithmetic (auto: fp32 until the bf16 guard passes)"
    )
    progress: bool = True

    @field_validator("seed", mode="before")
    @classmethod
    def _one_seed(cls, seed: Any) -> Any:
        return [seed] if isinstance(seed, int) else seed

    def request(self) -> TrainRequest:
        """The part the training task takes: what one seed's run is."""
        return TrainRequest.model_validate(self.model_dump(include=set(TrainRequest.model_fields)))


def train_flow(**parameters: Any) -> dict[str, Any] | list[dict[str, Any]]:
    """One learner alone; one seed's summary, or a list of them for several seeds."""
    job = TrainJob(**parameters)
    result = _train(job)
    url = flow_run.ui_url
    if isinstance(result, list):
        return [{**r, "run_url": url} for r in result]
    return {**result, "run_url": url}


train_flow.__signature__ = flow_signature(TrainJob)  # type: ignore[attr-defined]
train_flow = flow(name="cabi-train", validate_parameters=True)(train_flow)


def check_request(request: TrainRequest) -> None:
    """Everything a run can be refused for before a server starts: the dataset's name, the
    learner's preset and overrides (ValueError, ValidationError), the data file with every check
    of its reader (the data layer's DatasetError)."""
    spec = get_spec(request.task)
    choose_learner(request.base, spec.domain, spec.name, request.learner_preset, request.learner_overrides)
    check_dataset(request.task, request.dataset_dir, request.dataset_file)


def _train(job: TrainJob) -> dict[str, Any] | list[dict[str, Any]]:
    request, seeds = job.request(), list(job.seed)
    if job.layout == "stacked" and not stackable(job.base):
        raise ValueError(f"{job.base} has no stacked implementation yet; use --layout single")
    # auto stacks only where it is faster: BCQ's fp32 stack is slower than its seeds alone
    if (
        len(seeds) > 1
        and job.layout != "single"
        and stackable(job.base)
        and (job.layout == "stacked" or worth_stacking(job.base, choose_precision(job.precision, guard_passed=False)))
    ):
        return train_learner_task(request, seeds, precision=job.precision, progress=job.progress)
    results = [train_learner_task(request, [s], progress=job.progress)[0] for s in seeds]
    return results[0] if len(seeds) == 1 else results


def parse_settings(items: list[str]) -> dict[str, Any]:
    """``KEY=VALUE`` learner overrides; VALUE is JSON when it parses, else a plain string."""
    return {key: json_or_text(value) for key, _, value in (item.partition("=") for item in items)}


MAPPING_FLAGS = {
    "learner_overrides": MappingFlag(
        "--set", "KEY=VALUE", "override one learner setting (JSON value), e.g. --set alpha=5", parse_settings
    )
}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m flows.train", description=__doc__.split("\n\n")[0])
    add_model_flags(p, TrainJob, MAPPING_FLAGS, types={"seed": seed_int}, aliases={"learner_preset": "--preset"})
    p.add_argument("--threads", type=thread_count, default=1, help="torch threads (default 1)")
    return p


def main(argv: list[str] | None = None) -> int:
    a = build_parser().parse_args(argv)
    if a.imagined and "://" not in a.imagined and not Path(a.imagined).exists():
        print(
            f"error: --imagined {a.imagined}: no such Zarr group (expected ROOT/DATASET/seedS.zarr/imagine/SLOT)",
            file=sys.stderr,
        )
        return 3
    try:
        job = TrainJob(**given_fields(a, TrainJob, MAPPING_FLAGS))
        check_request(job)
    except DatasetError as err:
        print(f"error: {err}", file=sys.stderr)
        return 3
    except ValueError as err:
        print(f"error: {error_line(err)}", file=sys.stderr)
        return 2

    torch.set_num_threads(a.threads)
    try:
        with command_server():
            result = train_flow(**job.model_dump())
    except ServerUnreachable as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(json.dumps(result, indent=2, default=str))
    # a person's summary on stderr; a temporary server's link dies with the command
    results = result if isinstance(result, list) else [result]
    lasting = os.environ.get("PREFECT_API_URL")
    print(train_summary(results, results[0].get("run_url") if lasting else None), file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
