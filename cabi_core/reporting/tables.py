"""Tables and figures from the store: the paper's score tables (11–14), the k sweep (Table 6),
model errors (Table 8), bidirectional disagreement per horizon (Table 9, by the appendix's
Definition D.2), learning curves.

Everything reads committed groups only (``results/<cell id>`` summaries, ``imagine`` buffers,
``train`` evaluations), so a report is never built from a half-written stage.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pandas as pd

from cabi_core.storage import objectstore, store
from cabi_core.storage.objectstore import StorePath

if TYPE_CHECKING:
    from cabi_core.reporting.metrics import Step1Reward


def iter_cell_stores(root: str | Path) -> Iterable[Path | StorePath]:
    """Every ``<root>/<dataset>/seed<S>.zarr`` of a local root or an object-store URL."""
    yield from _stores(root, "*/seed*.zarr")


def _stores(root: str | Path, pattern: str) -> list[Path | StorePath]:
    """The stores matching ``pattern`` under ``root``: paths locally, :class:`StorePath` for URLs
    (with the same ``parent`` / ``name`` / ``stem`` the tables read)."""
    if objectstore.is_remote(str(root)):
        return [StorePath(url) for url in objectstore.glob(str(root), pattern)]
    return sorted(Path(root).glob(pattern))


def committed_groups(group: Any, family: str) -> Iterator[tuple[str, Any]]:
    """(name, group) of every committed group of ``family`` under an open store group, by name."""
    if family not in group:
        return
    for name in sorted(group[family].group_keys()):
        member = group[family][name]
        if member.attrs.get("complete"):
            yield name, member


def committed_group_by_token(group: Any, family: str, token: str | None) -> Any:
    """The committed group of ``family`` whose commit token is ``token`` (what a later stage
    records as its input), or None."""
    if token is None:
        return None
    return next((g for _, g in committed_groups(group, family) if g.attrs.get("token") == token), None)


def cell_results(root: str | Path) -> pd.DataFrame:
    """One row per committed cell result (task, seed, base, method, k, η, score, …)."""
    rows = []
    for path in iter_cell_stores(root):
        for _, result in committed_groups(store.open_root(path, mode="r"), "results"):
            attrs = result.attrs
            cell = attrs["cell"]
            imagination = cell.get("imagination") or {}
            rows.append(
                {
                    **attrs["summary"],
                    "k": imagination.get("keep_percent"),
                    "eta": cell["train"]["eta"],
                    "horizon": imagination.get("forward_horizon"),
                }
            )
    columns = [
        "task",
        "seed",
        "base",
        "method",
        "preset",
        "k",
        "eta",
        "horizon",
        "score",
        "last_mean_score",
        "final_train_score",
        "cell_id",
        "store",
        "label",
        "episode_group",
    ]
    return pd.DataFrame(rows, columns=columns)


def score_table(results: pd.DataFrame, by: tuple[str, ...] | None = None, score: str = "score") -> pd.DataFrame:
    """Tables 11–14: one row per dataset, one column per (learner, method), 'mean ± std' over
    seeds, a 'seeds' count, and a Total row summing the per-dataset means of every column that
    has all the table's datasets (a column with gaps gets no total: its sum would be over other
    datasets than its neighbours', so the two could not be compared; with no full column there is
    no Total row).

    By default the columns are learner/method, plus k and η where one learner/method holds
    several values of them (a sweep is never averaged into one column)."""
    if results.empty:
        return pd.DataFrame()
    if by is None:
        by = (
            "base",
            "method",
            *(
                c
                for c in ("k", "eta")
                if c in results and (results.groupby(["base", "method"])[c].nunique(dropna=False) > 1).any()
            ),
        )
    cols = list(by)
    stats = results.groupby(["task", *cols])[score].agg(["mean", "std", "count"]).reset_index()
    stats["std"] = stats["std"].fillna(0.0)
    stats["column"] = stats[cols].astype(str).agg("/".join, axis=1)
    stats["cell"] = stats.apply(lambda r: f"{r['mean']:.1f} ± {r['std']:.1f}", axis=1)
    table = stats.pivot(index="task", columns="column", values="cell")
    seeds = stats.pivot(index="task", columns="column", values="count").max(axis=1)
    totals = stats.groupby("column")["mean"].sum()
    full = table.notna().all()
    seeds_column = list(seeds.astype(int))
    table = table.fillna("")
    if full.any():
        table.loc["Total"] = [f"{totals[c]:.1f}" if full[c] else "" for c in table.columns]
        seeds_column.append("")
    table["seeds"] = seeds_column
    table.index.name = "dataset"
    return table


def k_sweep_table(results: pd.DataFrame) -> pd.DataFrame:
    """Table 6: mean ± std of the score per dataset (rows) and k (columns), CABI cells only."""
    cabi = results[results["method"] == "cabi"].copy()
    if cabi.empty:
        return pd.DataFrame()
    cabi["k"] = cabi["k"].map(lambda v: f"k={v:g}")
    return score_table(cabi, by=("k",))


def eta_table(results: pd.DataFrame) -> pd.DataFrame:
    """The real-ratio grid: mean ± std per dataset and η."""
    if results.empty:
        return pd.DataFrame()
    r = results.copy()
    r["eta"] = r["eta"].map(lambda v: f"eta={v:g}")
    return score_table(r, by=("eta",))


def imagined_stats(root: str | Path) -> pd.DataFrame:
    """Per committed imagine group and (direction, step): the mean double-check deviation (mean
    over state dimensions of (s − s̃)², what CABI ranks by; Table 9's ``*_mean_dim`` columns) and
    the mean ensemble variance, over the stored (kept) samples."""
    rows = []
    for path in iter_cell_stores(root):
        for _, g in committed_groups(store.open_root(path, mode="r"), "imagine"):
            cfg = g.attrs["config"]
            cols = {c: np.asarray(g[c][...]) for c in ("direction", "step", "deviation", "variance") if c in g}
            if "direction" not in cols:
                continue
            frame = pd.DataFrame(cols)
            for (direction, step), part in frame.groupby(["direction", "step"]):
                rows.append(
                    {
                        "task": path.parent.name,
                        "seed": int(path.stem.removeprefix("seed")),
                        "method": cfg["method"],
                        "k": cfg["keep_percent"],
                        "direction": "forward" if direction == 0 else "backward",
                        "step": int(step),
                        "samples": len(part),
                        "disagreement": float(np.nanmean(part["deviation"]))
                        if part["deviation"].notna().any()
                        else float("nan"),
                        "variance": float(np.nanmean(part["variance"]))
                        if "variance" in part and part["variance"].notna().any()
                        else float("nan"),
                    }
                )
    return pd.DataFrame(rows)


def true_step_for(task: str):
    """The true one-step function of a dataset's env, or None where an observation does not
    determine the simulator state (Adroit)."""
    # why: the envs import gymnasium and MuJoCo; only the model-error table needs them
    from cabi_core.envs import resolve_task

    env_task = resolve_task(task)
    if env_task == "riskworld":
        from cabi_core.envs.riskworld import true_step

        return true_step
    from cabi_core.envs.mujoco import MUJOCO_ENV_IDS, true_step_fn

    return true_step_fn(env_task) if env_task in MUJOCO_ENV_IDS else None


def model_error_table(root: str | Path, max_samples: int = 5000, seed: int = 0) -> pd.DataFrame:
    """Table 8: one-step model error of the admitted samples against the true simulator, per
    dataset, method and direction (ε_fwd, ε_bwd): the mean ‖s' − f(s, a)‖₂ of up to
    ``max_samples`` kept samples per buffer. Backward samples are checked in forward time: the
    simulator is stepped from the imagined s with the sampled a and compared with the real s'
    they lead to. Datasets whose observation does not determine the state (Adroit) are skipped."""
    # why: metrics imports torch; only the model-error table needs it
    from cabi_core.reporting.metrics import true_one_step_errors

    rows, steps = [], {}
    rng = np.random.default_rng(seed)
    for path in iter_cell_stores(root):
        task = path.parent.name
        if task not in steps:
            steps[task] = true_step_for(task)
        if steps[task] is None:
            continue
        for _, g in committed_groups(store.open_root(path, mode="r"), "imagine"):
            if g["rewards"].shape[0] == 0:
                continue
            buffer = store.read_transitions(g)
            keep = rng.choice(len(buffer), size=min(max_samples, len(buffer)), replace=False)
            buffer = buffer.take(np.sort(keep))
            state_err, _ = true_one_step_errors(buffer, steps[task])
            direction = np.asarray(buffer.extras["direction"])
            cfg = g.attrs["config"]
            for code, label in ((0, "fwd"), (1, "bwd")):
                if (direction == code).any():
                    rows.append(
                        {
                            "task": task,
                            "method": cfg["method"],
                            "k": cfg["keep_percent"],
                            "direction": label,
                            "error": float(state_err[direction == code].mean()),
                            "samples": int((direction == code).sum()),
                        }
                    )
    frame = pd.DataFrame(rows, columns=["task", "method", "k", "direction", "error", "samples"])
    if frame.empty:
        return frame
    frame["column"] = frame["method"] + "/" + frame["direction"]
    return frame.pivot_table(index="task", columns="column", values="error", aggfunc="mean")


def data_sources(root: str | Path) -> pd.DataFrame:
    """Per dataset: where its committed data came from (D4RL file, rebuilt, …) and how many
    transitions, since a rebuilt set's absolute score is not the paper's."""
    rows = []
    for path in _stores(root, "*/data.zarr"):
        for _, dataset in committed_groups(store.open_root(path, mode="r"), "dataset"):
            info = dataset.attrs["dataset"]
            rows.append({"task": path.parent.name, "source": info["source"], "transitions": info["transitions"]})
    frame = pd.DataFrame(rows, columns=["task", "source", "transitions"]).drop_duplicates()
    return frame.groupby("task").agg(lambda v: ", ".join(str(x) for x in v.unique()))


def _committed_by_token(group: Any, family: str) -> dict[str, Any]:
    return {g.attrs["token"]: g for _, g in committed_groups(group, family)}


def datasets_by_token(path: Path | StorePath) -> dict[str, Any]:
    """The committed dataset groups beside a cell store, by commit token."""
    data = path.parent / "data.zarr"
    return _committed_by_token(store.open_root(data, mode="r"), "dataset") if data.exists() else {}


def prediction_error_table(
    root: str | Path, max_rows: int = 50_000, keep_percent: float = 20.0, seed: int = 0
) -> pd.DataFrame:
    """Table 8 as the appendix defines it, per dataset (mean over seeds): the one-step error
    ‖s' − ŝ'‖² + (r − r̂)² of each fitted ensemble on up to ``max_rows`` real transitions, alone
    (``*_model``) and on the ``keep_percent`` % the double check admits (``*_admitted``); see
    :func:`cabi_core.reporting.metrics.dataset_prediction_errors`. Every pair of committed ensembles an
    imagine group used counts once, whatever its method or k."""
    # why: the stages load the models, which import torch; the other tables and `flows.report`'s start do without it
    from cabi_core.pipeline.stages import load_dynamics
    from cabi_core.reporting.metrics import dataset_prediction_errors

    rows, seen = [], set()
    for path in iter_cell_stores(root):
        cell = store.open_root(path, mode="r")
        data = datasets_by_token(path)
        names = ("dynamics-forward", "dynamics-backward", "elites-forward", "elites-backward")
        fitted = {n: _committed_by_token(cell, n) for n in names}
        for imagined in _committed_by_token(cell, "imagine").values():
            inputs = imagined.attrs.get("inputs", {})
            if not all(n in inputs for n in names) or inputs.get("data") not in data:
                continue
            pair = (str(path), inputs["dynamics-forward"], inputs["dynamics-backward"])
            groups = {n: fitted[n].get(inputs[n]) for n in names}
            if pair in seen or any(g is None for g in groups.values()):
                continue
            seen.add(pair)
            transitions = store.read_transitions(data[inputs["data"]])
            if len(transitions) > max_rows:
                pick = np.random.default_rng(seed).choice(len(transitions), max_rows, replace=False)
                transitions = transitions.take(np.sort(pick))
            errors = dataset_prediction_errors(
                transitions,
                load_dynamics(groups["dynamics-forward"], groups["elites-forward"]),
                load_dynamics(groups["dynamics-backward"], groups["elites-backward"]),
                keep_percent,
                seed,
            )
            rows.append({"task": path.parent.name, "seed": int(path.stem.removeprefix("seed")), **errors})
    columns = ["fwd_model", "bwd_model", "fwd_admitted", "bwd_admitted"]
    frame = pd.DataFrame(rows, columns=["task", "seed", "rows", "admitted", *columns])
    if frame.empty:
        return frame
    table = frame.groupby("task")[columns].mean()
    table["seeds"] = frame.groupby("task")["seed"].nunique()
    return table


MODEL_NAMES = tuple(f"{family}-{d}" for d in ("forward", "backward") for family in ("dynamics", "elites", "cvae"))
MEAN_DIM = "_mean_dim"  # suffix of Table 9's columns of the stored buffers' mean-over-dimensions deviation
_D2_MEASURED: dict[tuple[Any, ...], list[dict[str, Any]]] = {}  # by commit tokens and settings


def disagreement_d2_stats(
    root: str | Path,
    batch: int | None = None,
    seed: int = 0,
    step1_reward: Step1Reward = "dataset",
    device: Any = "auto",
) -> pd.DataFrame:
    """Definition D.2 per committed imagine group of a double-check method (CABI: the kept k %,
    BOMI: all) and (direction, step), from the cell's committed models and dataset: one round of
    ``batch`` start states per direction (default 5·10⁴, the appendix's), rolled out as the
    imagination rolls out; see :func:`cabi_core.reporting.metrics.bidirectional_disagreement`.
    ``device`` as :func:`cabi_core.hardware.resolve_device` reads it (``auto``: a GPU where torch
    sees one); the draws come from the CPU generator, so devices agree up to float rounding.

    At the paper's sizes one measurement takes about 50 s of two CPU cores, so models and
    settings shared by several groups are measured once, and a measurement is kept for the
    process by the commit tokens it read (a report and its results page ask for the same).
    Columns: task, seed, method, k, direction, step, samples, d2, state, reward, mean_dim."""
    # why: the models import torch; the other tables and `flows.report`'s start do without it
    from cabi_core.hardware import resolve_device
    from cabi_core.imagination import ImaginationConfig, ImaginationModels
    from cabi_core.pipeline.stages import load_dynamics
    from cabi_core.reporting.metrics import D2_BATCH, D2_METHODS, bidirectional_disagreement

    device = resolve_device(device)
    rows, seen = [], set()
    for path in iter_cell_stores(root):
        cell = store.open_root(path, mode="r")
        data = datasets_by_token(path)
        fitted = {n: _committed_by_token(cell, n) for n in MODEL_NAMES}
        for imagined in _committed_by_token(cell, "imagine").values():
            cfg, inputs = imagined.attrs["config"], imagined.attrs.get("inputs", {})
            groups = {n: fitted[n].get(inputs.get(n, "")) for n in MODEL_NAMES}
            if cfg["method"] not in D2_METHODS or inputs.get("data") not in data or None in groups.values():
                continue
            config = ImaginationConfig(
                method=cfg["method"],
                keep_percent=cfg["keep_percent"],
                forward_horizon=cfg["forward_horizon"],
                backward_horizon=cfg["backward_horizon"],
                rollout_batch=batch or D2_BATCH,
            )
            measured = (
                str(path),
                inputs["data"],
                *(inputs[n] for n in MODEL_NAMES),
                config.model_dump_json(),
                seed,
                step1_reward,
                str(device),
            )
            if measured in seen:
                continue
            seen.add(measured)
            if measured not in _D2_MEASURED:
                models = ImaginationModels(
                    forward_model=load_dynamics(groups["dynamics-forward"], groups["elites-forward"], device),
                    backward_model=load_dynamics(groups["dynamics-backward"], groups["elites-backward"], device),
                    forward_policy=_load_policy(groups["cvae-forward"], device),
                    backward_policy=_load_policy(groups["cvae-backward"], device),
                )
                transitions = store.read_transitions(data[inputs["data"]])
                _D2_MEASURED[measured] = bidirectional_disagreement(transitions, models, config, seed, step1_reward)
            cell_keys = {
                "task": path.parent.name,
                "seed": int(path.stem.removeprefix("seed")),
                "method": cfg["method"],
                "k": cfg["keep_percent"],
            }
            rows += [{**cell_keys, **row} for row in _D2_MEASURED[measured]]
    columns = ["task", "seed", "method", "k", "direction", "step", "samples", "d2", "state", "reward", "mean_dim"]
    return pd.DataFrame(rows, columns=columns)


def _load_policy(group: Any, device: Any = None) -> Any:
    """A committed CVAE rollout policy group as its model, on ``device`` (default the CPU)."""
    # why: the CVAE imports torch; only Table 9 loads one
    from cabi_core.models.cvae import RolloutPolicy

    return RolloutPolicy.from_arrays(store.read_arrays(group), group.attrs["model"], device)


def _by_step(stats: pd.DataFrame, value: str, suffix: str = "") -> pd.DataFrame:
    """Rows (task, method), columns f1…, b1… (direction and step, then ``suffix``): the mean of
    ``value`` over seeds (and over k, where one method holds several)."""
    frame = stats.assign(column=stats["direction"].str[0] + stats["step"].astype(str) + suffix)
    return frame.pivot_table(index=["task", "method"], columns="column", values=value, aggfunc="mean")


def disagreement_table(
    root: str | Path, batch: int | None = None, seed: int = 0, step1_reward: Step1Reward = "dataset"
) -> pd.DataFrame:
    """Table 9 per dataset and method (mean over seeds): ε_i by Definition D.2 in columns f1…,
    b1… (see :func:`disagreement_d2_stats`; blank where the store lacks a method's models), then
    the stored buffers' mean-over-dimensions double-check deviation of the same step in
    ``f1_mean_dim``… (:func:`imagined_stats`), which is what the imagination ranks by."""
    parts = [
        _by_step(stats, value, suffix)
        for stats, value, suffix in (
            (disagreement_d2_stats(root, batch, seed, step1_reward), "d2", ""),
            (imagined_stats(root), "disagreement", MEAN_DIM),
        )
        if not stats.empty
    ]
    if not parts:
        return pd.DataFrame()
    table = pd.concat(parts, axis=1)
    steps = sorted({str(c).removesuffix(MEAN_DIM) for c in table.columns})
    return table.reindex(columns=[*steps, *(f"{c}{MEAN_DIM}" for c in steps)])


def learning_curves(root: str | Path) -> pd.DataFrame:
    """Every committed train group's evaluations: task, seed, base, step, score."""
    rows = []
    for path in iter_cell_stores(root):
        for name, g in committed_groups(store.open_root(path, mode="r"), "train"):
            steps, scores = np.asarray(g["eval_step"][...]), np.asarray(g["eval_score"][...])
            for s, v in zip(steps, scores, strict=False):
                rows.append(
                    {
                        "task": path.parent.name,
                        "seed": int(path.stem.removeprefix("seed")),
                        "base": g.attrs["learner"],
                        "run": name,
                        "step": int(s),
                        "score": float(v),
                    }
                )
    return pd.DataFrame(rows, columns=["task", "seed", "base", "run", "step", "score"])


def cell_curves(root: str | Path) -> pd.DataFrame:
    """Every committed cell's evaluations with the cell's settings (task, seed, base, method, k,
    η): the train group is found through the cell's evaluate group, so curves are never grouped
    by less than what tells cells apart."""
    rows = []
    for path in iter_cell_stores(root):
        cell = store.open_root(path, mode="r")
        trains = _committed_by_token(cell, "train")
        evaluations = {
            f"evaluate/{name}": g
            for name, g in (
                (n, cell["evaluate"][n]) for n in (cell["evaluate"].group_keys() if "evaluate" in cell else [])
            )
        }
        for name in sorted(cell["results"].group_keys()) if "results" in cell else []:
            attrs = cell["results"][name].attrs
            evaluated = evaluations.get(attrs.get("summary", {}).get("evaluate_group", ""))
            token = (evaluated.attrs.get("inputs") or {}).get("train") if evaluated is not None else None
            train = trains.get(token) if token is not None else None
            if not attrs.get("complete") or train is None:
                continue
            s = attrs["summary"]
            steps, scores = np.asarray(train["eval_step"][...]), np.asarray(train["eval_score"][...])
            rows += [
                {
                    "task": s["task"],
                    "seed": s["seed"],
                    "base": s["base"],
                    "method": s["method"],
                    "k": s.get("k"),
                    "eta": s.get("eta"),
                    "preset": s.get("preset"),
                    "cell_id": s.get("cell_id", name),
                    "step": int(a),
                    "score": float(b),
                }
                for a, b in zip(steps, scores, strict=False)
            ]
    return pd.DataFrame(
        rows, columns=["task", "seed", "base", "method", "k", "eta", "preset", "cell_id", "step", "score"]
    )


def plot_learning_curves(curves: pd.DataFrame, out: str | Path, by: tuple[str, ...] = ("base",)) -> Path | None:
    """One panel per dataset: mean ± std of the score over seeds against steps, one line per
    value of ``by`` (e.g. learner, method and k)."""
    if curves.empty:
        return None
    # why: matplotlib only when a figure is drawn
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = sorted(curves["task"].unique())
    cols = min(3, len(tasks))
    rows = int(np.ceil(len(tasks) / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 3.2 * rows), squeeze=False)
    for ax, task in zip(axes.flat, tasks, strict=False):
        part = curves[curves["task"] == task]
        for key, line in part.groupby(list(by), dropna=False):
            key = key if isinstance(key, tuple) else (key,)
            label = "/".join(_curve_label(column, v) for column, v in zip(by, key, strict=False) if not pd.isna(v))
            mean = line.groupby("step")["score"].agg(["mean", "std"]).fillna(0.0)
            ax.plot(mean.index, mean["mean"], label=f"{label} (n={line['seed'].nunique()})")
            ax.fill_between(mean.index, mean["mean"] - mean["std"], mean["mean"] + mean["std"], alpha=0.2)
        ax.set_title(task)
        ax.set_xlabel("gradient steps")
        ax.set_ylabel("normalised score")
        ax.legend()
    for ax in list(axes.flat)[len(tasks) :]:
        ax.set_visible(False)
    fig.tight_layout()
    out = Path(out)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


CURVE_NAMES = {"k": "k", "eta": "η"}


def _curve_label(column: str, value: Any) -> str:
    """A line's name part: numbers say which setting they are (k=20, η=0.5), names stand alone."""
    if column in CURVE_NAMES and not isinstance(value, str):
        return f"{CURVE_NAMES[column]}={float(value):g}"
    return _fmt(value)


def markdown(table: pd.DataFrame) -> str:
    """A Markdown table without the optional 'tabulate' dependency."""
    if table.empty:
        return "(no committed results)"
    frame = table.reset_index()
    header = "| " + " | ".join(str(c) for c in frame.columns) + " |"
    rule = "|" + "|".join("---" for _ in frame.columns) + "|"
    body = ["| " + " | ".join(_fmt(v) for v in row) + " |" for row in frame.itertuples(index=False)]
    return "\n".join([header, rule, *body])


def _fmt(value: Any) -> str:
    if isinstance(value, float):
        return "" if np.isnan(value) else f"{value:.4g}"
    return "" if value is None else str(value)
