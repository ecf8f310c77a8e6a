"""What a grid publishes: as cells finish, their scores in the paper's layout (a Markdown
artifact); when it ends, the score table (Tables 11–14 layout) as table and Markdown artifacts
and in the log, and its figures (learning curves; Figure 4 and the region table for
RiskWorld cells) under ``<root>/figures/<grid>/`` and as one Markdown artifact.

A grid with failed cells attaches its partial results to its own run only (no artifact key) and
writes its figures beside the complete grid's, so it never replaces the last complete table.
"""

from __future__ import annotations

import base64
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pandas as pd
from prefect.artifacts import create_markdown_artifact, create_table_artifact

from cabi_core.methods import method_label
from cabi_core.pipeline.layout import join
from cabi_core.reporting import study_data, tables
from cabi_core.reporting.riskworld import figure_and_table
from cabi_core.storage import objectstore, store
from cabi_core.storage.objectstore import StorePath
from tasks.run_log import artifact_key, run_logger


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

    def figures(self, root: str) -> str:
        """``<root>/figures/<grid>`` (``…-incomplete`` for a grid with failed cells), a path or a URL."""
        return join(root, "figures", self.name if self.complete else f"{self.name}-incomplete")

    def describe(self, what: str) -> str:
        if self.complete:
            return what
        return (
            f"{what}; INCOMPLETE: {self.failed} of {self.total} cells failed (artifact "
            f"{artifact_key('grid-scores', self.name)} keeps the last complete table)"
        )


def publish_scores(
    summaries: list[dict[str, Any]], failures: list[dict[str, Any]], publication: Publication
) -> list[dict[str, str]]:
    """The grid's score table as a table artifact and a Markdown artifact, and in the log;
    returns its rows."""
    results = pd.DataFrame(summaries)
    table = tables.score_table(results) if not results.empty else pd.DataFrame()
    rows = table.reset_index().to_dict(orient="records") if not table.empty else []
    what = "normalised score, mean ± std over seeds (Tables 11–14 layout)"
    create_table_artifact(
        key=publication.key("grid-scores"),
        table=rows or [{"dataset": "(no completed cell)"}],
        description=publication.describe(what),
    )
    md = [f"## CABI grid {publication.name}: normalised scores (mean ± std over seeds)", "", tables.markdown(table)]
    if failures:
        md += ["", f"### {len(failures)} failed cells", ""] + [f"- `{f['cell']}`: {f['error']}" for f in failures]
    create_markdown_artifact(
        key=publication.key("grid-report"), markdown="\n".join(md), description=publication.describe("grid score table")
    )
    if not table.empty:
        with pd.option_context("display.width", 200, "display.max_columns", 50):
            run_logger().info(
                "grid %s: normalised scores (mean ± std over seeds)\n%s", publication.name, table.to_string()
            )
    return rows


def publish_paper_layout(root: str, summaries: list[dict[str, Any]], name: str) -> None:
    """The scores so far in the paper's layout (one row per dataset and learner: X, CABI+X,
    BOMI+X and any other method or k, Δ, the exact permutation p, the seeds, the paper's row, the
    data's source), and Table 6's layout where the grid sweeps k: a new version of the grid's
    ``grid-paper-<grid>`` artifact each time cells finish. A convenience: a failure is logged."""
    try:
        cells = pd.DataFrame(summaries)
        if cells.empty:
            return
        sources = tables.data_sources(root)
        md = [
            f"## CABI grid {name}: {len(cells)} cells done, in the paper's layout",
            "",
            "X is the learner alone (method none or k = 0), CABI+X k = 20, BOMI+X k = 100; p: the exact "
            "permutation test of CABI+X against X over seeds (once both have two).",
            "",
            tables.markdown(study_data.arms_table(cells, sources)),
        ]
        sweep = study_data.k_sweep(cells, sources)
        if not sweep.empty:
            md += ["", "### The k sweep (Table 6), beside the paper's row", "", tables.markdown(sweep)]
        create_markdown_artifact(
            key=artifact_key("grid-paper", name), markdown="\n".join(md), description=f"{len(cells)} cells done"
        )
    except Exception as err:  # the grid's cells matter more than its dashboard table
        run_logger().warning("grid %s: the paper-layout table was not published (%s)", name, err)


def grid_curves(root: str, summaries: list[dict[str, Any]]) -> tuple[pd.DataFrame, tuple[str, ...]]:
    """The learning curves of exactly these cells, and the settings to draw one line per:
    learner and method, plus k, η and preset where one learner/method holds several values."""
    curves = tables.cell_curves(root)
    curves = curves[curves["cell_id"].isin({s["cell_id"] for s in summaries})]
    varying = tuple(
        c
        for c in ("k", "eta", "preset")
        if not curves.empty and (curves.groupby(["task", "base", "method"])[c].nunique(dropna=False) > 1).any()
    )
    return curves, ("base", "method", *varying)


def publish_figures(root: str, summaries: list[dict[str, Any]], publication: Publication) -> list[str]:
    """Learning curves of the grid's own cells and, with RiskWorld cells, the Figure 4 panels and
    region table; PNGs (and the curves as CSV) under :meth:`Publication.figures` and one Markdown
    artifact that embeds them. On an object-store root they are drawn in a temporary folder and
    uploaded there."""
    if not summaries:
        return []
    target = publication.figures(root)
    if not objectstore.is_remote(root):
        Path(target).mkdir(parents=True, exist_ok=True)
        return [str(p) for p in _draw_figures(root, summaries, publication, Path(target), target)]
    with tempfile.TemporaryDirectory() as tmp:
        written = _draw_figures(root, summaries, publication, Path(tmp), target)
        objectstore.filesystem(root).put(f"{tmp}/", f"{target}/", recursive=True)
    return [f"{target}/{p.name}" for p in written]


def _draw_figures(
    root: str, summaries: list[dict[str, Any]], publication: Publication, out: Path, shown: str
) -> list[Path]:
    """Draw the figures into ``out`` and publish the artifact naming them under ``shown``."""
    curves, by = grid_curves(root, summaries)
    curves.to_csv(out / "learning_curves.csv", index=False)
    written = [p for p in [tables.plot_learning_curves(curves, out / "learning_curves.png", by=by)] if p]
    md = [f"## Learning curves of grid {publication.name} (mean ± std over seeds; n = seeds)", ""]
    md += [f"![learning curves]({_data_uri(p)})" for p in written]
    riskworld = [s for s in summaries if s["task"] == "riskworld-random"]
    if riskworld:
        figure, table = riskworld_study(riskworld, out)
        written.append(figure)
        md += [
            "",
            "## RiskWorld (Figure 4): imagined samples per method",
            "",
            f"![riskworld]({_data_uri(figure)})",
            "",
            tables.markdown(table),
        ]
        create_table_artifact(
            key=publication.key("riskworld-study"),
            table=table.reset_index().to_dict(orient="records"),
            description=publication.describe("RiskWorld: shares of imagined s' in danger / outside, true errors"),
        )
    md += ["", "Files: " + ", ".join(f"`{shown}/{Path(p).name}`" for p in written)]
    create_markdown_artifact(
        key=publication.key("grid-figures"), markdown="\n".join(md), description=publication.describe("grid figures")
    )
    return [Path(p) for p in written]


def riskworld_study(summaries: list[dict[str, Any]], out: Path) -> tuple[Path, pd.DataFrame]:
    """The RiskWorld study's figure and table (:func:`cabi_core.reporting.riskworld.figure_and_table`) from the
    grid's RiskWorld cells: the panels of the lowest seed, the table's mean per method over seeds."""
    data_root = store.open_root(str(StorePath(summaries[0]["store"]).parent / "data.zarr"), mode="r")
    dataset = next(
        (store.read_transitions(data_root[f"dataset/{name}"]) for name in data_root["dataset"].group_keys()), None
    )
    buffers = {s["seed"]: ({} if dataset is None else {"dataset": dataset}) for s in summaries}
    for s in summaries:
        if s.get("imagine_group"):
            group = store.open_root(s["store"], mode="r")[s["imagine_group"]]
            config = group.attrs["config"]
            buffers[s["seed"]][method_label(config["method"], config.get("keep_percent"))] = store.read_transitions(
                group
            )
    figure, table = figure_and_table(buffers, out)
    return figure, table.groupby("method").mean(numeric_only=True).drop(columns="seed")


def _data_uri(path: Path) -> str:
    return "data:image/png;base64," + base64.b64encode(Path(path).read_bytes()).decode()
