"""The results page of a study: X alone against CABI+X beside the paper, from the store alone.

``write_results(root, out)`` writes ``out`` (Markdown) and, beside it, the learning-curve figure
``<stem>-curves.png``: what ran (data, budgets, hardware, code version), the comparison per dataset
with an exact permutation test, the paper's numbers, Tables 8 and 9 as the paper defines them with
the paper's beside ours, our true-simulator analog of Table 8, and the wall time of each stage.
Every number is read from committed groups; nothing on the page is typed by hand.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pandas as pd

from cabi_core.reporting import beside_paper, tables
from cabi_core.storage import store


def _group_attrs(root: str | Path) -> Iterator[tuple[str, dict[str, Any]]]:
    """(dataset, attrs) of every group one level below each cell store's families."""
    for path in tables.iter_cell_stores(root):
        cell = store.open_root(path, mode="r")
        for family in cell.group_keys():
            for name in cell[family].group_keys():
                yield path.parent.name, dict(cell[family][name].attrs)


def stage_times(groups: list[tuple[str, dict[str, Any]]]) -> pd.DataFrame:
    """Median wall seconds of each stage per dataset over the committed groups (and their count)."""
    rows = [
        {"task": task, "stage": attrs["stage"], "seconds": float(attrs["seconds"])}
        for task, attrs in groups
        if attrs.get("complete") and "seconds" in attrs and "stage" in attrs
    ]
    frame = pd.DataFrame(rows, columns=["task", "stage", "seconds"])
    if frame.empty:
        return frame
    stats = frame.groupby(["task", "stage"])["seconds"].agg(["median", "count"])
    cells = stats.apply(lambda r: f"{r['median']:.0f} ({int(r['count'])})", axis=1)
    return cells.unstack("stage").fillna("").rename_axis("dataset")


def _budgets(groups: list[tuple[str, dict[str, Any]]]) -> pd.DataFrame:
    """The budgets the cells ran with, one row per dataset and learner (read from their configs)."""
    rows = []
    for _, attrs in groups:
        if attrs.get("complete") and "cell" in attrs and "stage" not in attrs:  # a results/<cell id> group
            cfg, im = attrs["cell"], attrs["cell"].get("imagination")
            rows.append(
                {
                    "dataset": cfg["task"],
                    "learner": cfg["base"],
                    "preset": cfg["preset"],
                    "ensemble": f"{cfg['dynamics']['ensemble_size']}×{cfg['dynamics']['hidden_layers']}×"
                    f"{cfg['dynamics']['hidden_units']}, {cfg['dynamics']['epochs']} epochs",
                    "CVAE steps ≤": cfg["cvae"]["max_steps"],
                    "imagination": ""
                    if not im
                    else f"{im['rounds']} × {im['rollout_batch']:,}, FIFO {im['capacity']:,}",
                    "updates": f"{cfg['train']['steps']:,}",
                    "episodes (per eval / final)": f"{cfg['train']['eval_episodes']} / {cfg['train']['final_eval_episodes']}",
                }
            )
    frame = pd.DataFrame(rows)
    if frame.empty:
        return frame
    return frame.groupby(["dataset", "learner"]).agg(lambda v: ", ".join(sorted({str(x) for x in v if x != ""})))


def _provenance(groups: list[tuple[str, dict[str, Any]]]) -> dict[str, Any]:
    """The code versions and hardware the committed groups name (a set: a study may span several)."""
    commits, cpus, versions = set(), set(), set()
    for _, attrs in groups:
        prov = attrs.get("provenance") or {}
        if not prov:  # an uncommitted or provenance-free group says nothing about the run
            continue
        commits.add(str(prov.get("git_commit") or "unknown")[:10])
        hw = prov.get("hardware") or {}
        if hw:
            cpus.add(f"{hw.get('cpu')} ({'AMX' if hw.get('amx_bf16') else 'no AMX'})")
        versions.add(f"torch {prov.get('torch', '?')}")
    return {"commits": sorted(commits), "cpus": sorted(cpus), "versions": sorted(versions)}


def _section(title: str, table: pd.DataFrame, note: str = "") -> list[str]:
    body = tables.markdown(table) if not table.empty else "(nothing committed for this table)"
    return [f"## {title}", "", *([note, ""] if note else []), body, ""]


def results_markdown(root: str | Path, figure: str | None, command: str) -> str:
    results = tables.cell_results(root)
    groups = list(_group_attrs(root))  # read once: provenance, budgets and stage times share it
    sources = tables.data_sources(root)
    prov = _provenance(groups)
    curves_line = [f"![learning curves]({figure})", ""] if figure else []
    lines = [
        "# Results: CABI against its base learner",
        "",
        f"Generated from the store by `{command}`; nothing here is typed by hand.",
        f"{len(results)} committed cells; code {', '.join(prov['commits'])}; {', '.join(prov['versions'])}; "
        f"hardware: {'; '.join(prov['cpus']) or 'not recorded'}.",
        "The paper measured the real D4RL files at 1M updates; a rebuilt set is other data (see *data*),",
        "so beside it only the effect of CABI (Δ) compares, and at these budgets even that is a first look.",
        "",
        *_section(
            "Scores: X alone and CABI+X (final evaluation, normalised)",
            beside_paper.method_comparison(results, sources),
            "Mean ± std over seeds; Δ = CABI+X − X; p: exact two-sided permutation test of the "
            "difference of means (5 against 5 seeds: the smallest possible p is 0.008).",
        ),
        *curves_line,
        *_section("Every method's score table", tables.score_table(results)),
        *_section(
            "Table 8 as the paper defines it (one-step error against the dataset)",
            beside_paper.prediction_error_beside_paper(tables.prediction_error_table(root), sources),
            "ε = ‖s' − ŝ'‖² + (r − r̂)² of each fitted ensemble on the real transitions: *model* over "
            "all of them (the paper's unidirectional column), *admitted* over the 20 % the double "
            "check admits (the paper's CABI column); mean over seeds.",
        ),
        *_section(
            "Table 8, our true-simulator analog",
            tables.model_error_table(root),
            "Mean ‖s' − f(s, a)‖ of kept imagined samples against the simulator (MuJoCo only).",
        ),
        *_section(
            "Table 9 by Definition D.2: ‖s − s̃‖² + (r − r̃)² of the kept samples per rollout step",
            beside_paper.disagreement_beside_paper(tables.disagreement_table(root), sources),
            "s̃, r̃: the other direction's model at the same elite position; r is the dataset's at "
            "step 1. *_mean_dim: the stored buffers' mean over dimensions of (s − s̃)², no reward term.",
        ),
        *_section("Budgets", _budgets(groups)),
        *_section("Wall time of each stage (median seconds, and the number of groups)", stage_times(groups)),
    ]
    return "\n".join(lines) + "\n"


def write_results(root: str | Path, out: str | Path, command: str) -> dict[str, str]:
    """Write the page and its figure; returns their paths."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    curves = tables.cell_curves(root)
    figure = tables.plot_learning_curves(curves, out.with_name(f"{out.stem}-curves.png"), by=("base", "method", "k"))
    text = results_markdown(root, figure.name if figure else None, command)
    out.write_text(text)
    written = {"results": str(out)}
    if figure:
        written["results_figure"] = str(figure)
    return written
