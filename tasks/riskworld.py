"""Prefect tasks specific to the RiskWorld study (collect the dataset, report), and the study's
figure and table, built here once for both the study flow and the grid's RiskWorld cells."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import pandas as pd
from prefect import task
from prefect.cache_policies import NONE

from cabi_core.datasets.riskworld import collect_random_dataset
from cabi_core.envs.riskworld import RiskWorldConfig
from cabi_core.pipeline import store
from cabi_core.pipeline.layout import StageRef
from cabi_core.pipeline.stages import committed_group
from cabi_core.reporting.figures import riskworld_figure
from cabi_core.reporting.metrics import riskworld_stats
from cabi_core.transitions import Transitions
from tasks.cell import STAGE_TASK, run_stage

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


@task(name="collect-riskworld-random", **STAGE_TASK)
def collect_dataset_task(ref: StageRef, steps: int, seed: int, env: RiskWorldConfig) -> dict:
    def compute(group) -> dict:
        store.write_transitions(group, collect_random_dataset(steps, seed, env))
        return {
            "task": "riskworld-random",
            "source": "generated",
            "steps": steps,
            "seed": seed,
            "env": env,
            "policy": "uniform random",
            "summary": {"transitions": steps},
        }

    return run_stage(ref, compute)


@task(name="riskworld-report", cache_policy=NONE, persist_result=False)
def report_task(groups: dict[str, StageRef], out_dir: str, seed: int, env: RiskWorldConfig) -> dict:
    """Write riskworld.csv and riskworld.png from the committed buffers; return both paths."""
    buffers = {label: store.read_transitions(committed_group(ref)) for label, ref in groups.items()}
    out = Path(out_dir)
    figure, table = figure_and_table({seed: buffers}, out, env)
    table.to_csv(out / "riskworld.csv", index=False, float_format="%.6g")
    return {"csv": str(out / "riskworld.csv"), "figure": str(figure), "table": table.to_dict(orient="records")}
