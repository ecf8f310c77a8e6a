"""What a grid has collected and how far it is: each cell's summary or failure, cells done /
total and an ETA, in the grid's log and its ``grid-progress-<grid>`` artifact."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from prefect.artifacts import create_progress_artifact, update_progress_artifact

from cabi_core.pipeline.config import CellConfig
from cabi_core.pipeline.layout import cell_id, cell_store
from cabi_core.storage import store
from cabi_core.storage.objectstore import StorePath
from flows.grid.parameters import GridParams
from flows.grid.pricing import cached_unit_seconds, hours, makespan, rates_cache
from tasks.run_log import artifact_key, run_logger


def unit_label(unit: list[CellConfig]) -> str:
    """A unit's name in the log: the cell's label, with the seeds when they train together."""
    return unit[0].label if len(unit) == 1 else f"{unit[0].label} (seeds {[c.seed for c in unit]})"


class GridProgress:
    """Cells done / total and an ETA, in the grid's log and its progress artifact. The ETA comes
    from the ``--plan`` rates when every one is already measured (cached under the root), else
    from the wall time per cell finished so far (cells already in the store not counted).

    With plan rates, a unit's clock starts when it starts to run (``began``: inline when a thread
    takes it up, dispatched when a poll first finds its run Running on a worker): a unit in flight
    is owed its plan less the time it has run, so the ETA falls as the last units near their end
    instead of standing at their whole price; a unit past its plan is owed nothing and named."""

    def __init__(
        self,
        units: list[list[CellConfig]],
        parallelism: int,
        key: str | None,
        planned: list[float] | None,
        already: set[str],
    ) -> None:
        """``key``: the progress artifact's (None: no artifact); ``planned``: each unit's estimated
        seconds (None: none cached); ``already``: ids of cells committed before the grid began."""
        self.units = [[cell_id(c) for c in unit] for unit in units]
        self.index = {tuple(ids): i for i, ids in enumerate(self.units)}  # a unit's cells -> its place
        self.total = sum(len(u) for u in units)
        self.parallelism, self.planned, self.already = parallelism, planned, already
        self.finished: set[str] = set()
        self.started: dict[int, float] = {}  # unit index -> monotonic time it started to run
        self.failed = 0
        self.t0 = time.monotonic()
        self.artifact = None
        if key is not None:
            self.artifact = _safe(lambda: create_progress_artifact(0.0, key=key, description=self.describe()))

    @classmethod
    def start(
        cls, units: list[list[CellConfig]], root: str, params: GridParams, parallelism: int, name: str
    ) -> GridProgress:
        already = _already_done([c for u in units for c in u], root)
        planned = _safe(
            lambda: cached_unit_seconds(units, rates_cache(), params.dataset_dir, params.seed_precision, done=already)
        )
        return cls(units, parallelism, artifact_key("grid-progress", name), planned, already)

    def began(self, ids: list[str]) -> None:
        """The unit of these cells started to run; a retry of it keeps its first start."""
        unit = self.index.get(tuple(ids))
        if unit is not None:
            self.started.setdefault(unit, time.monotonic())

    def record(self, ids: list[str], failed: bool = False) -> None:
        self.finished.update(ids)
        self.failed += len(ids) if failed else 0
        artifact = self.artifact
        if artifact is not None:
            _safe(
                lambda: update_progress_artifact(
                    artifact, 100.0 * len(self.finished) / max(self.total, 1), description=self.describe()
                )
            )

    def describe(self) -> str:
        failed = f", {self.failed} failed" if self.failed else ""
        return f"{len(self.finished)} / {self.total} cells done{failed}, ETA {self.eta()}"

    def eta(self) -> str:
        left = [i for i, unit in enumerate(self.units) if not set(unit) <= self.finished]
        if not left:
            return "0 s"
        if self.planned is not None:
            return self._planned_eta(self.planned, left)
        fresh = len(self.finished - self.already)
        if not fresh:
            return "after the first cell"
        todo = sum(len(set(self.units[i]) - self.finished - self.already) for i in left)
        return hours((time.monotonic() - self.t0) / fresh * todo)

    def _planned_eta(self, planned: list[float], left: list[int]) -> str:
        now = time.monotonic()
        owed = {i: planned[i] - (now - self.started[i]) for i in left if i in self.started}
        waiting = [planned[i] for i in left if i not in self.started]
        wall = makespan(waiting, self.parallelism, busy=[max(s, 0.0) for s in owed.values()])
        late = sum(s < 0 for s in owed.values())
        past = f", {late} unit{'s' if late > 1 else ''} past {'their' if late > 1 else 'its'} plan" if late else ""
        return f"{hours(wall)} (--plan rates{past})"


def _safe(call: Callable[[], Any]) -> Any:
    """Progress is a convenience: an artifact call or an estimate that fails must not fail the grid."""
    try:
        return call()
    except Exception as err:
        run_logger().warning("grid progress: %s: %s", type(err).__name__, err)
        return None


def _already_done(cells: list[CellConfig], root: str) -> set[str]:
    """Ids of the cells whose result is already committed (reading only these cells' stores)."""
    done: set[str] = set()
    by_store: dict[str, list[str]] = {}
    for cell in cells:
        by_store.setdefault(cell_store(root, cell.task, cell.seed), []).append(cell_id(cell))
    for path, ids in by_store.items():
        if not StorePath(path).exists():
            continue
        try:
            group = store.open_root(path, mode="r")
            done.update(i for i in ids if store.is_complete(group, f"results/{i}"))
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
    on_scores: Callable[[list[dict[str, Any]]], None] | None = None  # every summary so far, as cells finish

    def began(self, unit: list[CellConfig]) -> None:
        if self.progress is not None:
            self.progress.began([cell_id(c) for c in unit])

    def completed(self, summaries: list[dict[str, Any]]) -> None:
        self.summaries.extend(summaries)
        if self.progress is not None:
            self.progress.record([s["cell_id"] for s in summaries])
        if self.on_scores is not None:
            self.on_scores(list(self.summaries))
        for s in summaries:
            run_logger().info(
                "cell %s done: score %.1f (mean of the last evaluations %.1f); %s",
                s["label"],
                s["score"],
                s["last_mean_score"],
                self._status(),
            )

    def failed(self, unit: list[CellConfig], error: str) -> None:
        """Record the unit's cells as failed: one line each (the error's first line) in the log
        and the table; the rest of the error (what was tried, what to do) once below them."""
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
            run_logger().info("%s, in full:\n%s", unit_label(unit), error.strip())

    def _status(self) -> str:
        return self.progress.describe() if self.progress is not None else ""
