"""One cell's page: what ran, beside the paper, and how it learned.

``cell_page(cfg, summary)`` is the Markdown a cell run carries on the dashboard and what
``flows.single`` prints a line of when it ends: the score beside the paper's, the learning curve
(the paper's final score as a line where the paper has one), the recorded episode where the run
was asked for one, the elites' hold-out MSE of both
ensembles, the imagined buffer's size, admitted share and double-check deviation, and every
setting beside the paper's or the authors' code's value (``settings_page.cell_setting_rows``),
grouped by stage, deviations marked. Everything is read from the cell's committed groups.
"""

from __future__ import annotations

import base64
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from cabi_core.pipeline.config import CellConfig
from cabi_core.reporting import paper_results, tables
from cabi_core.reporting.settings_page import cell_setting_rows
from cabi_core.storage import store


def paper_score(cfg: CellConfig) -> float | None:
    """The paper's score for this cell's arm (X alone, or CABI+X at k = 20), where it reports one."""
    score = paper_results.SCORES.get((cfg.task, cfg.base))
    if score is None:
        return None
    imagination = cfg.imagination
    if imagination is None or imagination.keep_percent == 0:
        return score.base
    if cfg.method == "cabi" and imagination.keep_percent == 20:
        return score.cabi
    return None


def _group(root: Any, name: str | None) -> Any:
    return root[name] if name and name in root else None


def model_lines(cell: Any, summary: dict[str, Any]) -> list[str]:
    """The elites' hold-out MSE of each ensemble and the imagined buffer's admitted share."""
    imagine = _group(cell, summary.get("imagine_group"))
    if imagine is None:
        return ["No imagination: the learner trained on the real data alone."]
    inputs, config = dict(imagine.attrs.get("inputs") or {}), dict(imagine.attrs.get("config") or {})
    lines = []
    for direction in ("forward", "backward"):
        elites = tables.committed_group_by_token(cell, f"elites-{direction}", inputs.get(f"elites-{direction}"))
        if elites is not None:
            s = elites.attrs["summary"]
            lines.append(f"- {direction} ensemble: elites {s['elites']}, mean hold-out MSE {s['elite_mse']:.4g}")
    samples = int(imagine["rewards"].shape[0]) if "rewards" in imagine else 0
    deviation = np.asarray(imagine["deviation"][...]) if "deviation" in imagine and samples else np.zeros(0)
    kept = f"{config.get('keep_percent', float('nan')):g} %"
    dev = f"{np.nanmean(deviation):.3g}" if deviation.size and np.isfinite(deviation).any() else "—"
    lines.append(f"- imagined buffer: {samples:,} samples, {kept} of each rollout step admitted, mean deviation {dev}")
    return lines


def plot_curve(steps: np.ndarray, scores: np.ndarray, paper: float | None, title: str, out: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.2))
    ax.plot(steps, scores, marker="o", markersize=3, label="ours")
    if paper is not None:
        ax.axhline(paper, color="grey", linestyle="--", linewidth=1, label="paper (final)")
    ax.set_xlabel("updates")
    ax.set_ylabel("normalised score")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out


def _data_uri(path: Path) -> str:
    return "data:image/png;base64," + base64.b64encode(path.read_bytes()).decode()


def episode_gif(group: Any) -> bytes:
    """The GIF bytes a record-episode group holds."""
    return np.asarray(group["gif"][...], np.uint8).tobytes()


def episode_caption(summary: dict[str, Any]) -> str:
    """One line under a recorded episode: what it shows, beside the evaluation it belongs to."""
    return (
        f"The final evaluation's first episode: return {summary['return']:.1f} over {summary['length']} steps "
        f"(the evaluation's own run of it: {summary['evaluation_return']:.1f}); {summary['frames']} frames, "
        f"one every {summary['every']} steps, rendered with {summary['backend']}."
    )


def write_episodes(results: pd.DataFrame, out: Path) -> Path | None:
    """Every recorded episode among ``results`` (``tables.cell_results``) as a GIF file under
    ``out``, with ``out/episodes.md`` showing them; None when no cell recorded one."""
    recorded = results[results["episode_group"].notna()] if "episode_group" in results else results.iloc[:0]
    if recorded.empty:
        return None
    out.mkdir(parents=True, exist_ok=True)
    lines = ["# Recorded episodes", ""]
    for row in recorded.sort_values(["task", "base", "method", "seed"]).itertuples():
        episode = store.open_root(row.store, mode="r")[row.episode_group]
        name = f"{row.task}-{row.base}-{row.method}-seed{row.seed}-{row.cell_id[:8]}.gif"
        (out / name).write_bytes(episode_gif(episode))
        lines += [f"## {row.label}", "", f"![{row.label}]({name})", "", episode_caption(episode.attrs["summary"]), ""]
    (out / "episodes.md").write_text("\n".join(lines))
    return out / "episodes.md"


def episode_lines(cell: Any, summary: dict[str, Any]) -> list[str]:
    episode = _group(cell, summary.get("episode_group"))
    if episode is None:
        return []
    uri = "data:image/gif;base64," + base64.b64encode(episode_gif(episode)).decode()
    return ["### An episode", "", f"![recorded episode]({uri})", "", episode_caption(episode.attrs["summary"]), ""]


def cell_page(cfg: CellConfig, summary: dict[str, Any]) -> str:
    """The cell's page as Markdown (its figure embedded), from its committed groups."""
    cell = store.open_root(summary["store"], mode="r")
    paper = paper_score(cfg)
    lines = [
        f"## {cfg.label} ({cfg.preset} preset)",
        "",
        f"Score {summary['score']:.1f} (mean of the last evaluations {summary['last_mean_score']:.1f}); "
        + (f"the paper's {paper:.1f}." if paper is not None else "the paper reports no score for this cell."),
        "",
        "### Models and imagined data",
        "",
        *model_lines(cell, summary),
        "",
    ]
    evaluate = _group(cell, summary.get("evaluate_group"))
    train = (
        tables.committed_group_by_token(cell, "train", dict(evaluate.attrs.get("inputs") or {}).get("train"))
        if evaluate
        else None
    )
    if train is not None and "eval_step" in train:
        with tempfile.TemporaryDirectory() as tmp:
            figure = plot_curve(
                np.asarray(train["eval_step"][...]),
                np.asarray(train["eval_score"][...]),
                paper,
                cfg.label,
                Path(tmp) / "curve.png",
            )
            lines += ["### Learning curve", "", f"![learning curve]({_data_uri(figure)})", ""]
    lines += episode_lines(cell, summary)
    lines += [
        "### Settings beside the paper's",
        "",
        tables.markdown(pd.DataFrame(cell_setting_rows(cfg)).set_index("stage")),
    ]
    return "\n".join(lines)


def terminal_summary(cfg: CellConfig, summary: dict[str, Any], run_url: str | None) -> str:
    """The few lines a finished command prints for a person."""
    paper = paper_score(cfg)
    lines = [
        f"{cfg.label}: score {summary['score']:.1f}"
        + (f" (the paper's {paper:.1f})" if paper is not None else " (no paper score for this cell)"),
        f"artefacts: {summary['store']}",
    ]
    if run_url:
        lines.append(f"run: {run_url}")
    return "\n".join(lines)


def train_summary(results: list[dict[str, Any]], run_url: str | None) -> str:
    """The few lines ``flows.train`` prints for a person: each seed's score beside the paper's
    score for the learner alone (where the paper has one: it trained on the real data), and
    where each seed's results are."""
    lines = []
    for r in results:
        paper = paper_results.SCORES.get((r["dataset"], r["base"]))
        alone = paper is not None and r.get("imagined") is None
        lines.append(
            f"{r['base']} on {r['dataset']} seed {r['seed']}: final score {r['final_score']:.1f}, "
            f"mean of the last evaluations {r['last_mean_score']:.1f}"
            + (f" (the paper's {paper.base:.1f})" if alone and paper is not None else "")
        )
        lines.append(f"  results: {r['out']}")
    if run_url:
        lines.append(f"run: {run_url}")
    return "\n".join(lines)
