"""A study's results as two small files, and its results page rebuilt from those files alone.

A store holds everything a study computed (gigabytes of models and buffers); what a reader of the
results needs is small. :func:`export_study` reads a store's committed cells into two tables,
written under ``docs/results/`` by ``flows.report --export``:

- ``<name>-cells.csv``: one row per cell: its settings as the resolved cell config (JSON), the
  final score (the evaluate stage's episodes), the data's source and size and a digest of its
  bytes, the elites' mean hold-out MSE of both ensembles, the code version, the CPU and torch.
- ``<name>-evaluations.csv``: one row per evaluation during training (cell id, step, score).
- ``<name>-prediction-error.csv`` and ``<name>-disagreement.csv``: Tables 8 and 9 per dataset,
  the only tables that need the fitted models, computed from them when the study is exported.

An export onto files already there adds to them (:func:`merge_cells`): a study can outlive the
store that computed its first cells, and a store that read other data than those cells is
refused.

:func:`results_page` builds the page from those files (no store, no model): X alone against
CABI+X and BOMI+X with the exact permutation p beside the paper's rows, the Table 6 k sweep beside
the paper's, the elites' hold-out MSE beside each score, Tables 8 and 9 beside the paper's, and
the learning curves with a marked step (the first study's 2·10⁴ updates) so an earlier budget is
read off the same runs, and what the files hold (seeds per dataset and k, with their code, CPU
and data digest).
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from cabi_core.methods import method_label
from cabi_core.reporting import beside_paper, tables
from cabi_core.reporting import paper_results as paper
from cabi_core.storage import store

# the wall minutes of the stages a cell read, for a price to be checked against
STAGE_MINUTES = [
    "minutes_dynamics_forward",
    "minutes_dynamics_backward",
    "minutes_cvae_forward",
    "minutes_cvae_backward",
    "minutes_imagine",
    "minutes_train",
    "minutes_evaluate",
]
CELL_COLUMNS = [
    "cell_id",
    "task",
    "seed",
    "base",
    "method",
    "k",
    "eta",
    "horizon",
    "preset",
    "score",
    "last_mean_score",
    "final_episodes",
    "steps",
    "data_source",
    "data_rows",
    "data_digest",
    "elite_mse_forward",
    "elite_mse_backward",
    *STAGE_MINUTES,
    "git_commit",
    "cpu",
    "torch",
    "settings",
]
EVALUATION_COLUMNS = ["cell_id", "step", "score"]
FIRST_STUDY_STEPS = 20_000  # the first study's learner budget, marked on the curves


# Tables 8 and 9 as exported: file suffix → (the table's index columns, the page's title, how the
# page puts the paper's numbers beside ours)
MODEL_TABLES = {
    "prediction-error": (
        1,
        "The models' one-step prediction error (Table 8)",
        beside_paper.prediction_error_beside_paper,
    ),
    "disagreement": (
        2,
        "The double check's disagreement per step (Table 9, Definition D.2)",
        beside_paper.disagreement_beside_paper,
    ),
}


def model_tables(root: str | Path) -> dict[str, pd.DataFrame]:
    """Tables 8 and 9 of ``root``, computed from its committed models (the costly part of a
    report: each pair of ensembles is loaded and run on up to 5·10⁴ rows)."""
    return {"prediction-error": tables.prediction_error_table(root), "disagreement": tables.disagreement_table(root)}


def export_study(root: str | Path) -> tuple[pd.DataFrame, pd.DataFrame]:
    """(cells, evaluations) of every committed cell under ``root``."""
    sources = tables.data_sources(root)
    cells: list[dict[str, Any]] = []
    for path in tables.iter_cell_stores(root):
        group = store.open_root(path, mode="r")
        datasets = tables.datasets_by_token(path)
        cells += [
            _cell_row(group, result, sources, datasets) for _, result in tables.committed_groups(group, "results")
        ]
    curves = tables.cell_curves(root)
    evaluations = curves[EVALUATION_COLUMNS] if not curves.empty else pd.DataFrame(columns=EVALUATION_COLUMNS)
    frame = pd.DataFrame(cells, columns=CELL_COLUMNS).sort_values(["task", "method", "k", "seed"], na_position="first")
    return frame.reset_index(drop=True), evaluations.sort_values(["cell_id", "step"]).reset_index(drop=True)


@dataclass(frozen=True)
class StudyCells:
    """A store's cells and evaluations as an export writes them; ``kept``: how many of them came
    from the files already at the stem (None: nothing was merged, no file or ``keep`` off)."""

    cells: pd.DataFrame
    evaluations: pd.DataFrame
    kept: int | None = None


def study_cells(root: str | Path, stem: str | Path, keep: bool = True) -> StudyCells:
    """``root``'s cells, joined to the files at ``stem`` where ``keep`` (see :func:`merge_cells`).

    Cheap (the cells' attributes only) and raises :class:`StudyMergeError` where the two read
    other data, so a report calls it before it computes any table, then hands it to
    :func:`write_study`."""
    cells, evaluations = export_study(root)
    if not (keep and Path(f"{stem}-cells.csv").exists()):
        return StudyCells(cells, evaluations)
    return StudyCells(*merge_cells(stem, cells, evaluations))


def write_study(
    root: str | Path,
    stem: str | Path,
    models: dict[str, pd.DataFrame] | None = None,
    keep: bool = True,
    log: Callable[[str], None] = print,
    prepared: StudyCells | None = None,
) -> dict[str, str]:
    """``<stem>-cells.csv``, ``<stem>-evaluations.csv`` and the model tables of ``root`` (given as
    ``models`` when a report already computed them, its cells as ``prepared``); their paths by kind.

    ``keep``: the files already at ``stem`` keep every cell the store does not hold (see
    :func:`merge_cells`), so a study resumed on a new machine, its first store lost, adds its
    cells to those it committed as data instead of dropping them."""
    if prepared is None:  # before any model table, the costly part
        prepared = study_cells(root, stem, keep)
    if prepared.kept is not None:
        stored = len(prepared.cells) - prepared.kept
        log(f"{stem}-cells.csv: {prepared.kept} cells kept from the file (not in this store), {stored} from the store")
    models = model_tables(root) if models is None else models
    if prepared.kept is not None:
        models = merge_model_tables(stem, models)
    stem = Path(stem)
    stem.parent.mkdir(parents=True, exist_ok=True)
    paths = {"cells": f"{stem}-cells.csv", "evaluations": f"{stem}-evaluations.csv"}
    prepared.cells.to_csv(paths["cells"], index=False)
    prepared.evaluations.to_csv(paths["evaluations"], index=False, float_format="%.4f")
    for name in MODEL_TABLES:
        table, path = models.get(name, pd.DataFrame()), Path(f"{stem}-{name}.csv")
        if not table.empty:
            paths[name] = str(path)
            table.reset_index().to_csv(path, index=False, float_format="%.6g")
        elif not keep:  # the replaced study's table would stand on the page beside these cells
            path.unlink(missing_ok=True)
    return paths


class StudyMergeError(ValueError):
    """The store's cells and the files' cells of one dataset trained on different data."""


def merge_cells(
    stem: str | Path, cells: pd.DataFrame, evaluations: pd.DataFrame
) -> tuple[pd.DataFrame, pd.DataFrame, int]:
    """A store's export joined to the study's files at ``stem``: (cells, evaluations, the number of
    cells kept from the files).

    A cell id is a digest of the cell's resolved settings, so a cell in both is the same cell and
    takes the store's rows; a cell only in the files keeps its rows and its evaluations. Refused
    where a dataset's kept cells and the store's cells read different data (another source, row
    count or digest): their scores would not compare."""
    old_cells, old_evaluations = read_study(stem)
    old_cells = old_cells.reindex(columns=CELL_COLUMNS)
    kept = old_cells[~old_cells["cell_id"].isin(cells["cell_id"])]
    _check_same_data(kept, cells)
    merged = _joined(kept, cells)
    merged = merged.sort_values(["task", "method", "k", "seed"], na_position="first").reset_index(drop=True)
    kept_evaluations = old_evaluations[old_evaluations["cell_id"].isin(kept["cell_id"])]
    evaluations = _joined(kept_evaluations, evaluations)
    return merged, evaluations.sort_values(["cell_id", "step"]).reset_index(drop=True), len(kept)


def _joined(first: pd.DataFrame, second: pd.DataFrame) -> pd.DataFrame:
    """Both frames' rows; an empty side (a store with no cell yet is untyped) leaves the other's
    dtypes, so the file is written as it was read."""
    parts = [frame for frame in (first, second) if len(frame)]
    return pd.concat(parts, ignore_index=True) if len(parts) > 1 else (parts or [second])[0].reset_index(drop=True)


def merge_model_tables(stem: str | Path, models: dict[str, pd.DataFrame]) -> dict[str, pd.DataFrame]:
    """Tables 8 and 9 of a store joined to those at ``stem``: a row (a dataset, or a dataset and
    method) the store computed replaces the file's; the file's other rows stay."""
    out = dict(models)
    for name, old in read_model_tables(stem).items():
        new = models.get(name, pd.DataFrame())
        out[name] = old if new.empty else pd.concat([old[~old.index.isin(new.index)], new]).sort_index()
    return out


def _check_same_data(kept: pd.DataFrame, cells: pd.DataFrame) -> None:
    """Each dataset's data, as both sides name it, must agree; a generated dataset (RiskWorld) is
    drawn per seed, so its digest is compared seed by seed."""
    for key, before_rows, now_rows in _data_groups(kept, cells):
        for column in ("data_source", "data_rows", "data_digest"):
            before = {_identity(v) for v in before_rows[column].dropna()}
            now = {_identity(v) for v in now_rows[column].dropna()}
            if before and now and before != now:
                raise StudyMergeError(
                    f"{key}: the files' cells read {column} {', '.join(sorted(before))} and this store's "
                    f"{', '.join(sorted(now))}; export to another STEM, or pass --replace to drop the files' cells"
                )


def _data_groups(kept: pd.DataFrame, cells: pd.DataFrame) -> Iterator[tuple[str, pd.DataFrame, pd.DataFrame]]:
    """(name, kept rows, store rows) per dataset, or per dataset and seed where it is generated."""
    for task in sorted(set(kept["task"]) & set(cells["task"])):
        before, now = kept[kept["task"] == task], cells[cells["task"] == task]
        if "generated" not in {str(v) for v in pd.concat([before, now])["data_source"].dropna()}:
            yield task, before, now
            continue
        for seed in sorted(set(before["seed"]) & set(now["seed"])):
            yield f"{task} seed {seed}", before[before["seed"] == seed], now[now["seed"] == seed]


def _identity(value: Any) -> str:
    """A value as both sides spell it: a row count read back from a CSV with blanks is a float."""
    try:
        number = float(value)
    except (TypeError, ValueError):
        return str(value)
    return str(int(number)) if number.is_integer() else str(value)


# identifiers that a CSV reader would take for numbers (a hex digest of digits only, say)
_TEXT_COLUMNS = {"cell_id": str, "data_digest": str, "git_commit": str}


def read_study(stem: str | Path) -> tuple[pd.DataFrame, pd.DataFrame]:
    """The cells and evaluations :func:`write_study` wrote."""
    cells = pd.read_csv(f"{stem}-cells.csv", keep_default_na=True, dtype=_TEXT_COLUMNS)
    evaluations = pd.read_csv(f"{stem}-evaluations.csv", dtype={"cell_id": str})
    return cells, evaluations


def read_model_tables(stem: str | Path) -> dict[str, pd.DataFrame]:
    """The model tables :func:`write_study` wrote (none where the study had no models)."""
    found = {}
    for name, (index_columns, _, _) in MODEL_TABLES.items():
        path = Path(f"{stem}-{name}.csv")
        if path.exists():
            frame = pd.read_csv(path)
            found[name] = frame.set_index(list(frame.columns[:index_columns]))
    return found


def _cell_row(cell: Any, result: Any, sources: pd.DataFrame, datasets: dict[str, Any]) -> dict[str, Any]:
    attrs = dict(result.attrs)
    cfg, summary = attrs["cell"], attrs["summary"]
    train = _train_group(cell, summary)
    imagination = cfg.get("imagination") or {}
    prov = attrs.get("provenance") or {}
    hardware = prov.get("hardware") or {}
    source = sources.loc[cfg["task"]] if cfg["task"] in sources.index else None
    return {
        "cell_id": summary.get("cell_id"),
        "task": cfg["task"],
        "seed": cfg["seed"],
        "base": cfg["base"],
        "method": cfg["method"],
        "k": imagination.get("keep_percent"),
        "eta": cfg["train"]["eta"],
        "horizon": imagination.get("forward_horizon"),
        "preset": cfg["preset"],
        "score": summary.get("score"),
        "last_mean_score": summary.get("last_mean_score"),
        "final_episodes": cfg["train"]["final_eval_episodes"],
        "steps": cfg["train"]["steps"],
        "data_source": None if source is None else source["source"],
        "data_rows": None if source is None else source["transitions"],
        "data_digest": _data_digest(datasets.get(str(_inputs(train).get("data")))),
        **_elite_mse(cell, train),
        **_stage_minutes(cell, train, _group(cell, summary.get("evaluate_group"))),
        "git_commit": prov.get("git_commit"),
        "cpu": hardware.get("cpu"),
        "torch": prov.get("torch"),
        "settings": json.dumps(cfg, sort_keys=True),
    }


def _train_group(cell: Any, summary: dict[str, Any]) -> Any:
    """The train group the cell's final evaluation read (through its input token), or None."""
    evaluate = _group(cell, summary.get("evaluate_group"))
    return tables.committed_group_by_token(cell, "train", _inputs(evaluate).get("train"))


def _data_digest(dataset: Any) -> str | None:
    """A short digest of the dataset group a cell trained on, from the array checksums its commit
    recorded: two exports whose cells carry one digest trained on the same bytes, whichever
    machine rebuilt or imported the data."""
    sums = dataset.attrs.get("checksums") if dataset is not None else None
    if not sums:
        return None
    return hashlib.sha256(json.dumps(sums, sort_keys=True).encode()).hexdigest()[:16]


def _elite_mse(cell: Any, train: Any) -> dict[str, float | None]:
    """The elites' mean hold-out MSE of the ensembles this cell's imagined buffer came from,
    found through its groups' input tokens (train → imagine → elites)."""
    out: dict[str, float | None] = {"elite_mse_forward": None, "elite_mse_backward": None}
    imagine = tables.committed_group_by_token(cell, "imagine", _inputs(train).get("imagined"))
    for direction in ("forward", "backward"):
        elites = tables.committed_group_by_token(
            cell, f"elites-{direction}", _inputs(imagine).get(f"elites-{direction}")
        )
        if elites is not None:
            out[f"elite_mse_{direction}"] = float(elites.attrs["summary"]["elite_mse"])
    return out


def _stage_minutes(cell: Any, train: Any, evaluate: Any) -> dict[str, float | None]:
    """The wall minutes of each stage whose group the cell read, found through the input tokens.

    A fit's report counts every process that fitted it (its checkpoints carry the time); a
    learner's summary does the same (``train_seconds``), and a learner trained before it did is
    counted only when it was never resumed: its group's own time is then the whole. Groups that
    cells share (a seed's models, a rollout made for several filters, a stacked training) give
    each of them the same time."""
    imagine = tables.committed_group_by_token(cell, "imagine", _inputs(train).get("imagined"))
    made = _inputs(imagine)
    out: dict[str, float | None] = {}
    for kind in ("dynamics", "cvae"):
        for direction in ("forward", "backward"):
            fit = tables.committed_group_by_token(cell, f"{kind}-{direction}", made.get(f"{kind}-{direction}"))
            report = dict(fit.attrs.get("report") or {}) if fit is not None else {}
            out[f"minutes_{kind}_{direction}"] = _minutes(report.get("seconds", _own_seconds(fit)))
    out["minutes_imagine"] = _minutes(_own_seconds(imagine))
    summary = dict(train.attrs.get("summary") or {}) if train is not None else {}
    whole = summary.get("train_seconds", _own_seconds(train) if summary.get("resumed_from") is None else None)
    out["minutes_train"] = _minutes(whole)
    out["minutes_evaluate"] = _minutes(_own_seconds(evaluate))
    return out


def _own_seconds(group: Any) -> float | None:
    return group.attrs.get("seconds") if group is not None else None


def _minutes(seconds: float | None) -> float | None:
    return None if seconds is None else float(seconds) / 60


def _group(cell: Any, name: str | None) -> Any:
    return cell[name] if name and name in cell else None


def _inputs(group: Any) -> dict[str, Any]:
    return dict(group.attrs.get("inputs") or {}) if group is not None else {}


# -- the page, from the files alone ------------------------------------------------------------


def _results(cells: pd.DataFrame) -> pd.DataFrame:
    """The cells as ``tables.cell_results`` gives them, for the shared table builders."""
    return cells.assign(label=cells["task"], store="", final_train_score=np.nan)


def _sources(cells: pd.DataFrame) -> pd.DataFrame:
    frame = cells[["task", "data_source", "data_rows"]].rename(
        columns={"data_source": "source", "data_rows": "transitions"}
    )
    return frame.drop_duplicates().groupby("task").agg(lambda v: ", ".join(str(x) for x in v.unique()))


PAPER_ARMS = ("X", "CABI+X", "BOMI+X")


def _k_of(row: pd.Series) -> float:
    """The share an arm keeps, as Table 6 counts it: the plain learner keeps none, BOMI all."""
    if row["method"] == "none":
        return 0.0
    if row["method"] == "bomi":
        return 100.0
    return float(row["k"]) if row["method"] == "cabi" and pd.notna(row["k"]) else np.nan


def _arm_of(row: pd.Series) -> str:
    """The column a cell's score goes in: the paper's three arms, or its method's own label."""
    k = _k_of(row)
    if k == 0:
        return "X"
    if k == 100:
        return "BOMI+X"
    if k == beside_paper.CABI_K:
        return "CABI+X"
    if row["method"] == "cabi":
        return f"CABI k={k:g}+X"
    return f"{method_label(row['method'], row['k'] if pd.notna(row['k']) else None)}+X"


def _with_arms(frame: pd.DataFrame) -> pd.DataFrame:
    """``frame`` with each row's arm and the k that arm keeps (``arm``, ``arm_k``)."""
    if frame.empty:
        return frame.assign(arm=pd.Series(dtype=object), arm_k=pd.Series(dtype=float))
    return frame.assign(arm=frame.apply(_arm_of, axis=1), arm_k=frame.apply(_k_of, axis=1))


def _arm_order(frame: pd.DataFrame) -> dict[str, str]:
    """Each arm of ``frame`` (its ``arm`` and ``arm_k`` columns) and its short label, in k's order:
    the plain learner (k = 0) first, BOMI (100) after CABI's k, a method without k last."""
    order = frame.drop_duplicates("arm").sort_values(["arm_k", "arm"], na_position="last")
    return {
        arm: "X" if arm == "X" else (f"k={k:g}" if pd.notna(k) else arm.removesuffix("+X"))
        for arm, k in zip(order["arm"], order["arm_k"], strict=True)
    }


def one_cell_per_seed(frame: pd.DataFrame) -> pd.DataFrame:
    """One cell per seed of an arm. A grid may run one arm twice for a seed: BOMI as the method
    ``bomi`` and as CABI at k = 100, the plain learner as ``none`` and as CABI at k = 0. Counting
    both would count a seed twice in the mean, the spread and the permutation test, so the cell of
    the arm's own method is kept (``bomi``, ``none``), else the first."""
    own = frame["method"].isin(("bomi", "none"))
    ranked = frame.assign(_own=~own).sort_values("_own", kind="stable")
    return ranked.drop_duplicates(["task", "base", "arm", "seed"]).drop(columns="_own").sort_index()


def arms_table(cells: pd.DataFrame, sources: pd.DataFrame | None = None) -> pd.DataFrame:
    """Tables 11 and 14 as rows: per dataset and learner, X, CABI+X and BOMI+X (mean ± std over
    seeds) and any other method or k the cells ran, CABI's Δ and its exact permutation p against
    X, the seeds per arm, the paper's X → CABI+X and the data's source (``sources``, by default
    the cells' own columns). No total: the paper totals whole domains only."""
    if cells.empty:
        return pd.DataFrame()
    frame = one_cell_per_seed(cells.assign(arm=cells.apply(_arm_of, axis=1)))
    sources = _sources(cells) if sources is None else sources
    others = sorted(set(frame["arm"]) - set(PAPER_ARMS))
    rows = []
    for (task, base), part in frame.groupby(["task", "base"]):
        scores = {arm: part.loc[part["arm"] == arm, "score"].to_numpy(float) for arm in (*PAPER_ARMS, *others)}
        row: dict[str, Any] = {"dataset": task, "learner": base}
        for arm, values in scores.items():
            row[arm] = beside_paper.mean_std(values) if len(values) else "—"
        x, cabi = scores["X"], scores["CABI+X"]
        row["seeds"] = " / ".join(str(len(scores[arm])) for arm in PAPER_ARMS)
        row["Δ CABI"] = f"{cabi.mean() - x.mean():+.1f}" if len(x) and len(cabi) else "—"
        row["p"] = f"{beside_paper.permutation_p_value(cabi, x):.3f}" if len(x) > 1 and len(cabi) > 1 else "—"
        paper_x, paper_cabi, paper_diff = beside_paper.paper_pair(task, base)
        row.update({"paper X": paper_x, "paper CABI+X": paper_cabi, "paper Δ": paper_diff})
        row["data"] = beside_paper.data_label(task, sources)
        rows.append(row)
    return pd.DataFrame(rows).set_index("dataset") if rows else pd.DataFrame()


def arms_against_x(cells: pd.DataFrame) -> pd.DataFrame:
    """Every arm a dataset ran against its X alone: mean ± std, Δ and the exact permutation p,
    with the paper's Table 6 value of the same k beside it (TD3_BC only). The arms table tests
    only CABI+X; the k sweep's other values (BOMI's collapse among them) need their own p."""
    if cells.empty:
        return pd.DataFrame()
    frame = one_cell_per_seed(_with_arms(cells))
    order = [arm for arm in _arm_order(frame) if arm != "X"]
    rows = []
    for (task, base), part in frame.groupby(["task", "base"]):
        x = part.loc[part["arm"] == "X", "score"].to_numpy(float)
        paper_k = paper.K_SWEEP.get(task, {}) if base == "td3_bc" else {}
        for arm in (a for a in order if a in set(part["arm"])):
            arm_part = part[part["arm"] == arm]
            k = float(arm_part["arm_k"].iloc[0])
            scores = arm_part["score"].to_numpy(float)
            paper_value = paper_k.get(k)
            rows.append(
                {
                    "dataset": task,
                    "learner": base,
                    "arm": arm,
                    "k": f"{k:g}" if pd.notna(k) else "—",
                    "seeds": f"{len(scores)} / {len(x)}",
                    "score": beside_paper.mean_std(scores),
                    "X": beside_paper.mean_std(x) if len(x) else "—",
                    "Δ": f"{scores.mean() - x.mean():+.1f}" if len(x) else "—",
                    "p": f"{beside_paper.permutation_p_value(scores, x):.3f}"
                    if len(x) > 1 and len(scores) > 1
                    else "—",
                    "paper": f"{paper_value:.1f}" if paper_value is not None else "—",
                    "paper Δ": f"{paper_value - paper_k[0.0]:+.1f}" if paper_value is not None else "—",
                }
            )
    return pd.DataFrame(rows).set_index("dataset") if rows else pd.DataFrame()


def k_sweep(cells: pd.DataFrame, sources: pd.DataFrame | None = None) -> pd.DataFrame:
    """Table 6: mean ± std per dataset and k (the datasets that ran more than two k values), the
    paper's CABI+TD3_BC row beside it."""
    swept = cells[cells["method"] == "cabi"].groupby("task")["k"].nunique()
    sweep = tables.k_sweep_table(_results(cells[cells["task"].isin(swept[swept > 2].index)]))
    if sweep.empty:
        return sweep
    sweep = sweep.drop(index="Total", errors="ignore")
    ks = sorted((c for c in sweep.columns if str(c).startswith("k=")), key=lambda c: float(str(c)[2:]))
    sweep = sweep[ks + [c for c in sweep.columns if c not in ks]]
    return beside_paper.k_sweep_beside_paper(sweep, _sources(cells) if sources is None else sources)


def coverage(cells: pd.DataFrame) -> pd.DataFrame:
    """What the files hold: per dataset, learner, method and k, the seeds, and the code, CPU and
    data digest they came from (files added to from several stores may differ in these)."""

    def joined(values: pd.Series, width: int | None = None) -> str:
        found = sorted({str(v)[:width] for v in values.dropna()})
        return ", ".join(found) or "—"

    frame = cells.assign(k=cells["k"].fillna(-1))  # a method without k groups on its own
    table = frame.groupby(["task", "base", "method", "k"]).agg(
        seeds=("seed", lambda v: " ".join(str(int(x)) for x in sorted(v))),
        code=("git_commit", lambda v: joined(v, 10)),
        cpu=("cpu", joined),
        data=("data_digest", lambda v: joined(v, 8)),
    )
    return table.rename(index=lambda k: "—" if k == -1 else f"{k:g}", level="k")


def models_table(cells: pd.DataFrame) -> pd.DataFrame:
    """Each seed's ensembles' elite hold-out MSE, with the final score of every arm of that seed
    beside it (X's too), so that a seed whose models fit badly is seen before its Δ is read."""
    frame = one_cell_per_seed(_with_arms(cells))
    fitted = frame[frame["elite_mse_forward"].notna() | frame["elite_mse_backward"].notna()]
    if fitted.empty:
        return pd.DataFrame()
    # A seed's models serve every learner of it, so the learner is a row, not a column.
    keys = ["task", "base", "seed"]
    table = fitted.groupby(keys)[["elite_mse_forward", "elite_mse_backward"]].first()
    scores = frame.pivot_table(index=keys, columns="arm", values="score", aggfunc="first")
    for arm, label in _arm_order(frame).items():
        table[label] = scores[arm].reindex(table.index).map(lambda v: "" if pd.isna(v) else f"{v:.1f}")
    return table


def stage_minutes_table(cells: pd.DataFrame) -> pd.DataFrame:
    """Median wall minutes of each stage over the seeds of a dataset, learner, method and k."""
    frame = cells.reindex(columns=CELL_COLUMNS)
    if frame[STAGE_MINUTES].isna().all().all():
        return pd.DataFrame()
    frame = frame.assign(k=frame["k"].fillna(-1))
    table = frame.groupby(["task", "base", "method", "k"])[STAGE_MINUTES].median()
    table.columns = [c.removeprefix("minutes_").replace("_", " ") for c in table.columns]
    return table.rename(index=lambda k: "—" if k == -1 else f"{k:g}", level="k").round(1)


def curves_at(cells: pd.DataFrame, evaluations: pd.DataFrame, step: int) -> pd.DataFrame:
    """The arms' scores at the evaluation nearest ``step`` (mean ± std over seeds)."""
    merged = evaluations.merge(cells[["cell_id", "task", "base", "method", "k"]], on="cell_id")
    merged = merged.assign(arm=merged.apply(_arm_of, axis=1))
    if merged.empty:
        return pd.DataFrame()
    nearest = merged.loc[(merged["step"] - step).abs().groupby(merged["cell_id"]).idxmin()]
    table = nearest.groupby(["task", "base", "arm"])["score"].apply(lambda v: beside_paper.mean_std(v.to_numpy()))
    wide = table.unstack("arm").fillna("—")
    first = [arm for arm in PAPER_ARMS if arm in wide.columns]
    return wide[first + sorted(c for c in wide.columns if c not in first)]


def curve_lines(cells: pd.DataFrame, evaluations: pd.DataFrame) -> dict[str, list[tuple[str, int, pd.Series]]]:
    """Per dataset, the mean score over seeds at each evaluation step of every arm, as (legend
    label, colour index, series) in k's order: the plain learner is k = 0, BOMI 100, and a method
    without k (a one-directional rollout) comes after them. An arm keeps its colour index on every
    dataset, so one k reads alike across panels."""
    merged = evaluations.merge(cells[["cell_id", "task", "method", "k"]], on="cell_id")
    if merged.empty:
        return {}
    merged = _with_arms(merged)
    labels = {arm: "X alone" if arm == "X" else label.replace("=", " = ") for arm, label in _arm_order(merged).items()}
    lines: dict[str, list[tuple[str, int, pd.Series]]] = {}
    for task, part in sorted(merged.groupby("task")):
        present = set(part["arm"])
        lines[str(task)] = [
            (labels[arm], index, part[part["arm"] == arm].groupby("step")["score"].mean())
            for index, arm in enumerate(labels)
            if arm in present
        ]
    return lines


def plot_curves(cells: pd.DataFrame, evaluations: pd.DataFrame, out: str | Path, mark: int) -> Path | None:
    """The ``curve_lines`` of every dataset, a panel each, the ``mark`` step drawn."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    lines = curve_lines(cells, evaluations)
    if not lines:
        return None
    cycle = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    fig, axes = plt.subplots(1, len(lines), figsize=(5 * len(lines), 3.6), squeeze=False)
    for ax, (task, curves) in zip(axes[0], lines.items(), strict=True):
        for label, colour, mean in curves:
            ax.plot(mean.index, mean.to_numpy(), label=label, color=cycle[colour % len(cycle)])
        ax.axvline(mark, color="grey", linestyle=":", linewidth=1)
        ax.set_title(task)
        ax.set_xlabel("updates")
        ax.set_ylabel("normalised score")
        ax.legend(fontsize=7)
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def results_page(
    stem: str | Path, figure: str | Path, command: str, mark: int = FIRST_STUDY_STEPS, title: str = "Results"
) -> str:
    """The study's page (Markdown) from its two files; the curve figure is written to ``figure``."""
    cells, evaluations = read_study(stem)
    plotted = plot_curves(cells, evaluations, figure, mark)
    commits = sorted({str(c)[:10] for c in cells["git_commit"].dropna()})
    cpus = sorted({str(c) for c in cells["cpu"].dropna()})
    steps = sorted({int(s) for s in cells["steps"].dropna()})
    episodes = sorted({int(e) for e in cells["final_episodes"].dropna()})

    def section(title: str, table: pd.DataFrame, note: str = "") -> list[str]:
        body = tables.markdown(table) if not table.empty else "(no cell of this kind yet)"
        return [f"## {title}", "", *([note, ""] if note else []), body, ""]

    lines = [
        f"# {title}",
        "",
        f"Generated from `{Path(stem).name}-cells.csv` and `{Path(stem).name}-evaluations.csv` by `{command}`;",
        "nothing here is typed by hand, and the store is not needed.",
        "",
        f"{len(cells)} cells; {', '.join(f'{s:,}' for s in steps)} learner updates; final score over "
        f"{', '.join(map(str, episodes))} episodes; code {', '.join(commits) or 'unknown'}; CPU {', '.join(cpus) or '?'}.",
        "Rebuilt datasets are D4RL's recipes on gymnasium and smaller where the `data` column says so:",
        "their absolute scores are not the paper's.",
        "",
        *section(
            "X alone, CABI+X and BOMI+X (Tables 11 and 14)",
            arms_table(cells),
            "X is k = 0 (or method none), CABI+X k = 20, BOMI+X k = 100; p: the exact two-sided "
            "permutation test of CABI+X against X over seeds.",
        ),
        *section("The k sweep (Table 6), beside the paper's CABI+TD3_BC row", k_sweep(cells)),
        *section(
            "Each arm against X alone",
            arms_against_x(cells),
            "Δ and p of every k a dataset ran against its k = 0 (the exact two-sided permutation test; "
            "with 5 seeds against 5 the smallest p is 2/252 = 0.008); paper: Table 6's CABI+TD3_BC "
            "value of the same k and its difference from k = 0.",
        ),
        *section(
            f"The same runs at {mark:,} updates",
            curves_at(cells, evaluations, mark),
            "The evaluation nearest that step of every run above (the dotted line in the figure).",
        ),
        *section(
            "Each seed's models: the elites' mean hold-out MSE, beside the seed's scores",
            models_table(cells),
            "Final score of each arm of the seed, so that a seed whose models fit badly is seen first.",
        ),
    ]
    for name, table in read_model_tables(stem).items():
        _, heading, beside = MODEL_TABLES[name]
        lines += section(heading, beside(table, _sources(cells)))
    lines += section(
        "Wall time of each stage (median minutes over seeds)",
        stage_minutes_table(cells),
        "As each stage ran, on the CPU above beside whatever else the machine ran; a seed's models "
        "serve every k of it, and seeds trained together each show the stack's time. Blank: not "
        "recorded (a learner resumed before its checkpoints carried their time).",
    )
    lines += section("The cells these files hold", coverage(cells.reindex(columns=CELL_COLUMNS)))
    if plotted is not None:
        lines += ["## Learning curves", "", f"![learning curves]({Path(plotted).name})", ""]
    return "\n".join(lines)


def write_page(stem: str | Path, out: str | Path, command: str, title: str = "Results") -> dict[str, str]:
    """The page at ``out`` and its figure beside it (``<out stem>-curves.png``)."""
    out = Path(out)
    figure = out.with_name(f"{out.stem}-curves.png")
    out.write_text(results_page(stem, figure, command, title=title))
    return {"results": str(out), "figure": str(figure)}
