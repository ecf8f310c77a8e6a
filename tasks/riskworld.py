"""Prefect tasks specific to the RiskWorld study: collect the dataset, score buffers, report."""

from __future__ import annotations

from pathlib import Path

import pandas as pd
from prefect import task
from prefect.cache_policies import NONE

from cabi_core import store
from cabi_core.datasets.riskworld import collect_random_dataset
from cabi_core.envs.riskworld import RiskWorldConfig
from cabi_core.figures import riskworld_figure
from cabi_core.metrics import riskworld_stats

TABLE_COLUMNS = ["method", "samples", "danger_share", "outside_share", "true_state_error",
                 "true_reward_error", "gen_danger_share", "gen_outside_share", "seed"]


@task(name="collect-riskworld-random", cache_policy=NONE, persist_result=False)
def collect_dataset_task(store_path: str, steps: int, seed: int, env: RiskWorldConfig) -> str:
    root = store.open_root(store_path)
    group = store.begin_group(root, "dataset")
    data = collect_random_dataset(steps, seed, env)
    store.write_transitions(group, data)
    store.commit_group(group, {"task": "riskworld-random", "source": "generated", "steps": steps,
                               "seed": seed, "env": env, "policy": "uniform random",
                               "provenance": store.provenance()})
    return "dataset"


@task(name="riskworld-report", cache_policy=NONE, persist_result=False)
def report_task(store_path: str, groups: dict[str, str], out_dir: str, seed: int, env: RiskWorldConfig) -> dict:
    """Write riskworld.csv and riskworld.png from the committed buffers; return both paths."""
    root = store.open_root(store_path, mode="r")
    buffers = {label: store.read_transitions(root[name]) for label, name in groups.items()}
    rows = [{"method": label, **riskworld_stats(buf, env), "seed": seed}
            for label, buf in buffers.items() if label != "dataset"]
    table = pd.DataFrame(rows, columns=TABLE_COLUMNS)
    out = Path(out_dir)
    table.to_csv(out / "riskworld.csv", index=False, float_format="%.6g")
    panels = {k: buffers[k] for k in ["dataset", "forward", "reverse", "bomi", "cabi"] if k in buffers}
    riskworld_figure(panels, out / "riskworld.png")
    return {"csv": str(out / "riskworld.csv"), "figure": str(out / "riskworld.png"),
            "table": table.to_dict(orient="records")}
