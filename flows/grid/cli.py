"""``python -m flows.grid``: the grid from the command line, or its ``--plan`` dry run.

    python -m flows.grid --datasets hopper-medium door-human --seeds 0 1 --preset quick
    python -m flows.grid --deployment study --plan --parallelism 2
    python -m flows.grid --datasets riskworld-random --set dynamics.epochs=2 --set train.steps=500

Every flag but ``--deployment`` and ``--plan`` is generated from a field of
:class:`flows.grid.parameters.GridParams` (``seed_layout`` → ``--seed-layout``; a list takes
several values, a ``Literal`` its choices), so the command line and the flow's parameters cannot
drift apart. The two mapping fields have a flag of their own spelling: ``learners`` is
``--learner DATASET=BASE`` and ``overrides`` is ``--set SECTION.KEY=JSON``, as in
``flows.single``; both repeat. A flag that is not given leaves the field at its default, or at the
``--deployment``'s value.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any, cast

import pandas as pd
import torch

from cabi_core.pipeline.layout import cell_id
from cabi_core.storage import objectstore
from cabi_core.storage.objectstore import StorePath
from flows.cli_types import error_line
from flows.command_line import default_root, parse_overrides
from flows.grid.catalog import GRID_DEPLOYMENTS
from flows.grid.committed import HELD, held_shares
from flows.grid.flow import grid_flow
from flows.grid.parameters import GridParams
from flows.grid.pricing import CellEstimate, hours, plan, rates_cache, startup_seconds, unfound_data
from flows.model_cli import MappingFlag, add_model_flags, given_fields
from flows.server import ServerUnreachable, command_server

if TYPE_CHECKING:
    from prefect.states import State

DESCRIPTION = "The grid flow ``cabi``: many cells (datasets × seeds × methods × k × η), resumable."


def _learner_pairs(items: list[str]) -> dict[str, str]:
    pairs = {}
    for item in items:
        name, sep, base = item.partition("=")
        if not sep:
            raise ValueError(f"--learner {item!r}: expected DATASET=BASE, e.g. door-human=iql")
        pairs[name] = base
    return pairs


def _dataset_ks(items: list[str]) -> dict[str, list[str]]:
    pairs = {}
    for item in items:
        name, sep, ks = item.partition("=")
        if not sep or not ks:
            raise ValueError(f"--dataset-k {item!r}: expected DATASET=K[,K...], e.g. halfcheetah-random=0,10,20")
        pairs[name] = ks.split(",")
    return pairs


def _dataset_settings(items: list[str]) -> dict[str, dict[str, Any]]:
    """``DATASET:SECTION.KEY=JSON`` items as {dataset: {section: {key: value}}}."""
    out: dict[str, dict[str, Any]] = {}
    for item in items:
        name, sep, setting = item.partition(":")
        if not sep or not setting:
            raise ValueError(
                f"--dataset-set {item!r}: expected DATASET:SECTION.KEY=JSON, e.g. hopper-medium:dynamics.epochs=10"
            )
        for section, values in parse_overrides([setting]).items():
            out.setdefault(name, {}).setdefault(section, {}).update(values)
    return out


MAPPING_FLAGS = {
    "learners": MappingFlag(
        "--learner", "DATASET=BASE", "a dataset's own base learner, e.g. door-human=iql", _learner_pairs
    ),
    "dataset_k": MappingFlag(
        "--dataset-k", "DATASET=K,K,...", "a dataset's own k values, over --k, e.g. hopper-medium=0,20,100", _dataset_ks
    ),
    "dataset_overrides": MappingFlag(
        "--dataset-set",
        "DATASET:SECTION.KEY=JSON",
        "override a setting of one dataset's cells, over --set, e.g. --dataset-set hopper-medium:dynamics.epochs=10",
        _dataset_settings,
    ),
    "overrides": MappingFlag(
        "--set",
        "SECTION.KEY=JSON",
        "override a setting of every cell, e.g. --set dynamics.epochs=20 --set train.steps=50000",
        parse_overrides,
    ),
}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m flows.grid", description=DESCRIPTION)
    p.add_argument(
        "--deployment",
        choices=sorted(GRID_DEPLOYMENTS),
        help="start from that deployment's parameters (the flags below change them)",
    )
    add_model_flags(p, GridParams, MAPPING_FLAGS)
    p.add_argument(
        "--plan",
        action="store_true",
        help="dry run: print each cell's estimated time and the grid's, from rates measured here",
    )
    p.add_argument(
        "--remeasure",
        action="store_true",
        help="with --plan: measure this grid's stage rates again, over those kept (taken on a busy machine)",
    )
    return p


def params_from_args(a: argparse.Namespace) -> GridParams:
    """The deployment's parameters (if any), then every flag given; raises ValidationError or
    ValueError on a bad value."""
    start = dict(GRID_DEPLOYMENTS[a.deployment][1]) if a.deployment else {}
    given = given_fields(a, GridParams, MAPPING_FLAGS)
    if "overrides" in given:  # --set adds to the deployment's overrides, setting by setting
        merged = {section: dict(values) for section, values in start.get("overrides", {}).items()}
        for section, values in given["overrides"].items():
            merged.setdefault(section, {}).update(values)
        given["overrides"] = merged
    return GridParams(**{**start, **given})


def plan_status(e: CellEstimate) -> str:
    """A cell's status column: done, to run, or what the store holds of it (``4 stages held,
    train-agent 60%`` for a learner checkpointed at 60 % of its updates)."""
    if e.done:
        return "done"
    parts = [f"{len(e.committed)} stages held"] if e.committed else []
    parts += [f"{stage} {share:.0%}" for stage, share in sorted(e.progress.items()) if share < 1.0]
    return ", ".join(parts) or "to run"


def print_plan(params: GridParams, remeasure: bool = False) -> int:
    """The ``--plan`` dry run: no server, no stage, nothing under the root; the rates it measures
    are kept in the machine's cache (:func:`rates_cache`), named on the last line of text."""
    root = params.root or default_root()
    cells = params.cells()
    # a grid started before: the stages its store holds are not priced again, and a cell is done
    # when its evaluation is held under the keys its run would expect now
    progress = {cell_id(c): held_shares(c, root, params.dataset_dir) for c in cells} if _store_exists(root) else {}
    done = {cell for cell, stages in progress.items() if stages.get("evaluate") == HELD}
    # inline runs one cell at a time unless told otherwise; dispatched cells go as wide as the workers
    slots = params.parallelism or (1 if params.mode == "inline" else (os.cpu_count() or 1))
    cache = rates_cache()
    result = plan(
        cells,
        parallelism=slots,
        dataset_dir=params.dataset_dir,
        cache=cache,
        done=done,
        units=params.units(),
        precision=params.seed_precision,
        startup=startup_seconds(cache),
        progress=progress,
        remeasure=remeasure,
    )
    frame = pd.DataFrame(
        [
            {
                "cell": e.label,
                "rows": e.rows,
                **{k: v / 60 for k, v in e.stages.items()},
                "total_h": e.seconds / 3600,
                "status": plan_status(e),
            }
            for e in result["cells"]
        ]
    )
    with pd.option_context("display.width", 200, "display.max_columns", 30, "display.max_rows", 500):
        print("minutes per stage (upper bounds: early stopping and short episodes only shorten them)")
        print(frame.round(2).to_string(index=False))
    for line in unfound_data(result["cells"]):
        print(f"warning: {line}")
    if busy := result["busy_rates"]:
        print(
            f"warning: {len(busy)} of the {len(result['rates'])} rate measurements behind these prices were taken "
            f"while other work held the cores (load up to {max(busy):.1f} per core on {os.cpu_count()}): they price "
            "a shared machine, too high for an idle one; measure again with --plan --remeasure when it is idle"
        )
    print(
        f"\n{len(result['cells'])} cells, {sum(e.done for e in result['cells'])} done, {result['runs']} runs to go; "
        f"{hours(result['cpu_seconds'])} of run time, each run's {hours(result['startup_seconds'])} start-up "
        f"included; on {slots} machines (one run at a time each) → about {hours(result['wall_seconds'])} wall; "
        f"{slots} at a time on this machine ({os.cpu_count()} cores, {result['orchestration_cores']:.2f} of a core "
        f"to the server and workers) → about {hours(result['one_machine_wall_seconds'])}; at the speed of this "
        f"{result['hardware']['cpu']}"
    )
    print(f"stage rates measured on this machine are kept in {cache}")
    print(
        json.dumps(
            {
                "cells": len(result["cells"]),
                "cpu_seconds": result["cpu_seconds"],
                "wall_seconds": result["wall_seconds"],
                "one_machine_wall_seconds": result["one_machine_wall_seconds"],
                "startup_seconds": result["startup_seconds"],
                "runs": result["runs"],
                "parallelism": slots,
            }
        )
    )
    return 0


def _store_exists(root: str) -> bool:
    return StorePath(root).exists() if "://" in root else Path(root).is_dir()


def main(argv: list[str] | None = None) -> int:
    a = build_parser().parse_args(argv)
    try:
        params = params_from_args(a)
        if "://" in (params.root or default_root()):  # an unusable bucket is one line, before any server
            objectstore.check_root(params.root or default_root())
    except ValueError as err:
        print(f"error: {error_line(err)}", file=sys.stderr)
        return 2
    torch.set_num_threads(1)
    if a.remeasure and not a.plan:
        print("error: --remeasure goes with --plan (it measures the rates a plan prices with)", file=sys.stderr)
        return 2
    if a.plan:
        return print_plan(params, remeasure=a.remeasure)
    try:
        with command_server():
            state = cast("State[Any]", grid_flow(**params.model_dump(), return_state=True))
    except ServerUnreachable as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    if not state.is_completed():
        print(f"error: {state.message}", file=sys.stderr)
        return 1
    out = state.result()
    print(json.dumps({"cells": out["cells"], "grid": out["grid"], "root": out["root"], "table": out["table"]}))
    return 0
