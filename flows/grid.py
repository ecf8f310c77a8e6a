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
machines, with more seeds) computes only what is missing. The run ends with the score table
(mean ± std over seeds, per dataset, totals: the shape of the paper's Tables 11–14) as a table
artifact ``grid-scores`` and a Markdown artifact, and it fails if any cell failed.
"""

from __future__ import annotations

import argparse
import contextvars
import itertools
import json
import os
import sys
import time
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path
from collections.abc import Callable
from typing import Any, Literal

import pandas as pd
from prefect import flow
from prefect.artifacts import create_markdown_artifact, create_progress_artifact, create_table_artifact, update_progress_artifact
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from cabi_core import report
from cabi_core.config import PRESETS, Base, CellConfig, CellRequest, Preset
from flows.transient import is_transient_state, with_retries
from tasks.reporting import run_logger

DATASET_GROUPS = {"paper", "mujoco", "adroit"}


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

    datasets: list[str] = Field(["paper"], min_length=1, description="names or groups: paper, mujoco, adroit")
    seeds: list[int] = Field([0, 1, 2, 3, 4], min_length=1)
    base: Base | None = Field(None, description="None: the paper's per-domain learner")
    learners: dict[str, Base] = Field(default_factory=dict,
                                      description="per-dataset base learner, over base (e.g. door-human: iql)")
    methods: list[str] = Field(["cabi"], min_length=1)
    preset: Preset = "paper"
    k: list[float] | None = Field(None, description="k values to sweep (None: the method's default)")
    eta: list[float] | None = Field(None, description="η values to sweep (None: Table 7)")
    horizon: int | None = Field(None, ge=1)
    overrides: dict[str, Any] = Field(default_factory=dict)
    root: str | None = Field(None, description="artefact root (None: $CABI_ROOT or the user data dir)")
    dataset_dir: str | None = None
    parallelism: int | None = Field(None, ge=1, description="cells at a time (inline default: cores)")
    mode: Literal["inline", "dispatch"] = "inline"
    cell_deployment: str = "cabi-cell/cell"
    cell_retries: int = Field(2, ge=0, description="new runs for a cell whose run Crashed or was failed by the API")
    poll_seconds: float = Field(10.0, gt=0, le=600, description="dispatch: how often the cells' runs are read")
    stuck_seconds: float = Field(600.0, gt=0, description="dispatch: a run Pending this long (its worker died "
                                 "while submitting it) is given up and created again")
    seed_layout: Literal["single", "stacked"] = Field(
        "single", description="stacked: the seeds of one dataset and method train together (TD3_BC, IQL)")
    seed_precision: Literal["fp32", "bf16"] = Field("fp32", description="the stacked learners' precision")
    seeds_deployment: str = "cabi-seeds/seeds"

    @field_validator("seeds")
    @classmethod
    def _non_negative(cls, seeds: list[int]) -> list[int]:
        if any(s < 0 for s in seeds):
            raise ValueError("seeds must be >= 0")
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
    datasets: list[str] = ["paper"],  # noqa: B006 (Prefect parameters; never mutated)
    seeds: list[int] = [0, 1, 2, 3, 4],  # noqa: B006
    base: Base | None = None,
    learners: dict[str, Base] | None = None,
    methods: list[str] = ["cabi"],  # noqa: B006
    preset: Preset = "paper",
    k: list[float] | None = None,
    eta: list[float] | None = None,
    horizon: int | None = None,
    overrides: dict[str, Any] | None = None,
    root: str | None = None,
    dataset_dir: str | None = None,
    parallelism: int | None = None,
    mode: Literal["inline", "dispatch"] = "inline",
    cell_deployment: str = "cabi-cell/cell",
    cell_retries: int = 2,
    poll_seconds: float = 10.0,
    stuck_seconds: float = 600.0,
    seed_layout: Literal["single", "stacked"] = "single",
    seed_precision: Literal["fp32", "bf16"] = "fp32",
    seeds_deployment: str = "cabi-seeds/seeds",
) -> dict[str, Any]:
    """The grid. Each argument is a top-level flow parameter (so ``prefect deployment run
    cabi/smoke --param seeds='[0, 1]'`` changes only the seeds); together they are validated as
    one :class:`GridParams` before any cell starts."""
    params = GridParams(datasets=datasets, seeds=seeds, base=base, learners=learners or {}, methods=methods,
                        preset=preset, k=k,
                        eta=eta, horizon=horizon, overrides=overrides or {}, root=root,
                        dataset_dir=dataset_dir, parallelism=parallelism, mode=mode,
                        cell_deployment=cell_deployment, cell_retries=cell_retries, poll_seconds=poll_seconds,
                        stuck_seconds=stuck_seconds, seed_layout=seed_layout, seed_precision=seed_precision, seeds_deployment=seeds_deployment)
    return run_grid(params)


def run_grid(params: GridParams) -> dict[str, Any]:
    from flows.single import check_root, default_root

    root = check_root(params.root or default_root())
    cells = params.cells()
    log = run_logger()
    parallelism = params.parallelism or (len(cells) if params.mode == "dispatch" else (os.cpu_count() or 1))
    log.info("%d cells (%s mode, %d at a time) under %s", len(cells), params.mode, parallelism, root)
    progress = create_progress_artifact(0.0, key="grid-progress", description=f"{len(cells)} cells")
    outcome = Outcome()

    def finished() -> None:
        update_progress_artifact(progress, 100.0 * (len(outcome.summaries) + len(outcome.failures)) / len(cells))

    units = params.units()
    if len(units) < len(cells):
        log.info("%d cells in %d flows (seeds stacked, %s)", len(cells), len(units), params.seed_precision)
    if params.mode == "dispatch":
        _dispatch_all(units, root, params, outcome, finished)
    else:
        _inline_all(units, root, params, min(parallelism, len(units)), outcome, finished)
    table = publish_scores(outcome.summaries, outcome.failures)
    publish_figures(root, outcome.summaries)
    if outcome.retried:
        log.info("%d cell runs were retried after an orchestration fault", outcome.retried)
    if outcome.failures:
        raise RuntimeError(f"{len(outcome.failures)} of {len(cells)} cells failed: "
                           + "; ".join(f"{f['cell']}: {f['error']}" for f in outcome.failures[:5]))
    return {"cells": len(cells), "root": root, "scores": outcome.summaries, "table": table,
            "retried": outcome.retried}


@dataclass
class Outcome:
    """What the grid collected: each cell's summary or failure, and how many cell runs were retried."""

    summaries: list[dict[str, Any]] = field(default_factory=list)
    failures: list[dict[str, Any]] = field(default_factory=list)
    retried: int = 0

    def failed(self, unit: list[CellConfig], error: str) -> None:
        for cell in unit:
            self.failures.append({"cell": cell.label, "error": error})
            run_logger().error("cell %s failed: %s", cell.label, error)


def _inline_all(units: list[list[CellConfig]], root: str, params: GridParams, parallelism: int,
                outcome: Outcome, finished: Callable[[], None]) -> None:
    """The units as subflows of this run, ``parallelism`` at a time in threads."""
    with ThreadPoolExecutor(max_workers=parallelism) as pool:
        futures = {pool.submit(contextvars.copy_context().run, _inline, unit, root, params, outcome): unit
                   for unit in units}
        for future in as_completed(futures):
            try:
                outcome.summaries.extend(future.result())
            except Exception as err:  # one failed cell must not lose the others' results
                outcome.failed(futures[future], f"{type(err).__name__}: {err}")
            finished()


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


def _dispatch_all(units: list[list[CellConfig]], root: str, params: GridParams, outcome: Outcome,
                  finished: Callable[[], None]) -> None:
    """One deployment run per unit (a cell, or stacked seeds), all created up front (or
    ``parallelism`` at a time) so every worker on the pool can take one; then one API read per
    ``poll_seconds`` for all of them (not one poller per cell, which is what overloaded a SQLite
    server in the soak). A run that Crashed or was failed by the API is created again, up to
    ``cell_retries`` times; its cached stages make that cheap."""
    from prefect.client.orchestration import get_client
    from prefect.deployments import run_deployment
    from prefect.runtime import flow_run

    from cabi_core.plan import cell_id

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
        run = with_retries(lambda: run_deployment(
            name=name, timeout=0, as_subflow=True,
            idempotency_key=key,  # a lost answer cannot create two runs
            parameters=parameters),
            what=f"create the run of {_unit_label(unit)}", log=log)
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
                    outcome.summaries.extend(_cell_summary(cell, root) for cell in unit)
                elif is_transient_state(run.state) and attempt < params.cell_retries:
                    outcome.retried += 1
                    log.warning("%s: run %s ended %s (%s); creating it again", _unit_label(unit), run.name,
                                run.state.name, (run.state.message or "")[:200])
                    submit(unit, attempt + 1)
                    continue
                else:
                    outcome.failed(unit, f"flow run {run.name} ended {run.state.name}: {run.state.message or ''}")
                finished()
    if adopted:
        log.info("%d units were waited on in runs an earlier grid had left queued or running", adopted)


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


def publish_scores(summaries: list[dict[str, Any]], failures: list[dict[str, Any]]) -> list[dict[str, str]]:
    """The grid's score table as a table artifact and a Markdown artifact; returns its rows."""
    results = pd.DataFrame(summaries)
    table = report.score_table(results) if not results.empty else pd.DataFrame()
    rows = table.reset_index().to_dict(orient="records") if not table.empty else []
    create_table_artifact(key="grid-scores", table=rows or [{"dataset": "(no completed cell)"}],
                          description="normalised score, mean ± std over seeds (Tables 11–14 layout)")
    md = ["## CABI grid: normalised scores (mean ± std over seeds)", "", report.markdown(table)]
    if failures:
        md += ["", f"### {len(failures)} failed cells", ""] + [f"- `{f['cell']}`: {f['error']}" for f in failures]
    create_markdown_artifact(key="grid-report", markdown="\n".join(md), description="grid score table")
    return rows


def publish_figures(root: str, summaries: list[dict[str, Any]]) -> list[str]:
    """Learning curves of the grid's datasets and, with RiskWorld cells, the Figure 4 panels and
    region table; PNGs under ``<root>/figures/`` and one Markdown artifact that embeds them."""
    if not summaries or "://" in root:
        return []
    out = Path(root) / "figures"
    out.mkdir(parents=True, exist_ok=True)
    tasks = sorted({s["task"] for s in summaries})
    curves = report.learning_curves(root)
    curves = curves[curves["task"].isin(tasks)]
    written = [p for p in [report.plot_learning_curves(curves, out / "learning_curves.png")] if p]
    md = ["## Learning curves (mean ± std over seeds)", ""]
    md += [f"![learning curves]({_data_uri(p)})" for p in written]
    riskworld = [s for s in summaries if s["task"] == "riskworld-random"]
    if riskworld:
        figure, table = riskworld_study(riskworld, out)
        written.append(figure)
        md += ["", "## RiskWorld (Figure 4): imagined samples per method", "", f"![riskworld]({_data_uri(figure)})",
               "", report.markdown(table)]
        create_table_artifact(key="riskworld-study", table=table.reset_index().to_dict(orient="records"),
                              description="RiskWorld: shares of imagined s' in danger / outside, true errors")
    md += ["", "Files: " + ", ".join(f"`{p}`" for p in written)]
    create_markdown_artifact(key="grid-figures", markdown="\n".join(md), description="grid figures")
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
    except (ValidationError, ValueError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    import torch

    torch.set_num_threads(1)
    if a.plan:
        return print_plan(params)
    out = grid_flow(**params.model_dump())
    print(json.dumps({"cells": out["cells"], "root": out["root"], "table": out["table"]}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
