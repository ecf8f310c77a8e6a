"""Reports from the store: score tables, the k sweep, disagreement per horizon, learning curves.

    python -m flows.report --root DIR [--out DIR] [--results docs/results.md]

Reads only committed groups under ``--root`` and writes to ``--out`` (default ``<root>/report``):
``scores.csv``/``scores.md`` (Tables 11–14: mean ± std over seeds per dataset, Total row),
``comparison.csv``/``.md`` (per dataset and learner: X alone against CABI+X, the difference with
an exact permutation p-value, the paper's numbers and the data's source), ``k_sweep.csv``/``.md``
(Table 6), ``eta_grid.csv``/``.md``, ``disagreement.csv``/``.md`` (Table 9 by the appendix's
Definition D.2, ‖s − s̃‖² summed over dimensions + (r − r̃)², recomputed from each cell's models
on 5·10⁴ start states, with the stored buffers' mean over dimensions beside it as ``*_mean_dim``), ``prediction_error.csv``/``.md`` (Table 8 as the paper
defines it: each ensemble's one-step error against the dataset, alone and on the rows the double
check admits), ``model_error.csv``/``.md`` (our true-simulator analog: one-step error of the kept
imagined samples against the simulator, MuJoCo and RiskWorld), ``data_sources.csv``,
``imagined_stats.csv`` (per buffer, direction and step: samples, disagreement, variance),
``cells.csv`` (every cell result), ``learning_curves.png`` / ``learning_curves.csv`` and, where
cells recorded an episode (``--record-episode``), ``episodes/*.gif`` with ``episodes/episodes.md``.
``--export STEM`` writes the study's results as data: ``STEM-cells.csv`` (per cell: settings,
final score, data source, the elites' hold-out MSE, code version, hardware) and
``STEM-evaluations.csv`` (per evaluation), added to the files already at STEM (the cells the
store does not hold keep their rows; ``--replace`` writes the store's only); ``--from-files STEM --results FILE`` writes the study's
page from those two files alone, without the store (``cabi_core.reporting.study_data``).
``--results FILE`` with ``--root`` writes a study's results page there (``cabi_core.reporting.results_page``: X alone
against CABI+X beside the paper, Tables 8 and 9, budgets and stage times) with its learning-curve
figure beside it. Plain Python: no Prefect server is started.
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
from pathlib import Path

import pandas as pd

from cabi_core.reporting import beside_paper, cell_page, study_data, tables
from cabi_core.reporting.results_page import write_results
from cabi_core.storage import objectstore


def build_report(
    root: str | Path, out: str | Path | None = None, export: str | Path | None = None, keep: bool = True
) -> dict[str, str]:
    """The report of a local root (into ``<root>/report`` by default) or an ``s3://`` root (read
    from the bucket; written into ``--out``, by default ``./report``, a local folder); with
    ``export``, the study's files too (``--export``), from the same model tables."""
    if objectstore.is_remote(str(root)):
        try:
            objectstore.check_root(str(root))
        except objectstore.RootError as err:
            raise FileNotFoundError(str(err)) from None
        out = Path(out) if out else Path("report")
    else:
        root = Path(root)
        if not root.is_dir():
            raise FileNotFoundError(f"artefact root {root} does not exist")
        out = Path(out) if out else root / "report"
    if next(iter(tables.iter_cell_stores(root)), None) is None:
        raise FileNotFoundError(
            f"{root} holds no cell store (no <dataset>/seed<N>.zarr below it): give the --root that "
            "flows.single or the grid wrote to"
        )
    # refused before any table is computed or written
    prepared = study_data.study_cells(root, export, keep) if export else None
    out.mkdir(parents=True, exist_ok=True)
    models = study_data.model_tables(root)
    written: dict[str, str] = {}
    results = tables.cell_results(root)
    results.to_csv(out / "cells.csv", index=False)
    written["cells"] = str(out / "cells.csv")
    sources = tables.data_sources(root)
    sources.to_csv(out / "data_sources.csv")
    named = {
        "scores": tables.score_table(results),
        "comparison": beside_paper.method_comparison(results, sources),
        "k_sweep": beside_paper.k_sweep_beside_paper(tables.k_sweep_table(results), sources),
        "eta_grid": tables.eta_table(results),
        "disagreement": beside_paper.disagreement_beside_paper(models["disagreement"], sources),
        "prediction_error": beside_paper.prediction_error_beside_paper(models["prediction-error"], sources),
        "model_error": tables.model_error_table(root),
    }
    for name, table in named.items():
        _write(table, out, name)
        written[name] = str(out / f"{name}.md")
    tables.imagined_stats(root).to_csv(out / "imagined_stats.csv", index=False)
    curves = tables.learning_curves(root)
    curves.to_csv(out / "learning_curves.csv", index=False)
    figure = tables.plot_learning_curves(curves, out / "learning_curves.png")
    if figure:
        written["learning_curves"] = str(figure)
    episodes = cell_page.write_episodes(results, out / "episodes")
    if episodes:
        written["episodes"] = str(episodes)
    if export:
        exported = study_data.write_study(root, export, models, keep=keep, log=_to_stderr, prepared=prepared)
        written.update({f"export-{kind}": path for kind, path in exported.items()})  # beside the report's own
    return written


def _to_stderr(message: str) -> None:
    """Notes go to stderr: stdout carries the JSON of what was written."""
    print(message, file=sys.stderr)


def _write(table: pd.DataFrame, out: Path, name: str) -> None:
    table.to_csv(out / f"{name}.csv")
    (out / f"{name}.md").write_text(tables.markdown(table) + "\n")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m flows.report", description=__doc__.split("\n\n")[0])
    source = p.add_mutually_exclusive_group(required=True)
    source.add_argument("--root", help="the artefact root (a folder or an s3:// URL)")
    source.add_argument(
        "--from-files", metavar="STEM", help="a study's exported STEM-cells.csv and STEM-evaluations.csv"
    )
    p.add_argument("--out")
    p.add_argument("--results", metavar="FILE", help="also write the study's results page (Markdown) there")
    p.add_argument(
        "--export", metavar="STEM", help="write the study's results as data: STEM-cells.csv, STEM-evaluations.csv"
    )
    p.add_argument(
        "--replace",
        action="store_true",
        help="with --export: write this store's cells only (by default the cells the files at STEM "
        "hold and the store does not are kept)",
    )
    p.add_argument("--title", help="with --from-files: the page's heading (default: Results)")
    a = p.parse_args(argv)
    if a.replace and not a.export:
        p.error("--replace goes with --export")
    if a.title and not a.from_files:
        p.error("--title goes with --from-files")
    try:
        if a.from_files:
            if not a.results:
                p.error("--from-files builds a results page: give --results FILE")
            command = f"python -m flows.report --from-files {a.from_files} --results {a.results}"
            if a.title:
                command += f" --title {shlex.quote(a.title)}"
            written = study_data.write_page(a.from_files, a.results, command, title=a.title or "Results")
        else:
            written = build_report(a.root, a.out, a.export, keep=not a.replace)
            if a.results:
                command = f"python -m flows.report --root {a.root} --results {a.results}"
                written.update(write_results(a.root, a.results, command))
    except (FileNotFoundError, study_data.StudyMergeError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(json.dumps(written))
    return 0


if __name__ == "__main__":
    sys.exit(main())
