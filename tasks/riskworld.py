"""Prefect tasks specific to the RiskWorld study: collect the dataset, report its figure and table."""

from __future__ import annotations

from pathlib import Path

from prefect import task
from prefect.cache_policies import NONE

from cabi_core.datasets.riskworld import collect_random_dataset
from cabi_core.envs.riskworld import RiskWorldConfig
from cabi_core.pipeline.layout import StageRef
from cabi_core.pipeline.stages import committed_group
from cabi_core.reporting.riskworld import figure_and_table
from cabi_core.storage import store
from tasks.cell import STAGE_TASK, run_stage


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
