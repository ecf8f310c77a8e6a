"""The grid with ``seed_layout='stacked'``: the seeds of one dataset and method train together,
but each cell keeps its own groups, so the unit of caching is still the (dataset, seed) cell."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import pytest
import torch

from cabi_core.storage import store
from flows.grid import GridParams, can_stack
from tests.helpers import CELL_OVERRIDES, STAGES, run_cell, task_states, tiny_cell


def train_group(root: Path, seed: int):
    cells = store.open_root(str(root / "riskworld-random" / f"seed{seed}.zarr"), mode="r")
    (slot,) = list(cells["train"].group_keys())
    return cells[f"train/{slot}"]


def weights(group) -> dict[str, torch.Tensor]:
    state = torch.load(io.BytesIO(np.asarray(group["learner_state"][...]).tobytes()), weights_only=True)
    return state["modules"]["actor"]


def test_units_group_seeds_only_where_the_learner_stacks():
    stacked = GridParams(
        datasets=["hopper-medium", "door-human"], seeds=[0, 1, 2], preset="quick", seed_layout="stacked"
    )
    units = stacked.units()
    by_task = {u[0].task: [c.seed for c in u] for u in units if len(u) > 1}
    assert by_task == {"hopper-medium": [0, 1, 2]}  # door-human's BCQ trains alone in fp32 (slower stacked)
    assert sum(len(u) for u in units) == len(stacked.cells()) == 6
    in_bf16 = stacked.model_copy(update={"seed_precision": "bf16"}).units()
    assert sorted((u[0].task, len(u)) for u in in_bf16) == [("door-human", 3), ("hopper-medium", 3)]
    assert all(len(u) == 1 for u in GridParams(datasets=["hopper-medium"], seeds=[0, 1]).units())
    iql_adroit = GridParams(datasets=["door-human"], seeds=[0], base="iql").cells()[0]
    assert not can_stack(iql_adroit) and not can_stack(iql_adroit, "bf16")  # actor dropout is not stacked


def test_stacked_seeds_commit_each_cells_own_groups_and_equal_single_training(tmp_path, prefect_harness):
    from flows.grid import grid_flow

    stacked_root, single_root = tmp_path / "stacked", tmp_path / "single"
    state = grid_flow(
        datasets=["riskworld-random"],
        seeds=[0, 1],
        preset="quick",
        overrides=CELL_OVERRIDES,
        root=str(stacked_root),
        parallelism=1,
        seed_layout="stacked",
        return_state=True,
    )
    assert state.is_completed(), state
    assert len(state.result()["scores"]) == 2
    for seed in (0, 1):
        layout = dict(train_group(stacked_root, seed).attrs["layout"])
        assert layout["layout"] == "stacked" and layout["seeds_together"] == [0, 1]

    # a cell run alone afterwards finds every stage done: caching is per cell
    _, run = run_cell(tiny_cell(seed=1), stacked_root)
    assert sum(task_states(run, STAGES).values()) == STAGES
    assert {s for (_, s) in task_states(run, STAGES)} == {"Cached"}

    # the seeds run again: every stage Cached, and no stacked training task with nothing to do
    from flows.single import seeds_flow

    again = seeds_flow(cells=[tiny_cell(seed=0), tiny_cell(seed=1)], root=str(stacked_root), return_state=True)
    assert again.is_completed(), again
    states = task_states(again.state_details.flow_run_id, 2 * STAGES)
    assert sum(states.values()) == 2 * STAGES
    assert {s for (_, s) in states} == {"Cached"}
    assert "train-agents-stacked" not in {name for (name, _) in states}

    # and the stacked agent is the one the single layout trains, up to float rounding
    run_cell(tiny_cell(seed=1), single_root)
    single = train_group(single_root, 1)
    assert dict(single.attrs["layout"])["layout"] == "single"
    a, b = weights(train_group(stacked_root, 1)), weights(single)
    assert a.keys() == b.keys()
    worst = max(float((a[k] - b[k]).abs().max()) for k in a)
    # rounding (bmm vs mm) grows over training: an ulp at a ReLU kink becomes an lr-sized Adam step
    # (0.036 after 300 updates of the 3 x 256 default); another seed's agent differs by ~1.4
    other = weights(train_group(stacked_root, 0))
    apart = max(float((other[k] - b[k]).abs().max()) for k in a)
    assert worst < 0.05 * apart, (worst, apart)
    leftovers = [p for p in (stacked_root / "riskworld-random").rglob("*") if "checkpoints" in p.parts and p.is_file()]
    assert leftovers == []  # both checkpoint generations are removed once the groups are committed


def test_seeds_flow_refuses_cells_that_differ_in_more_than_the_seed(tmp_path, prefect_harness):
    from flows.single import seeds_flow

    with pytest.raises(ValueError, match="differ only in their seed"):
        seeds_flow(cells=[tiny_cell(seed=0), tiny_cell(seed=1, method="bomi")], root=str(tmp_path))
