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
from typing import Any, cast

import torch
from prefect import flow
from prefect.runtime import flow_run

from cabi_core.agents import LEARNER_NAMES, choose_learner, stackable, worth_stacking
from cabi_core.datasets.errors import DatasetError
from cabi_core.datasets.registry import get_spec
from cabi_core.hardware import PrecisionSetting, choose_precision
from cabi_core.pipeline.train_stage import TrainRequest
from cabi_core.reporting.cell_page import train_summary
from flows.cli_types import error_line, positive_int, seed_int, thread_count
from flows.command_line import check_dataset
from flows.server import ServerUnreachable, command_server
from tasks.train import train_learner_task


@flow(name="cabi-train")
def train_flow(
    task: str,
    base: str,
    seed: int | list[int],
    steps: int = 1_000_000,
    eta: float | None = None,
    imagined: str | None = None,
    preset: str | None = None,
    learner_overrides: dict[str, Any] | None = None,
    eval_every: int = 5000,
    eval_episodes: int = 10,
    last_evals: int = 10,
    out: str = "runs/train",
    dataset_dir: str | None = None,
    dataset_file: str | None = None,
    progress: bool = True,
    layout: str = "auto",
    precision: str = "auto",
) -> dict[str, Any] | list[dict[str, Any]]:
    request = build_request(
        task=task,
        base=base,
        steps=steps,
        eta=eta,
        imagined=imagined,
        preset=preset,
        learner_overrides=learner_overrides,
        eval_every=eval_every,
        eval_episodes=eval_episodes,
        last_evals=last_evals,
        out=out,
        dataset_dir=dataset_dir,
        dataset_file=dataset_file,
    )
    result = _train(request, seed, layout, precision, progress)
    url = flow_run.ui_url
    if isinstance(result, list):
        return [{**r, "run_url": url} for r in result]
    return {**result, "run_url": url}


def build_request(*, preset: str | None, learner_overrides: dict[str, Any] | None, **fields: Any) -> TrainRequest:
    """The flow's parameters as the typed request; the command line validates with it before
    any server starts, the flow again on whatever called it."""
    return TrainRequest(learner_preset=preset, learner_overrides=learner_overrides or {}, **fields)


def check_request(request: TrainRequest) -> None:
    """Everything a run can be refused for before a server starts: the dataset's name, the
    learner's preset and overrides (ValueError, ValidationError), the data file with every check
    of its reader (the data layer's DatasetError)."""
    spec = get_spec(request.task)
    choose_learner(request.base, spec.domain, spec.name, request.learner_preset, request.learner_overrides)
    check_dataset(request.task, request.dataset_dir, request.dataset_file)


def _train(
    request: TrainRequest, seed: int | list[int], layout: str, precision: str, progress: bool
) -> dict[str, Any] | list[dict[str, Any]]:
    base = request.base
    seeds = [seed] if isinstance(seed, int) else list(seed)
    if layout not in ("auto", "single", "stacked"):
        raise ValueError(f"layout must be auto, single or stacked, not {layout!r}")
    if layout == "stacked" and not stackable(base):
        raise ValueError(f"{base} has no stacked implementation yet; use --layout single")
    # auto stacks only where it is faster: BCQ's fp32 stack is slower than its seeds alone
    if (
        len(seeds) > 1
        and layout != "single"
        and stackable(base)
        and (
            layout == "stacked"
            or worth_stacking(base, choose_precision(cast(PrecisionSetting, precision), guard_passed=False))
        )
    ):
        return train_learner_task(request, seeds, precision=precision, progress=progress)
    results = [train_learner_task(request, [s], progress=progress)[0] for s in seeds]
    return results[0] if isinstance(seed, int) else results


def parse_settings(items: list[str]) -> dict[str, Any]:
    """``KEY=VALUE`` learner overrides; VALUE is JSON when it parses, else a plain string."""
    overrides: dict[str, Any] = {}
    for item in items:
        key, _, value = item.partition("=")
        try:
            overrides[key] = json.loads(value)
        except json.JSONDecodeError:
            overrides[key] = value
    return overrides


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m flows.train", description=__doc__.split("\n\n")[0])
    p.add_argument("--task", required=True, help="dataset name, e.g. hopper-expert or door-human")
    p.add_argument("--base", required=True, choices=LEARNER_NAMES)
    p.add_argument("--seed", type=seed_int, nargs="+", required=True, help="one seed, or several to train together")
    p.add_argument(
        "--layout",
        choices=("auto", "single", "stacked"),
        default="auto",
        help="several seeds: stacked in one computation (auto: where that is faster) or one by one",
    )
    p.add_argument(
        "--precision",
        choices=("auto", "fp32", "bf16"),
        default="auto",
        help="stacked seeds' arithmetic (auto: fp32 until the bf16 guard passes)",
    )
    p.add_argument("--steps", type=positive_int, default=1_000_000)
    p.add_argument("--eta", type=float, help="real fraction of each batch (default: 1, or Table 7 with --imagined)")
    p.add_argument("--imagined", help="Zarr group of imagined transitions")
    p.add_argument("--preset", help="learner preset (td3_bc/bcq: paper|cabi_code; iql: mujoco|adroit)")
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override one learner setting (JSON value), e.g. --set alpha=5 --set n_hidden=3",
    )
    p.add_argument("--eval-every", type=positive_int, default=5000)
    p.add_argument("--eval-episodes", type=positive_int, default=10)
    p.add_argument("--last-evals", type=positive_int, default=10)
    p.add_argument("--threads", type=thread_count, default=1, help="torch threads (default 1)")
    p.add_argument("--out", default="runs/train")
    p.add_argument("--dataset-dir")
    p.add_argument("--dataset-file")
    p.add_argument("--no-progress", action="store_true")
    a = p.parse_args(argv)
    if a.imagined and "://" not in a.imagined and not Path(a.imagined).exists():
        print(
            f"error: --imagined {a.imagined}: no such Zarr group (expected ROOT/DATASET/seedS.zarr/imagine/SLOT)",
            file=sys.stderr,
        )
        return 3
    overrides = parse_settings(a.set)
    params: dict[str, Any] = {
        "task": a.task,
        "base": a.base,
        "steps": a.steps,
        "eta": a.eta,
        "imagined": a.imagined,
        "preset": a.preset,
        "learner_overrides": overrides or None,
        "eval_every": a.eval_every,
        "eval_episodes": a.eval_episodes,
        "last_evals": a.last_evals,
        "out": a.out,
        "dataset_dir": a.dataset_dir,
        "dataset_file": a.dataset_file,
    }
    try:
        request = build_request(**params)
        check_request(request)
    except DatasetError as err:
        print(f"error: {err}", file=sys.stderr)
        return 3
    except ValueError as err:
        print(f"error: {error_line(err)}", file=sys.stderr)
        return 2

    torch.set_num_threads(a.threads)
    try:
        with command_server():
            result = train_flow(
                **params,
                seed=a.seed[0] if len(a.seed) == 1 else a.seed,
                progress=not a.no_progress,
                layout=a.layout,
                precision=a.precision,
            )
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
