"""The grid flow ``cabi``: many cells (datasets × seeds × methods × k × η), resumable.

    prefect deployment run cabi/full-grid                 # on a server with workers
    prefect deployment run cabi/smoke --param datasets='["riskworld-random"]'
    python -m flows.grid --datasets hopper-medium door-human --seeds 0 1 --preset quick

Two ways to run the cells:
- ``inline``: the cells run as subflows of this run on one machine, ``parallelism`` at a time
  (default: one per core; every cell uses one torch thread);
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
"""

from __future__ import annotations

import argparse
import contextvars
import itertools
import json
import logging
import os
import sys
import time
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path
from collections.abc import Callable
from typing import Annotated, Any, Literal

import pandas as pd
from prefect import flow
from prefect.artifacts import create_markdown_artifact, create_progress_artifact, create_table_artifact, update_progress_artifact
from prefect.states import State
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from cabi_core import report
from cabi_core.config import PRESETS, Base, CellConfig, CellRequest, Preset
from cabi_core.datasets.registry import canonical_name, valid_names
from flows.transient import is_transient_state, with_retries
from tasks.reporting import artifact_key, run_logger

DATASET_GROUPS = ("paper", "mujoco", "adroit")
DATASET_CHOICES: tuple[str, ...] = (*DATASET_GROUPS, *valid_names())

# The flow's parameter types: Prefect publishes them as the deployment's parameter schema (enum,
# minimum, maximum, pattern), so the server refuses a bad value when a run is created instead of
# a worker failing it later.
DatasetName = Literal[DATASET_CHOICES]  # type: ignore[valid-type]
Seed = Annotated[int, Field(ge=0)]
KeepPercent = Annotated[float, Field(ge=0, le=100)]
RealRatio = Annotated[float, Field(gt=0, le=1)]
Method = Annotated[str, Field(pattern=r"^(none|forward|reverse|bomi|cabi|ev(\d+(\.\d+)?)?)$")]
Horizon = Annotated[int, Field(ge=1)]
Slots = Annotated[int, Field(ge=1)]
Retries = Annotated[int, Field(ge=0)]
PollSeconds = Annotated[float, Field(gt=0, le=600)]
StuckSeconds = Annotated[float, Field(gt=0)]


class GridError(Exception):
    """A grid that cannot run as asked or whose cells failed: one line for the user, no traceback."""


def known_dataset(name: Any) -> Any:
    """A dataset name or group in its canonical spelling; an unknown one is refused by name."""
    if not isinstance(name, str):
        return name
    key = canonical_name(name)
    if key not in DATASET_CHOICES:
        raise ValueError(f"unknown dataset {name!r}; groups: {', '.join(DATASET_GROUPS)}; "
                         f"names: {', '.join(DATASET_CHOICES[len(DATASET_GROUPS):])}")
    return key


def expand_datasets(names: list[str]) -> list[str]:
    """Dataset names, with the groups 'paper' (all 27), 'mujoco' (15) and 'adroit' (12)."""
    from cabi_core.datasets.registry import PAPER_DATASETS, canonical_name, get_spec

    out: list[str] = []
    for name in names:
        if name in DATASET_GROUPS:
            specs = [get_spec(n) for n in PAPER_DATASETS]
            out += [s.name for s in specs if name == "paper" or s.domain == name]
        else:
            out.append(get_spec(canonical_name(name)).name)
    return list(dict.fromkeys(out))


class GridParams(BaseModel):
    """The grid's one parameter, validated before any cell starts."""

    model_config = ConfigDict(extra="forbid")

    datasets: list[DatasetName] = Field(["paper"], min_length=1, description="names or groups: paper, mujoco, adroit")
    seeds: list[Seed] = Field([0, 1, 2, 3, 4], min_length=1)
    base: Base | None = Field(None, description="None: the paper's per-domain learner")
    learners: dict[DatasetName, Base] = Field(default_factory=dict,
                                              description="per-dataset base learner, over base (e.g. door-human: iql)")
    methods: list[Method] = Field(["cabi"], min_length=1)
    preset: Preset = "paper"
    k: list[KeepPercent] | None = Field(None, description="k values to sweep (None: the method's default)")
    eta: list[RealRatio] | None = Field(None, description="η values to sweep (None: Table 7)")
    horizon: Horizon | None = None
    overrides: dict[str, Any] = Field(default_factory=dict)
    root: str | None = Field(None, description="artefact root (None: $CABI_ROOT or the user data dir)")
    dataset_dir: str | None = None
    parallelism: Slots | None = Field(None, description="cells at a time (inline default: cores)")
    mode: Literal["inline", "dispatch"] = "inline"
    cell_deployment: str = "cabi-cell/cell"
    cell_retries: Retries = Field(2, description="new runs for a cell whose run Crashed or was failed by the API")
    poll_seconds: PollSeconds = Field(10.0, description="dispatch: how often the cells' runs are read")
    stuck_seconds: StuckSeconds = Field(600.0, description="dispatch: a run Pending this long (its worker died "
                                        "while submitting it) is given up and created again")
    seed_layout: Literal["single", "stacked"] = Field(
        "single", description="stacked: the seeds of one dataset and method train together (TD3_BC, IQL)")
    seed_precision: Literal["fp32", "bf16"] = Field("fp32", description="the stacked learners' precision")
    seeds_deployment: str = "cabi-seeds/seeds"

    @field_validator("datasets", mode="before")
    @classmethod
    def _dataset_names(cls, names: Any) -> Any:
        return [known_dataset(n) for n in names] if isinstance(names, list) else names

    @field_validator("learners", mode="before")
    @classmethod
    def _learner_datasets(cls, learners: Any) -> Any:
        return {known_dataset(n): b for n, b in learners.items()} if isinstance(learners, dict) else learners

    @field_validator("seeds")
    @classmethod
    def _distinct(cls, seeds: list[int]) -> list[int]:
        return list(dict.fromkeys(seeds))

    @model_validator(mode="after")
    def _cells_resolve(self) -> "GridParams":
        self.cells()  # every cell must resolve (unknown dataset, bad k/η, …) before anything runs
        return self

    def cells(self) -> list[CellConfig]:
        datasets = expand_datasets(self.datasets)
        ks: list[float | None] = list(self.k) if self.k else [None]
        etas: list[float | None] = list(self.eta) if self.eta else [None]
        cells = []
        learners = {expand_datasets([name])[0]: base for name, base in self.learners.items()}
        for task, method, k, eta, seed in itertools.product(datasets, self.methods, ks, etas, self.seeds):
            k_here = k if method in ("cabi", "ev") else None
            request = CellRequest(task=task, seed=seed, base=learners.get(task, self.base), method=method,
                                  preset=self.preset,
                                  k=k_here, eta=eta, horizon=self.horizon, overrides=self.overrides)
            cells.append(request.resolve())
        return list({c.model_dump_json(): c for c in cells}.values())

    def units(self) -> list[list[CellConfig]]:
        """What runs as one flow: a cell, or (``seed_layout='stacked'``) the cells that differ
        only in their seed, when their learner can be stacked. Caching stays per cell either way."""
        if self.seed_layout == "single":
            return [[c] for c in self.cells()]
        groups: dict[str, list[CellConfig]] = {}
        for cell in self.cells():
            stack = can_stack(cell, self.seed_precision)
            key = cell.model_copy(update={"seed": 0}).model_dump_json() if stack else cell.model_dump_json()
            groups.setdefault(key, []).append(cell)
        return list(groups.values())


def can_stack(cell: CellConfig, precision: str = "fp32") -> bool:
    """Whether this cell's seeds gain from training stacked (``cabi_core.seed_training``): TD3_BC
    and IQL without actor dropout in either precision, BCQ in bf16 only (its fp32 stack is slower
    than training alone)."""
    from cabi_core.datasets.registry import get_spec
    from cabi_core.seed_training import worth_stacking
    from tasks.cell import _learner_config

    if not worth_stacking(cell.base, precision):
        return False
    return getattr(_learner_config(cell, get_spec(cell.task).domain), "actor_dropout", 0.0) == 0.0


def _grid_run_name() -> str:
    from prefect.runtime import flow_run

    p = flow_run.parameters
    return f"grid-{'+'.join(p.get('datasets', ['paper']))[:60]}-{p.get('preset', 'paper')}-{p.get('mode', 'inline')}"


@flow(name="cabi", flow_run_name=_grid_run_name, log_prints=True, validate_parameters=True)
def grid_flow(
    datasets: list[DatasetName] = ["paper"],  # noqa: B006 (Prefect parameters; never mutated)
    seeds: list[Seed] = [0, 1, 2, 3, 4],  # noqa: B006
    base: Base | None = None,
    learners: dict[DatasetName, Base] | None = None,
    methods: list[Method] = ["cabi"],  # noqa: B006
    preset: Preset = "paper",
    k: list[KeepPercent] | None = None,
    eta: list[RealRatio] | None = None,
    horizon: Horizon | None = None,
    overrides: dict[str, Any] | None = None,
    root: str | None = None,
    dataset_dir: str | None = None,
    parallelism: Slots | None = None,
    mode: Literal["inline", "dispatch"] = "inline",
    cell_deployment: str = "cabi-cell/cell",
    cell_retries: Retries = 2,
    poll_seconds: PollSeconds = 10.0,
    stuck_seconds: StuckSeconds = 600.0,
    seed_layout: Literal["single", "stacked"] = "single",
    seed_precision: Literal["fp32", "bf16"] = "fp32",
    seeds_deployment: str = "cabi-seeds/seeds",
) -> dict[str, Any] | State:
    """The grid. Each argument is a top-level flow parameter (so ``prefect deployment run
    cabi/smoke --param seeds='[0, 1]'`` changes only the seeds); together they are validated as
    one :class:`GridParams` before any cell starts. A user error (settings that do not resolve,
    failed cells) ends the run Failed with one line saying what, not a traceback."""
    try:
        params = GridParams(datasets=datasets, seeds=seeds, base=base, learners=learners or {}, methods=methods,
                            preset=preset, k=k, eta=eta, horizon=horizon, overrides=overrides or {}, root=root,
                            dataset_dir=dataset_dir, parallelism=parallelism, mode=mode,
                            cell_deployment=cell_deployment, cell_retries=cell_retries, poll_seconds=poll_seconds,
                            stuck_seconds=stuck_seconds, seed_layout=seed_layout, seed_precision=seed_precision,
                            seeds_deployment=seeds_deployment)
        return run_grid(params)
    except ValidationError as err:
        return _user_error(f"grid parameters: {one_line(err)}")
    except GridError as err:
        return _user_error(str(err))


def one_line(err: ValidationError) -> str:
    """Pydantic's errors as 'where: what; …' on one line."""
    parts = []
    for e in err.errors():
        what = e["msg"].removeprefix("Value error, ")
        parts.append(f"{'.'.join(str(p) for p in e['loc'])}: {what}" if e["loc"] else what)
    return "; ".join(parts)


_USER_ERRORS: set[str] = set()  # the messages this process failed grid runs with


class _UserErrorTraceback(logging.Filter):
    """Drops the engine's traceback for a grid run failed by :func:`_user_error`. Run by a worker,
    Prefect's engine re-raises a run's Failed state as ``FailedRun`` and logs it with a traceback
    into Prefect's own code, which says nothing beyond the message already logged on one line."""

    def filter(self, record: logging.LogRecord) -> bool:
        from prefect.exceptions import FailedRun

        error = record.exc_info[1] if record.exc_info else None
        return not (isinstance(error, FailedRun) and str(error) in _USER_ERRORS)


logging.getLogger("prefect.flow_runs").addFilter(_UserErrorTraceback())


def _user_error(message: str) -> State:
    from prefect.states import Failed

    _USER_ERRORS.add(message)
    run_logger().error(message)
    return Failed(message=message)


def run_grid(params: GridParams) -> dict[str, Any]:
    from flows.single import check_root, default_root

    try:
        root = check_root(params.root or default_root())
    except ValueError as err:
        raise GridError(str(err)) from None
    cells, units = params.cells(), params.units()
    log = run_logger()
    parallelism = params.parallelism or (len(cells) if params.mode == "dispatch" else (os.cpu_count() or 1))
    name = grid_name(cells, root)
    log.info("grid %s: %d cells (%s mode, %d at a time) under %s", name, len(cells), params.mode, parallelism, root)
    if len(units) < len(cells):
        log.info("%d cells in %d flows (seeds stacked, %s)", len(cells), len(units), params.seed_precision)
    outcome = Outcome(progress=GridProgress.start(units, root, params, parallelism, name))
    if params.mode == "dispatch":
        _dispatch_all(units, root, params, outcome)
    else:
        _inline_all(units, root, params, min(parallelism, len(units)), outcome)
    publication = Publication(name, total=len(cells), failed=len(outcome.failures))
    table = publish_scores(outcome.summaries, outcome.failures, publication)
    publish_figures(root, outcome.summaries, publication)
    if outcome.retried:
        log.info("%d cell runs were retried after an orchestration fault", outcome.retried)
    if outcome.failures:
        raise GridError(f"{len(outcome.failures)} of {len(cells)} cells failed: "
                        + "; ".join(f"{f['cell']}: {f['error']}" for f in outcome.failures[:5]))
    return {"cells": len(cells), "root": root, "scores": outcome.summaries, "table": table,
            "retried": outcome.retried, "grid": name}


def grid_name(cells: list[CellConfig], root: str) -> str:
    """The grid's identity in artifact keys and figure folders: its deployment's name (when run
    from one) and a digest of its cells and root, so the same grid run again keeps its names."""
    from prefect.runtime import deployment

    from cabi_core.plan import cell_id, digest

    tag = digest({"cells": sorted(cell_id(c) for c in cells), "root": root}, length=8)
    return artifact_key(*([deployment.name] if deployment.name else []), tag)


class GridProgress:
    """Cells done / total and an ETA, in the grid's log and its progress artifact. The ETA comes
    from the ``--plan`` rates when every one is already measured (cached under the root), else
    from the wall time per cell finished so far (cells already in the store not counted)."""

    def __init__(self, units: list[list[CellConfig]], parallelism: int, key: str | None,
                 planned: list[float] | None, already: set[str]) -> None:
        """``key``: the progress artifact's (None: no artifact); ``planned``: each unit's estimated
        seconds (None: none cached); ``already``: ids of cells committed before the grid began."""
        from cabi_core.plan import cell_id

        self.units = [[cell_id(c) for c in unit] for unit in units]
        self.total = sum(len(u) for u in units)
        self.parallelism, self.planned, self.already = parallelism, planned, already
        self.finished: set[str] = set()
        self.failed = 0
        self.t0 = time.monotonic()
        self.artifact = None
        if key is not None:
            self.artifact = _safe(lambda: create_progress_artifact(0.0, key=key, description=self.describe()))

    @classmethod
    def start(cls, units: list[list[CellConfig]], root: str, params: GridParams, parallelism: int,
              name: str) -> "GridProgress":
        from cabi_core.estimate import cached_unit_seconds

        already = _already_done([c for u in units for c in u], root)
        planned = None
        if "://" not in root:
            planned = _safe(lambda: cached_unit_seconds(units, Path(root) / "estimates" / "rates.json",
                                                        params.dataset_dir, params.seed_precision, done=already))
        return cls(units, parallelism, artifact_key("grid-progress", name), planned, already)

    def record(self, ids: list[str], failed: bool = False) -> None:
        self.finished.update(ids)
        self.failed += len(ids) if failed else 0
        if self.artifact is not None:
            _safe(lambda: update_progress_artifact(self.artifact, 100.0 * len(self.finished) / max(self.total, 1),
                                                   description=self.describe()))

    def describe(self) -> str:
        failed = f", {self.failed} failed" if self.failed else ""
        return f"{len(self.finished)} / {self.total} cells done{failed}, ETA {self.eta()}"

    def eta(self) -> str:
        from cabi_core.estimate import hours, makespan

        left = [i for i, unit in enumerate(self.units) if not set(unit) <= self.finished]
        if not left:
            return "0 s"
        if self.planned is not None:
            return f"{hours(makespan([self.planned[i] for i in left], self.parallelism))} (--plan rates)"
        fresh = len(self.finished - self.already)
        if not fresh:
            return "after the first cell"
        todo = sum(len(set(self.units[i]) - self.finished - self.already) for i in left)
        return hours((time.monotonic() - self.t0) / fresh * todo)


def _safe(call: Callable[[], Any]) -> Any:
    """Progress is a convenience: an artifact call or an estimate that fails must not fail the grid."""
    try:
        return call()
    except Exception as err:
        run_logger().warning("grid progress: %s: %s", type(err).__name__, err)
        return None


def _already_done(cells: list[CellConfig], root: str) -> set[str]:
    """Ids of the cells whose result is already committed (reading only these cells' stores)."""
    from cabi_core import store
    from cabi_core.plan import cell_id, cell_store

    done: set[str] = set()
    if "://" in root:
        return done
    by_store: dict[str, list[str]] = {}
    for cell in cells:
        by_store.setdefault(cell_store(root, cell.task, cell.seed), []).append(cell_id(cell))
    for path, ids in by_store.items():
        if not Path(path).is_dir():
            continue
        try:
            group = store.open_root(path, mode="r")
            done.update(i for i in ids if f"results/{i}" in group and group[f"results/{i}"].attrs.get("complete"))
        except Exception as err:  # a damaged store is the cell's business; here it only counts as not done
            run_logger().warning("grid progress: %s unreadable (%s)", path, err)
    return done


@dataclass
class Outcome:
    """What the grid collected: each cell's summary or failure, and how many cell runs were retried."""

    progress: GridProgress | None = None
    summaries: list[dict[str, Any]] = field(default_factory=list)
    failures: list[dict[str, Any]] = field(default_factory=list)
    retried: int = 0

    def completed(self, summaries: list[dict[str, Any]]) -> None:
        self.summaries.extend(summaries)
        if self.progress is not None:
            self.progress.record([s["cell_id"] for s in summaries])
        for s in summaries:
            run_logger().info("cell %s done: score %.1f (mean of the last evaluations %.1f); %s", s["label"],
                              s["score"], s["last_mean_score"], self._status())

    def failed(self, unit: list[CellConfig], error: str) -> None:
        """Record the unit's cells as failed: one line each (the error's first line) in the log
        and the table; the rest of the error (what was tried, what to do) once below them."""
        from cabi_core.plan import cell_id

        headline, _, details = error.strip().partition("\n")
        if headline.endswith(":") and ". " in headline:  # "… not found. Tried:" introduces the details
            headline = headline.rsplit(". ", 1)[0] + "."
        for cell in unit:
            self.failures.append({"cell": cell.label, "cell_id": cell_id(cell), "error": headline})
        if self.progress is not None:
            self.progress.record([cell_id(c) for c in unit], failed=True)
        for cell in unit:
            run_logger().error("cell %s failed: %s; %s", cell.label, headline, self._status())
        if details.strip():
            run_logger().info("%s, in full:\n%s", _unit_label(unit), error.strip())

    def _status(self) -> str:
        return self.progress.describe() if self.progress is not None else ""


def _inline_all(units: list[list[CellConfig]], root: str, params: GridParams, parallelism: int,
                outcome: Outcome) -> None:
    """The units as subflows of this run, ``parallelism`` at a time in threads."""
    with ThreadPoolExecutor(max_workers=parallelism) as pool:
        futures = {pool.submit(contextvars.copy_context().run, _inline, unit, root, params, outcome): unit
                   for unit in units}
        for future in as_completed(futures):
            try:
                summaries = future.result()
            except Exception as err:  # one failed cell must not lose the others' results
                outcome.failed(futures[future], f"{type(err).__name__}: {err}")
            else:
                outcome.completed(summaries)


def _inline(unit: list[CellConfig], root: str, params: GridParams, outcome: Outcome) -> list[dict[str, Any]]:
    from flows.single import cell_flow, seeds_flow

    def run() -> list[dict[str, Any]]:
        if len(unit) == 1:
            return [cell_flow(cell=unit[0], root=root, dataset_dir=params.dataset_dir)]
        return seeds_flow(cells=unit, root=root, dataset_dir=params.dataset_dir, precision=params.seed_precision)

    def count() -> None:
        outcome.retried += 1

    return with_retries(run, what=_unit_label(unit), attempts=params.cell_retries + 1, log=run_logger(),
                        on_retry=count)


def _unit_label(unit: list[CellConfig]) -> str:
    return unit[0].label if len(unit) == 1 else f"{unit[0].label} (seeds {[c.seed for c in unit]})"


def _dispatch_all(units: list[list[CellConfig]], root: str, params: GridParams, outcome: Outcome) -> None:
    """One deployment run per unit (a cell, or stacked seeds), all created up front (or
    ``parallelism`` at a time) so every worker on the pool can take one; then one API read per
    ``poll_seconds`` for all of them (not one poller per cell, which is what overloaded a SQLite
    server in the soak). A run that Crashed or was failed by the API is created again, up to
    ``cell_retries`` times; its cached stages make that cheap."""
    from prefect.client.orchestration import get_client
    from prefect.deployments import run_deployment
    from prefect.runtime import flow_run

    from cabi_core.plan import cell_id
    from flows.single import cell_run_name, seeds_run_name

    log = run_logger()
    grid_id = flow_run.get_id() or "local"
    pending: dict[Any, tuple[list[CellConfig], int]] = {}
    adopted = 0

    def submit(unit: list[CellConfig], attempt: int) -> None:
        nonlocal adopted
        if len(unit) == 1:
            name, parameters = params.cell_deployment, {"cell": unit[0].model_dump(mode="json")}
        else:
            name = params.seeds_deployment
            parameters = {"cells": [c.model_dump(mode="json") for c in unit], "precision": params.seed_precision}
        parameters.update(root=root, dataset_dir=params.dataset_dir)
        waiting = in_flight_runs.pop(_parameters_key(parameters), None) if attempt == 0 else None
        if waiting is not None:  # an earlier grid's run of this unit is still queued or running
            pending[waiting.id] = (unit, attempt)
            adopted += 1
            return
        key = "-".join([grid_id, *(cell_id(c) for c in unit), str(attempt)])
        run_name = cell_run_name(unit[0]) if len(unit) == 1 else seeds_run_name(unit)
        run = with_retries(lambda: run_deployment(
            name=name, timeout=0, as_subflow=True, flow_run_name=run_name,
            idempotency_key=key,  # a lost answer cannot create two runs
            parameters=parameters),
            what=f"create the run of {_unit_label(unit)}", log=log)
        _name_tracking_task(client, run, run_name, log)
        pending[run.id] = (unit, attempt)

    queue = list(reversed(units))
    in_flight = params.parallelism or len(units)  # None: every unit's run exists from the start
    with get_client(sync_client=True) as client:
        in_flight_runs = with_retries(
            lambda: _unfinished_runs(client, [params.cell_deployment, params.seeds_deployment]),
            what="read the runs still queued", log=log)
        while queue or pending:
            while queue and len(pending) < in_flight:
                submit(queue.pop(), 0)
            time.sleep(params.poll_seconds)
            runs = with_retries(lambda: _read_runs(client, list(pending)), what="read the cells' runs", log=log)
            for run in runs:
                if run.id in pending and _stuck_pending(run, params.stuck_seconds):
                    run.state = _give_up(client, run, params.stuck_seconds, log)
                if run.state is None or not run.state.is_final() or run.id not in pending:
                    continue
                unit, attempt = pending.pop(run.id)
                if run.state.is_completed():
                    outcome.completed([_cell_summary(cell, root) for cell in unit])
                elif is_transient_state(run.state) and attempt < params.cell_retries:
                    outcome.retried += 1
                    log.warning("%s: run %s ended %s (%s); creating it again", _unit_label(unit), run.name,
                                run.state.name, (run.state.message or "")[:200])
                    submit(unit, attempt + 1)
                    continue
                else:
                    outcome.failed(unit, f"flow run {run.name} ended {run.state.name}: {run.state.message or ''}")
    if adopted:
        log.info("%d units were waited on in runs an earlier grid had left queued or running", adopted)


def _name_tracking_task(client: Any, run: Any, name: str, log: Any) -> None:
    """Prefect tracks a dispatched run in the grid by a task run named after the deployment
    ('cabi-cell/cell-3'); give it the cell's name, as the run itself has."""
    if getattr(run, "parent_task_run_id", None) is None:
        return
    try:
        client.set_task_run_name(run.parent_task_run_id, name)
    except Exception as err:  # a name is a convenience: the grid goes on without it
        log.warning("task run of %s not renamed: %s", name, err)


def _stuck_pending(run: Any, stuck_seconds: float) -> bool:
    """Pending (a worker took the run) for ``stuck_seconds`` without starting: that worker died
    while submitting it, and no heartbeat will ever mark it Crashed."""
    from datetime import datetime, timezone

    state = run.state
    if state is None or not state.is_pending() or state.timestamp is None:
        return False
    return (datetime.now(timezone.utc) - state.timestamp).total_seconds() > stuck_seconds


def _give_up(client: Any, run: Any, stuck_seconds: float, log: Any) -> Any:
    """Mark a stuck run Crashed (so the dashboard says so, and a late start is refused) and
    return that state; the dispatcher then creates the unit's run again."""
    from prefect.states import Crashed

    state = Crashed(message=f"Pending for more than {stuck_seconds:.0f} s: its worker died while submitting it")
    log.warning("run %s: %s", run.name, state.message)
    try:
        client.set_flow_run_state(run.id, state=state, force=True)
    except Exception as err:  # the API busy: the run stays Pending there, the grid goes on anyway
        log.warning("run %s could not be marked Crashed: %s", run.name, err)
    return state


def _parameters_key(parameters: dict[str, Any]) -> str:
    return json.dumps(parameters, sort_keys=True, default=str)


def _unfinished_runs(client: Any, deployments: list[str]) -> dict[str, Any]:
    """Runs of the cell deployments that are still scheduled, pending or running, by their
    parameters: a re-triggered grid (after its own run crashed) waits on these instead of
    creating a second run of the same cell beside each of them."""
    from prefect.client.schemas.filters import (FlowRunFilter, FlowRunFilterDeploymentId, FlowRunFilterState,
                                                FlowRunFilterStateType)
    from prefect.client.schemas.objects import StateType
    from prefect.exceptions import ObjectNotFound

    ids = []
    for name in deployments:
        try:
            ids.append(client.read_deployment_by_name(name).id)
        except ObjectNotFound:  # e.g. the seeds deployment on a server registered before it existed
            continue
    if not ids:
        return {}
    flt = FlowRunFilter(deployment_id=FlowRunFilterDeploymentId(any_=ids), state=FlowRunFilterState(
        type=FlowRunFilterStateType(any_=[StateType.SCHEDULED, StateType.PENDING, StateType.RUNNING])))
    runs, offset = [], 0
    while True:
        page = client.read_flow_runs(flow_run_filter=flt, limit=200, offset=offset)  # the API's page limit
        runs += page
        offset += len(page)
        if len(page) < 200:
            break
    return {_parameters_key(r.parameters): r for r in runs}


def _read_runs(client: Any, ids: list[Any]) -> list[Any]:
    from prefect.client.schemas.filters import FlowRunFilter, FlowRunFilterId

    runs = []
    for start in range(0, len(ids), 200):  # the API's page limit
        chunk = ids[start:start + 200]
        runs += client.read_flow_runs(flow_run_filter=FlowRunFilter(id=FlowRunFilterId(any_=chunk)), limit=200)
    return runs


def _cell_summary(cell: CellConfig, root: str) -> dict[str, Any]:
    """A dispatched cell's summary, read back from the store (the truth), not from Prefect."""
    from cabi_core import store
    from cabi_core.plan import cell_id, cell_store

    group = store.open_root(cell_store(root, cell.task, cell.seed), mode="r")[f"results/{cell_id(cell)}"]
    return dict(group.attrs["summary"])


@dataclass(frozen=True)
class Publication:
    """Where a grid's results go: keyed artifacts and ``<root>/figures/<grid>/`` for a complete
    grid; a grid with failed cells attaches its partial results to its own run only (no key) and
    writes its figures beside, so it never replaces the last complete grid's."""

    name: str
    total: int = 0
    failed: int = 0

    @property
    def complete(self) -> bool:
        return self.failed == 0

    def key(self, kind: str) -> str | None:
        return artifact_key(kind, self.name) if self.complete else None

    def figures(self, root: str) -> Path:
        return Path(root) / "figures" / (self.name if self.complete else f"{self.name}-incomplete")

    def describe(self, what: str) -> str:
        if self.complete:
            return what
        return (f"{what}; INCOMPLETE: {self.failed} of {self.total} cells failed (artifact "
                f"{artifact_key('grid-scores', self.name)} keeps the last complete table)")


def publish_scores(summaries: list[dict[str, Any]], failures: list[dict[str, Any]],
                   publication: Publication) -> list[dict[str, str]]:
    """The grid's score table as a table artifact and a Markdown artifact, and in the log;
    returns its rows."""
    results = pd.DataFrame(summaries)
    table = report.score_table(results) if not results.empty else pd.DataFrame()
    rows = table.reset_index().to_dict(orient="records") if not table.empty else []
    what = "normalised score, mean ± std over seeds (Tables 11–14 layout)"
    create_table_artifact(key=publication.key("grid-scores"), table=rows or [{"dataset": "(no completed cell)"}],
                          description=publication.describe(what))
    md = [f"## CABI grid {publication.name}: normalised scores (mean ± std over seeds)", "", report.markdown(table)]
    if failures:
        md += ["", f"### {len(failures)} failed cells", ""] + [f"- `{f['cell']}`: {f['error']}" for f in failures]
    create_markdown_artifact(key=publication.key("grid-report"), markdown="\n".join(md),
                             description=publication.describe("grid score table"))
    if not table.empty:
        with pd.option_context("display.width", 200, "display.max_columns", 50):
            run_logger().info("grid %s: normalised scores (mean ± std over seeds)\n%s", publication.name,
                              table.to_string())
    return rows


def grid_curves(root: str, summaries: list[dict[str, Any]]) -> tuple[pd.DataFrame, tuple[str, ...]]:
    """The learning curves of exactly these cells, and the settings to draw one line per:
    learner and method, plus k, η and preset where one learner/method holds several values."""
    curves = report.cell_curves(root)
    curves = curves[curves["cell_id"].isin({s["cell_id"] for s in summaries})]
    varying = tuple(c for c in ("k", "eta", "preset")
                    if not curves.empty and (curves.groupby(["task", "base", "method"])[c].nunique(dropna=False) > 1).any())
    return curves, ("base", "method", *varying)


def publish_figures(root: str, summaries: list[dict[str, Any]], publication: Publication) -> list[str]:
    """Learning curves of the grid's own cells and, with RiskWorld cells, the Figure 4 panels and
    region table; PNGs (and the curves as CSV) under :meth:`Publication.figures` and one Markdown
    artifact that embeds them."""
    if not summaries or "://" in root:
        return []
    out = publication.figures(root)
    out.mkdir(parents=True, exist_ok=True)
    curves, by = grid_curves(root, summaries)
    curves.to_csv(out / "learning_curves.csv", index=False)
    written = [p for p in [report.plot_learning_curves(curves, out / "learning_curves.png", by=by)] if p]
    md = [f"## Learning curves of grid {publication.name} (mean ± std over seeds; n = seeds)", ""]
    md += [f"![learning curves]({_data_uri(p)})" for p in written]
    riskworld = [s for s in summaries if s["task"] == "riskworld-random"]
    if riskworld:
        figure, table = riskworld_study(riskworld, out)
        written.append(figure)
        md += ["", "## RiskWorld (Figure 4): imagined samples per method", "", f"![riskworld]({_data_uri(figure)})",
               "", report.markdown(table)]
        create_table_artifact(key=publication.key("riskworld-study"),
                              table=table.reset_index().to_dict(orient="records"),
                              description=publication.describe(
                                  "RiskWorld: shares of imagined s' in danger / outside, true errors"))
    md += ["", "Files: " + ", ".join(f"`{p}`" for p in written)]
    create_markdown_artifact(key=publication.key("grid-figures"), markdown="\n".join(md),
                             description=publication.describe("grid figures"))
    return [str(p) for p in written]


def riskworld_study(summaries: list[dict[str, Any]], out: Path) -> tuple[Path, pd.DataFrame]:
    """Figure 4 from the committed buffers of the lowest seed, and the per-method table over all."""
    from cabi_core import store
    from cabi_core.figures import riskworld_figure
    from cabi_core.metrics import riskworld_stats

    rows, panels = [], {}
    first_seed = min(s["seed"] for s in summaries)
    for s in summaries:
        if not s.get("imagine_group"):
            continue
        group = store.open_root(s["store"], mode="r")[s["imagine_group"]]
        method = _method_label(group.attrs["config"])
        buffer = store.read_transitions(group)
        rows.append({"method": method, "seed": s["seed"], **riskworld_stats(buffer)})
        if s["seed"] == first_seed:
            panels[method] = buffer
    data_root = store.open_root(str(Path(summaries[0]["store"]).parent / "data.zarr"), mode="r")
    for name in data_root["dataset"].group_keys():
        panels = {"dataset": store.read_transitions(data_root[f"dataset/{name}"]), **panels}
        break
    order = [m for m in ("dataset", "forward", "reverse", "bomi", "cabi") if m in panels]
    figure = riskworld_figure({m: panels[m] for m in order}, out / "riskworld.png")
    table = pd.DataFrame(rows).groupby("method").mean(numeric_only=True).drop(columns="seed")
    return figure, table


def _method_label(config: dict[str, Any]) -> str:
    return f"ev{config['keep_percent']:g}" if config["method"] == "ev" else config["method"]


def _data_uri(path: Path) -> str:
    import base64

    return "data:image/png;base64," + base64.b64encode(Path(path).read_bytes()).decode()


def print_plan(params: GridParams) -> int:
    """The ``--plan`` dry run: no server, no stage; rates cached under the root."""
    from cabi_core.estimate import hours, plan
    from cabi_core.report import cell_results
    from flows.single import default_root

    root = params.root or default_root()
    done = set(cell_results(root)["cell_id"]) if Path(root).is_dir() else set()
    slots = params.parallelism or (os.cpu_count() or 1)
    result = plan(params.cells(), parallelism=slots, dataset_dir=params.dataset_dir,
                  cache=Path(root) / "estimates" / "rates.json", done=done, units=params.units(),
                  precision=params.seed_precision)
    frame = pd.DataFrame([{"cell": e.label, "rows": e.rows, **{k: v / 60 for k, v in e.stages.items()},
                           "total_h": e.seconds / 3600, "status": "done" if e.done else "to run"}
                          for e in result["cells"]])
    with pd.option_context("display.width", 200, "display.max_columns", 30, "display.max_rows", 500):
        print("minutes per stage (upper bounds: early stopping and short episodes only shorten them)")
        print(frame.round(2).to_string(index=False))
    print(f"\n{len(result['cells'])} cells, {sum(e.done for e in result['cells'])} done; "
          f"{hours(result['cpu_seconds'])} of cell time; {slots} cells at a time → about "
          f"{hours(result['wall_seconds'])} wall on {result['hardware']['cpu']}")
    print(json.dumps({"cells": len(result["cells"]), "cpu_seconds": result["cpu_seconds"],
                      "wall_seconds": result["wall_seconds"], "parallelism": slots}))
    return 0


def _learner_pairs(items: list[str]) -> dict[str, str]:
    pairs = {}
    for item in items:
        name, sep, base = item.partition("=")
        if not sep:
            raise ValueError(f"--learner {item!r}: expected DATASET=BASE, e.g. door-human=iql")
        pairs[name] = base
    return pairs


def main(argv: list[str] | None = None) -> int:
    from deployments.register import GRID_DEPLOYMENTS

    p = argparse.ArgumentParser(prog="python -m flows.grid", description=__doc__.split("\n\n")[0])
    p.add_argument("--deployment", choices=sorted(GRID_DEPLOYMENTS),
                   help="start from that deployment's parameters (the flags below change them)")
    p.add_argument("--datasets", nargs="+", help="names or groups (default: paper)")
    p.add_argument("--seeds", nargs="+", type=int, help="default: 0 1 2 3 4")
    p.add_argument("--base", choices=["td3_bc", "bcq", "iql"])
    p.add_argument("--learner", action="append", metavar="DATASET=BASE", help="a dataset's own base learner")
    p.add_argument("--methods", nargs="+", help="default: cabi")
    p.add_argument("--preset", choices=list(PRESETS), help="default: paper")
    p.add_argument("--k", nargs="+", type=float)
    p.add_argument("--eta", nargs="+", type=float)
    p.add_argument("--horizon", type=int)
    p.add_argument("--root")
    p.add_argument("--dataset-dir")
    p.add_argument("--parallelism", type=int)
    p.add_argument("--mode", choices=["inline", "dispatch"])
    p.add_argument("--seed-layout", choices=["single", "stacked"],
                   help="stacked: the seeds of one dataset and method train together (TD3_BC, IQL)")
    p.add_argument("--seed-precision", choices=["fp32", "bf16"])
    p.add_argument("--plan", action="store_true",
                   help="dry run: print each cell's estimated time and the grid's, from rates measured here")
    a = p.parse_args(argv)
    try:
        given = {k: v for k, v in vars(a).items() if v is not None and k in GridParams.model_fields}
        if a.learner:
            given["learners"] = _learner_pairs(a.learner)
        start = dict(GRID_DEPLOYMENTS[a.deployment][1]) if a.deployment else {}
        params = GridParams(**{**start, **given})
    except ValidationError as err:
        print(f"error: {one_line(err)}", file=sys.stderr)
        return 2
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    import torch

    torch.set_num_threads(1)
    if a.plan:
        return print_plan(params)
    from flows.server import ServerUnreachable, which_server

    try:
        print(which_server(), file=sys.stderr)
    except ServerUnreachable as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    state = grid_flow(**params.model_dump(), return_state=True)
    if not state.is_completed():
        print(f"error: {state.message}", file=sys.stderr)
        return 1
    out = state.result()
    print(json.dumps({"cells": out["cells"], "grid": out["grid"], "root": out["root"], "table": out["table"]}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
