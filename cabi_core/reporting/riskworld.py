"""The RiskWorld study's Figure 4 and its table, built once for the study flow and for the grid's
RiskWorld cells, so the two can never draw or count differently."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import pandas as pd

from cabi_core.envs.riskworld import RiskWorldConfig
from cabi_core.reporting.figures import riskworld_figure
from cabi_core.reporting.metrics import riskworld_stats
from cabi_core.transitions import Transitions

TABLE_COLUMNS = [
    "method",
    "samples",
    "danger_share",
    "outside_share",
    "true_state_error",
    "true_reward_error",
    "gen_danger_share",
    "gen_outside_share",
    "seed",
]
#: Figure 4's panels, left to right; ``dataset`` is the real data, the others imagination methods
PANELS = ("dataset", "forward", "reverse", "bomi", "cabi")


def figure_and_table(
    buffers_by_seed: Mapping[int, Mapping[str, Transitions]], out: Path, env: RiskWorldConfig | None = None
) -> tuple[Path, pd.DataFrame]:
    """Figure 4 from the lowest seed's buffers as ``out/riskworld.png`` (the real data's panel
    when a ``dataset`` buffer is given), and the table: one row per seed and imagination method,
    in the order given (region shares and true one-step errors against RiskWorld's dynamics)."""
    rows = [
        {"method": label, **riskworld_stats(buffer, env), "seed": seed}
        for seed, buffers in sorted(buffers_by_seed.items())
        for label, buffer in buffers.items()
        if label != "dataset"
    ]
    first = buffers_by_seed[min(buffers_by_seed)]
    figure = riskworld_figure({k: first[k] for k in PANELS if k in first}, Path(out) / "riskworld.png")
    return figure, pd.DataFrame(rows, columns=TABLE_COLUMNS)
