"""The grid flow ``cabi``: many cells (datasets × seeds × methods × k × η), resumable.

    prefect deployment run cabi/full-grid                 # on a server with workers
    prefect deployment run cabi/smoke --param datasets='["riskworld-random"]'
    python -m flows.grid --datasets hopper-medium door-human --seeds 0 1 --preset quick

Two ways to run the cells (:mod:`flows.grid.dispatch`):
- ``inline``: the cells run as subflows of this run on one machine, ``parallelism`` at a time
  (default: one; more run as threads of this process, which share torch's and NumPy's global
  random generators that model initialisation, the single-seed learners and the evaluation seed,
  so their draws interleave and the results are no longer reproducible bit for bit);
- ``dispatch``: each cell is its own run of the ``cabi-cell/cell`` deployment, so every worker on
  the pool — on any machine that shares the artefact root — takes cells from the same grid.

Either way a cell's stages are cached in the store, so rerunning a grid (after a crash, on more
machines, with more seeds) computes only what is missing. The log says each cell's score as it
finishes, with cells done / total and an ETA (also in the ``grid-progress-<grid>`` artifact), and
ends with the score table (mean ± std over seeds, per dataset, totals: the shape of the paper's
Tables 11–14), which is also the table artifact ``grid-scores-<grid>``. ``<grid>`` names the grid:
its deployment and a digest of its cells and root, so grids never overwrite each other's
artifacts or figures (``<root>/figures/<grid>/``). A grid with a failed cell fails, and publishes
its partial results on its own run only, so the last complete table of the same grid stays.

The flow's parameters are :class:`flows.grid.parameters.GridParams`' fields, one flow parameter
each; its signature is generated from the model (:func:`flows.model_cli.flow_signature`).
"""

from __future__ import annotations

import logging
from typing import Any

from prefect import flow
from prefect.exceptions import FailedRun
from prefect.runtime import deployment, flow_run
from prefect.states import Failed, State
from pydantic import ValidationError

from cabi_core.pipeline.config import CellConfig
from cabi_core.pipeline.layout import cell_id, digest
from flows.cli_types import one_line
from flows.command_line import check_root, default_root
from flows.grid.dispatch import dispatch_all, inline_all
from flows.grid.parameters import GridError, GridParams
from flows.grid.progress import GridProgress, Outcome
from flows.grid.publishing import Publication, publish_figures, publish_paper_layout, publish_scores
from flows.model_cli import flow_signature
from tasks.run_log import artifact_key, run_logger


def _grid_run_name() -> str:
    p = flow_run.parameters
    return f"grid-{'+'.join(p.get('datasets', ['paper']))[:60]}-{p.get('preset', 'paper')}-{p.get('mode', 'inline')}"


def grid_flow(**parameters: Any) -> dict[str, Any] | State:
    """The grid. Each field of :class:`GridParams` is a top-level flow parameter (so ``prefect
    deployment run cabi/smoke --param seeds='[0, 1]'`` changes only the seeds); together they are
    validated as one :class:`GridParams` before any cell starts. A user error (settings that do not
    resolve, failed cells) ends the run Failed with one line saying what, not a traceback."""
    try:
        return run_grid(GridParams(**parameters))
    except ValidationError as err:
        return _user_error(f"grid parameters: {one_line(err)}")
    except GridError as err:
        return _user_error(str(err))


grid_flow.__signature__ = flow_signature(GridParams)  # type: ignore[attr-defined]
grid_flow = flow(name="cabi", flow_run_name=_grid_run_name, log_prints=True, validate_parameters=True)(grid_flow)

_USER_ERRORS: set[str] = set()  # the messages this process failed grid runs with


class _UserErrorTraceback(logging.Filter):
    """Drops the engine's traceback for a grid run failed by :func:`_user_error`. Run by a worker,
    Prefect's engine re-raises a run's Failed state as ``FailedRun`` and logs it with a traceback
    into Prefect's own code, which says nothing beyond the message already logged on one line."""

    def filter(self, record: logging.LogRecord) -> bool:
        error = record.exc_info[1] if record.exc_info else None
        return not (isinstance(error, FailedRun) and str(error) in _USER_ERRORS)


logging.getLogger("prefect.flow_runs").addFilter(_UserErrorTraceback())


def _user_error(message: str) -> State:
    _USER_ERRORS.add(message)
    run_logger().error(message)
    return Failed(message=message)


def run_grid(params: GridParams) -> dict[str, Any]:
    try:
        root = check_root(params.root or default_root())
    except ValueError as err:
        raise GridError(str(err)) from None
    cells, units = params.cells(), params.units()
    log = run_logger()
    parallelism = params.parallelism or (len(cells) if params.mode == "dispatch" else 1)
    if params.mode == "inline" and parallelism > 1 and len(units) > 1:
        log.warning(
            "inline mode with parallelism %d: the cells share this process's global random generators, "
            "so their results are not reproducible bit for bit; dispatch mode runs each cell in its own process",
            parallelism,
        )
    name = grid_name(cells, root)
    log.info("grid %s: %d cells (%s mode, %d at a time) under %s", name, len(cells), params.mode, parallelism, root)
    if len(units) < len(cells):
        log.info("%d cells in %d flows (seeds stacked, %s)", len(cells), len(units), params.seed_precision)
    outcome = Outcome(
        progress=GridProgress.start(units, root, params, parallelism, name),
        on_scores=lambda summaries: publish_paper_layout(root, summaries, name),
    )
    if params.mode == "dispatch":
        dispatch_all(units, root, params, outcome)
    else:
        inline_all(units, root, params, min(parallelism, len(units)), outcome)
    publication = Publication(name, total=len(cells), failed=len(outcome.failures))
    table = publish_scores(outcome.summaries, outcome.failures, publication)
    publish_figures(root, outcome.summaries, publication)
    if outcome.retried:
        log.info("%d cell runs were retried after an orchestration fault", outcome.retried)
    if outcome.failures:
        raise GridError(
            f"{len(outcome.failures)} of {len(cells)} cells failed: "
            + "; ".join(f"{f['cell']}: {f['error']}" for f in outcome.failures[:5])
        )
    return {
        "cells": len(cells),
        "root": root,
        "scores": outcome.summaries,
        "table": table,
        "retried": outcome.retried,
        "grid": name,
    }


def grid_name(cells: list[CellConfig], root: str) -> str:
    """The grid's identity in artifact keys and figure folders: its deployment's name (when run
    from one) and a digest of its cells and root, so the same grid run again keeps its names."""
    tag = digest({"cells": sorted(cell_id(c) for c in cells), "root": root}, length=8)
    return artifact_key(*([deployment.name] if deployment.name else []), tag)
