"""Matplotlib figures; every function writes a file and returns its path (headless Agg)."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.lines import Line2D

from cabi_core.envs import riskworld
from cabi_core.reporting.metrics import generated_states
from cabi_core.transitions import Transitions

PANEL_TITLES = {
    "dataset": "RiskWorld-random (real)",
    "forward": "Forward model",
    "reverse": "Reverse model",
    "bomi": "BOMI (no check)",
    "cabi": "CABI (double check)",
    "ev20": "EV-20",
}


def riskworld_figure(panels: Mapping[str, Transitions], path: str | Path, max_points: int = 4000) -> Path:
    """Figure 4 of the paper: one panel per buffer, its (generated) states over the map.

    Real data shows next states; imagined buffers show the states the models invented, forward
    steps in blue and backward steps in orange. D2 (danger) and D3 (goal) are drawn; D is the
    frame.
    """
    path = Path(path)
    names = list(panels)
    fig, axes = plt.subplots(1, len(names), figsize=(3.2 * len(names), 3.4), squeeze=False)
    rng = np.random.default_rng(0)
    for ax, name in zip(axes[0], names, strict=False):
        data = panels[name]
        states = generated_states(data) if name != "dataset" else data.next_observations
        idx = rng.permutation(len(states))[:max_points]
        direction = data.extras.get("direction")
        colours = (
            np.where(np.asarray(direction)[idx] == 1, "tab:orange", "tab:blue")
            if direction is not None and name != "dataset"
            else "tab:gray"
        )
        ax.scatter(states[idx, 0], states[idx, 1], s=2, c=colours, alpha=0.5, linewidths=0)
        _draw_regions(ax)
        if direction is not None and name != "dataset" and len(np.unique(np.asarray(direction)[idx])) > 1:
            _direction_legend(ax)
        ax.set_title(PANEL_TITLES.get(name, name), fontsize=9)
        ax.set_xlim(-2.0, 2.0)
        ax.set_ylim(-2.0, 2.0)
        ax.set_aspect("equal")
        ax.tick_params(labelsize=7)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=130)
    plt.close(fig)
    return path


def _direction_legend(ax) -> None:
    """Which colour is which direction, on panels that hold both (BOMI, CABI)."""
    handles = [
        Line2D([], [], marker="o", ls="", color=colour, markersize=4, label=label)
        for colour, label in (("tab:blue", "forward"), ("tab:orange", "backward"))
    ]
    ax.legend(handles=handles, loc="lower right", fontsize=7, framealpha=0.8, handletextpad=0.2)


def _draw_regions(ax) -> None:
    b = riskworld.BOUND
    ax.add_patch(plt.Rectangle((-b, -b), 2 * b, 2 * b, fill=False, lw=1.0, color="black"))
    ax.add_patch(plt.Circle(tuple(riskworld.DANGER_CENTER), riskworld.DANGER_RADIUS, color="red", alpha=0.25, lw=0))
    ax.add_patch(plt.Circle(tuple(riskworld.GOAL_CENTER), riskworld.GOAL_RADIUS, color="green", alpha=0.25, lw=0))
    ax.add_patch(
        plt.Circle(tuple(riskworld.START_CORNER), riskworld.START_RADIUS, fill=False, ls="--", lw=0.7, color="gray")
    )
