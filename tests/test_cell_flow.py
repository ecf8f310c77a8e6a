"""The cell flow on a real (test) Prefect server: every stage runs once, then shows Cached;
deleting one stage's group reruns that stage and the ones after it only."""

from __future__ import annotations

import contextlib
import io
import shutil
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from cabi_core.pipeline.layout import Committed, StageRef, stage_ref
from cabi_core.storage import store
from tests.helpers import CELL_OVERRIDES, STAGES, run_cell, task_states, tiny_cell


@pytest.fixture(scope="module")
def cell_root(tmp_path_factory, prefect_harness) -> Path:
    return tmp_path_factory.mktemp("cells")


def test_first_run_computes_second_is_cached_and_a_deleted_stage_reruns_with_its_downstream(cell_root):
    cfg = tiny_cell()
    first, run1 = run_cell(cfg, cell_root)
    states = task_states(run1, STAGES)
    assert sum(states.values()) == STAGES
    assert all(state == "Completed" for (_, state) in states), states

    second, run2 = run_cell(cfg, cell_root)
    states = task_states(run2, STAGES)
    assert states == Counter(
        {
            ("import-dataset", "Cached"): 1,
            ("fit-dynamics", "Cached"): 2,
            ("select-elites", "Cached"): 2,
            ("fit-cvae", "Cached"): 2,
            ("imagine", "Cached"): 1,
            ("train-agent", "Cached"): 1,
            ("evaluate", "Cached"): 1,
        }
    ), states
    assert second["score"] == first["score"]

    cell_store = Path(first["store"])
    (backward_cvae,) = [p for p in (cell_store / "cvae-backward").iterdir() if p.is_dir()]
    shutil.rmtree(backward_cvae)
    third, run3 = run_cell(cfg, cell_root)
    states = task_states(run3, STAGES)
    assert states == Counter(
        {
            ("import-dataset", "Cached"): 1,
            ("fit-dynamics", "Cached"): 2,
            ("select-elites", "Cached"): 2,
            ("fit-cvae", "Cached"): 1,
            ("fit-cvae", "Completed"): 1,
            ("imagine", "Completed"): 1,
            ("train-agent", "Completed"): 1,
            ("evaluate", "Completed"): 1,
        }
    ), states
    assert third["score"] == pytest.approx(first["score"])  # deterministic on one thread


def test_committed_groups_carry_key_token_and_provenance(cell_root):
    cfg = tiny_cell()
    summary, _ = run_cell(cfg, cell_root)
    root = store.open_root(summary["store"], mode="r")
    for stage in ("dynamics-forward", "elites-backward", "cvae-forward", "imagine", "train", "evaluate"):
        (slot,) = list(root[stage].group_keys())
        attrs = root[f"{stage}/{slot}"].attrs
        assert attrs["complete"] is True and len(attrs["key"]) == 24 and len(attrs["token"]) == 32
        assert {"torch", "zarr", "git_commit", "host", "torch_threads"} <= set(attrs["provenance"])
        assert attrs["ended_at"] >= attrs["started_at"]
    evaluate = root[f"evaluate/{next(iter(root['evaluate'].group_keys()))}"]
    assert np.isclose(evaluate.attrs["summary"]["score"], summary["score"])
    assert len(evaluate["returns"][...]) == cfg.train.final_eval_episodes


def test_a_changed_downstream_setting_reuses_everything_upstream(cell_root):
    """A k sweep over one dataset and seed shares the fitted models: only imagine and after run."""
    cfg = tiny_cell(k=50)
    _, run = run_cell(cfg, cell_root)
    states = task_states(run, STAGES)
    computed = {name for (name, state) in states if state == "Completed"}
    assert computed == {"imagine", "train-agent", "evaluate"}, states


def test_a_stage_task_reuses_a_committed_group_without_a_prefect_record(cell_root):
    """Another machine (or a wiped Prefect database) finds the group committed: no recompute."""
    from tasks.cell import fit_dynamics_task

    cfg = tiny_cell()
    summary, _ = run_cell(cfg, cell_root)
    root = store.open_root(summary["store"], mode="r")
    (slot,) = list(root["dynamics-forward"].group_keys())
    group = root[f"dynamics-forward/{slot}"]
    data_root = store.open_root(str(Path(summary["store"]).parent / "data.zarr"), mode="r")
    (data_slot,) = list(data_root["dataset"].group_keys())
    data_attrs = data_root[f"dataset/{data_slot}"].attrs
    data = Committed(
        StageRef(
            stage="dataset",
            store=str(Path(summary["store"]).parent / "data.zarr"),
            group=f"dataset/{data_slot}",
            key=data_attrs["key"],
        ),
        data_attrs["token"],
    )
    ref = stage_ref("dynamics-forward", summary["store"], {"config": cfg.dynamics, "seed": 0}, {"data": data})
    assert ref.key == group.attrs["key"]
    out = fit_dynamics_task.fn(ref, None, "forward", cfg.dynamics.model_dump(), 0)  # data is never read
    assert out["token"] == group.attrs["token"]


def test_an_uncommitted_group_is_recomputed(cell_root):
    """A half-written group (killed before its commit) is wiped and recomputed, never read."""
    cfg = tiny_cell(seed=5)
    first, _ = run_cell(cfg, cell_root)
    root = store.open_root(first["store"])
    (slot,) = list(root["imagine"].group_keys())
    root[f"imagine/{slot}"].attrs.update({"complete": False})
    again, run = run_cell(cfg, cell_root)
    states = task_states(run, STAGES)
    assert {name for (name, state) in states if state == "Completed"} == {"imagine", "train-agent", "evaluate"}
    assert again["score"] == pytest.approx(first["score"])


def test_report_from_the_store(cell_root, tmp_path):
    """flows.report reads the committed cells: scores per (learner, method, k), Table 9 columns,
    learning curves; a k sweep is never averaged into one column."""
    from flows.report import build_report

    for cfg in (tiny_cell(seed=0), tiny_cell(seed=1), tiny_cell(seed=0, k=50)):  # cached when already run
        run_cell(cfg, cell_root)
    written = build_report(cell_root, tmp_path, export=tmp_path / "first-export" / "tiny")
    assert written["cells"] == str(tmp_path / "cells.csv")  # the report's own table, and the export's beside it
    assert written["export-cells"] == str(tmp_path / "first-export" / "tiny-cells.csv")
    cells = __import__("pandas").read_csv(written["cells"])
    k20 = cells[cells["k"] == 20]
    assert {0, 1} <= set(k20["seed"]) and len(k20) == k20["seed"].nunique()
    scores = (tmp_path / "scores.md").read_text()
    mean, std = k20["score"].mean(), k20["score"].std()
    assert f"{mean:.1f} ± {std:.1f}" in scores
    assert "td3_bc/cabi/50" in scores and "Total" in scores
    disagreement = (tmp_path / "disagreement.md").read_text().splitlines()
    assert disagreement[0].split(" | ")[2:8] == ["b1", "b2", "b3", "f1", "f2", "f3"]
    assert "paper f1" in disagreement[0]  # the paper's Table 9 beside ours (blank for RiskWorld)
    assert (tmp_path / "learning_curves.png").stat().st_size > 1000
    errors = __import__("pandas").read_csv(tmp_path / "model_error.csv", index_col=0)
    assert {"cabi/fwd", "cabi/bwd"} <= set(errors.columns)
    assert errors.loc["riskworld-random", "cabi/fwd"] > 0  # against RiskWorld's true dynamics
    table8 = __import__("pandas").read_csv(tmp_path / "prediction_error.csv", index_col=0)
    row = table8.loc["riskworld-random"]
    with_models = [p for p in cell_root.glob("riskworld-random/seed*.zarr") if (p / "imagine").exists()]
    assert row["seeds"] == len(with_models) >= 2  # other tests of this module add seeds
    assert 0 < row["fwd_admitted"] <= row["fwd_model"] and 0 < row["bwd_admitted"] <= row["bwd_model"]
    assert "riskworld-random" in (tmp_path / "data_sources.csv").read_text()

    # the study's results as data, and its page from those files alone
    from cabi_core.reporting import study_data

    stem = tmp_path / "results" / "tiny"
    study_data.write_study(cell_root, stem)
    exported, evaluations = study_data.read_study(stem)
    assert len(exported) == len(cells) and set(exported["cell_id"]) == set(cells["cell_id"])
    assert set(evaluations["cell_id"]) == set(exported["cell_id"]) and len(evaluations) >= len(exported)
    imagined = exported[exported["method"] != "none"]
    assert len(imagined) and (imagined["elite_mse_forward"] > 0).all() and (imagined["elite_mse_backward"] > 0).all()
    assert all(__import__("json").loads(c)["task"] == "riskworld-random" for c in exported["settings"])
    assert exported["score"].tolist() == cells.set_index("cell_id").loc[exported["cell_id"], "score"].tolist()
    # each cell names the bytes it trained on: RiskWorld draws its data per seed
    assert exported["data_digest"].str.fullmatch("[0-9a-f]{16}").all()
    assert (exported.groupby("seed")["data_digest"].nunique() == 1).all()
    assert exported["data_digest"].nunique() == exported["seed"].nunique()
    # each cell's stage times, read from the groups it used: a seed's models are its k values'
    minutes = exported[study_data.STAGE_MINUTES]
    assert (minutes[["minutes_train", "minutes_evaluate"]] > 0).all().all()
    assert (minutes.loc[imagined.index, study_data.STAGE_MINUTES[:5]] > 0).all().all()
    assert minutes.loc[exported["method"] == "none", "minutes_imagine"].isna().all()
    fits = imagined.groupby("seed")["minutes_dynamics_forward"].nunique()
    assert (fits == 1).all()
    notes: list[str] = []
    study_data.write_study(cell_root, stem, models=study_data.read_model_tables(stem), log=notes.append)
    assert notes == [f"{stem}-cells.csv: 0 cells kept from the file (not in this store), {len(cells)} from the store"]
    assert study_data.read_study(stem)[0].equals(exported)  # exported again: the same cells, none twice
    models = study_data.read_model_tables(stem)  # Tables 8 and 9, as the report computed them
    assert models["prediction-error"].loc["riskworld-random", "fwd_model"] == pytest.approx(row["fwd_model"], rel=1e-5)
    assert ("riskworld-random", "cabi") in models["disagreement"].index
    page = study_data.results_page(stem, tmp_path / "page-curves.png", "python -m flows.report --from-files")
    assert "| riskworld-random |" in page and "CABI k=50+X" in page
    assert "(Table 8)" in page and "(Table 9" in page
    timing = page.split("## Wall time of each stage")[1].split("## ")[0]
    assert "| dynamics forward |" in timing and "no cell of this kind" not in timing


def test_an_export_onto_other_data_is_refused_before_any_table(cell_root, tmp_path, monkeypatch):
    """flows.report --export onto files whose cells of the same dataset read other data stops
    before Tables 8 and 9 (the costly part) and writes nothing there."""
    from cabi_core.reporting import study_data
    from flows.report import build_report

    run_cell(tiny_cell(seed=0), cell_root)  # cached when already run
    mine = tmp_path / "mine"
    study_data.write_study(cell_root, mine, models={}, log=lambda _: None)
    cells, evaluations = study_data.read_study(mine)
    other = cells.head(1).assign(cell_id="elsewhere", data_rows=cells["data_rows"].iloc[0] + 1)
    stem = tmp_path / "study" / "theirs"
    stem.parent.mkdir()
    other.to_csv(f"{stem}-cells.csv", index=False)
    evaluations.head(0).to_csv(f"{stem}-evaluations.csv", index=False)
    before = {p.name: p.read_bytes() for p in stem.parent.iterdir()}

    def no_tables(root):
        raise AssertionError("Tables 8 and 9 computed before the refusal")

    monkeypatch.setattr(study_data, "model_tables", no_tables)
    with pytest.raises(study_data.StudyMergeError, match="data_rows"):
        build_report(cell_root, tmp_path / "out", export=stem)
    assert {p.name: p.read_bytes() for p in stem.parent.iterdir()} == before
    assert not (tmp_path / "out").exists()


def test_grid_inline_publishes_scores_and_figures(cell_root):
    """The grid flow over two methods: one cell reused (Cached stages), one new; the score
    table, the report and the figures as artifacts; the Figure 4 panels on disk."""
    from prefect.client.orchestration import get_client

    from flows.grid import grid_flow

    state = grid_flow(
        datasets=["riskworld-random"],
        seeds=[0],
        methods=["cabi", "bomi"],
        preset="quick",
        overrides=CELL_OVERRIDES,
        root=str(cell_root),
        parallelism=2,
        return_state=True,
    )
    assert state.is_completed(), state
    out = state.result()
    assert out["cells"] == 2
    row = out["table"][0]
    assert row["dataset"] == "riskworld-random" and "td3_bc/bomi" in row and "td3_bc/cabi" in row
    figures = cell_root / "figures" / out["grid"]
    assert (figures / "riskworld.png").stat().st_size > 1000
    # each method's agent in its own group, both still committed after the two ran side by side
    cells = store.open_root(str(cell_root / "riskworld-random" / "seed0.zarr"), mode="r")
    trains = {cells[s["evaluate_group"]].attrs["inputs"]["train"] for s in out["scores"]}
    assert len(trains) == 2
    assert {g.attrs["token"] for _, g in cells["train"].groups()} >= trains
    assert (figures / "learning_curves.png").stat().st_size > 1000
    with get_client(sync_client=True) as client:
        keys = {a.key for a in client.read_latest_artifacts()}
    assert {
        f"{kind}-{out['grid']}"
        for kind in ("grid-scores", "grid-report", "grid-figures", "riskworld-study", "grid-progress", "grid-paper")
    } <= keys
    # the paper's layout, published as the cells finished: one version per finished cell, the last
    # with both: the BOMI+X column and the CABI+X one (k = 20), no total over unlike columns
    from prefect.client.schemas.filters import (
        ArtifactCollectionFilter,
        ArtifactCollectionFilterKey,
        ArtifactFilter,
        ArtifactFilterKey,
    )

    with get_client(sync_client=True) as client:
        key = ArtifactFilterKey(any_=[f"grid-paper-{out['grid']}"])
        versions = client.read_artifacts(artifact_filter=ArtifactFilter(key=key))
    assert len(versions) >= 2
    latest = max(versions, key=lambda a: a.created).data
    row = next(line for line in latest.splitlines() if line.startswith("| riskworld-random | td3_bc"))
    cabi, bomi = (f"{s['score']:.1f} ± 0.0" for m in ("cabi", "bomi") for s in out["scores"] if s["method"] == m)
    assert cabi in row and bomi in row and "Total" not in latest
    # each cell run carries its page: models, imagined data, its curve, its settings beside the paper's
    with get_client(sync_client=True) as client:
        pages = client.read_latest_artifacts(
            artifact_filter=ArtifactCollectionFilter(
                key=ArtifactCollectionFilterKey(like_="cell-page-riskworld-random%")
            )
        )
    from tasks.run_log import artifact_key

    grids_cabi = next(s for s in out["scores"] if s["method"] == "cabi")
    want = artifact_key("cell-page", "riskworld-random", "td3_bc", "cabi", "seed0", grids_cabi["cell_id"][:8])
    page = next(a.data for a in pages if a.key == want)
    assert "forward ensemble: elites" in page and "backward ensemble: elites" in page
    assert "20 % of each rollout step admitted" in page and "data:image/png;base64," in page
    assert "| imagination | reward_penalty | 3 | 3 |" in page and "the paper reports no score" in page


def test_grid_params_are_validated_before_any_cell(cell_root):
    from pydantic import ValidationError

    from flows.grid import GridParams

    assert len(GridParams(datasets=["paper"], seeds=[0]).cells()) == 27
    assert len(GridParams(datasets=["adroit"], seeds=[0, 1]).cells()) == 24
    assert len(GridParams(datasets=["hopper-medium"], seeds=[0], k=[0, 10, 20, 50, 100]).cells()) == 5
    for bad in (
        {"datasets": ["hopper-mediocre"]},
        {"seeds": [-1]},
        {"k": [120]},
        {"eta": [0.0]},
        {"methods": ["dreamer"]},
        {"mode": "everywhere"},
        {"parallelism": 0},
        {"datasets": []},
        {"horizon": 0},
        {"unknown": 1},
    ):
        with pytest.raises((ValidationError, ValueError)):
            GridParams(**bad)


def test_a_corrupted_chunk_reruns_its_stage_and_what_follows(cell_root):
    """An altered chunk is caught by the checksums at the next run: the stage (and everything
    downstream) is recomputed instead of being read, and the result is the same."""
    cfg = tiny_cell(seed=7)
    first, _ = run_cell(cfg, cell_root)
    (slot,) = [p for p in (Path(first["store"]) / "imagine").iterdir() if p.is_dir()]
    chunk = next(p for p in (slot / "observations").rglob("*") if p.is_file() and p.name != "zarr.json")
    data = bytearray(chunk.read_bytes())
    data[len(data) // 2] ^= 0xFF
    chunk.write_bytes(bytes(data))
    again, run = run_cell(cfg, cell_root)
    states = task_states(run, STAGES)
    assert {name for (name, state) in states if state == "Completed"} == {"imagine", "train-agent", "evaluate"}
    assert again["score"] == pytest.approx(first["score"])


def test_results_page_from_the_store(cell_root, tmp_path):
    """The study's results page: both arms beside each other with their test, the figure, the
    budgets and stage times, all read from the store."""
    import re

    from flows.report import main as report_main

    for seed in (0, 1):  # CABI cells are cached from the tests above; the plain learner is new
        run_cell(tiny_cell(seed=seed), cell_root)
        run_cell(tiny_cell(seed=seed, method="none"), cell_root)
    page = tmp_path / "docs" / "results.md"
    assert report_main(["--root", str(cell_root), "--out", str(tmp_path / "report"), "--results", str(page)]) == 0
    text = page.read_text()
    assert (tmp_path / "docs" / "results-curves.png").stat().st_size > 1000
    assert "![learning curves](results-curves.png)" in text
    row = next(line for line in text.splitlines() if line.startswith("| riskworld-random | td3_bc |"))
    # seeds per arm: at least our two (other tests of this module add CABI cells of other seeds)
    counts = re.search(
        r"\| (\d+) / (\d+) \| -?\d+\.\d ± \d+\.\d \| -?\d+\.\d ± \d+\.\d \| [+-]\d+\.\d \| [01]\.\d{3} \|", row
    )
    assert counts and int(counts.group(1)) >= 2 and int(counts.group(2)) >= 2, row
    assert "generated, " in row  # RiskWorld's data is generated, and the page says so
    assert "Wall time of each stage" in text and "fit-dynamics" not in text.split("Wall time")[0]
    times = text.split("Wall time of each stage")[1]
    assert "dynamics-forward" in times and "train" in times
    assert "quick" in text.split("## Budgets")[1]


def latest_artifact(key: str):
    from prefect.client.orchestration import get_client
    from prefect.client.schemas.filters import ArtifactFilter, ArtifactFilterKey

    with get_client(sync_client=True) as client:
        (artifact,) = client.read_latest_artifacts(artifact_filter=ArtifactFilter(key=ArtifactFilterKey(any_=[key])))
    data = artifact.data
    if artifact.type == "table" and isinstance(data, str):
        data = __import__("json").loads(data)
    return artifact, data


def run_grid_state(**kwargs):
    from flows.grid import grid_flow

    return grid_flow(preset="quick", overrides=CELL_OVERRIDES, parallelism=1, return_state=True, **kwargs)


def run_log(flow_run_id, must_hold: list[str], timeout: float = 30.0) -> str:
    """A run's log as the server has it (logs arrive in batches: wait for the lines expected)."""
    from prefect.client.orchestration import get_client
    from prefect.client.schemas.filters import LogFilter, LogFilterFlowRunId

    deadline = time.monotonic() + timeout
    with get_client(sync_client=True) as client:
        while True:
            logs = client.read_logs(log_filter=LogFilter(flow_run_id=LogFilterFlowRunId(any_=[flow_run_id])))
            text = "\n".join(log.message for log in logs)
            if all(line in text for line in must_hold) or time.monotonic() > deadline:
                return text
            time.sleep(1)


def test_grids_keep_their_own_figures_and_artifacts(cell_root):
    """Two grids over one root, seed 0 and seed 1: each figure draws exactly its own cell (a
    figure picked by dataset would average both, and whatever else the root holds), and each
    grid's artifacts and figure files keep their own names, so the second replaces nothing."""
    from cabi_core.pipeline.layout import cell_id
    from cabi_core.reporting import tables

    outs, runs = {}, {}
    for seed in (0, 1):  # both cells are cached by the tests above, or computed here
        state = run_grid_state(datasets=["riskworld-random"], seeds=[seed], root=str(cell_root))
        assert state.is_completed(), state
        outs[seed], runs[seed] = state.result(), state.state_details.flow_run_id
    assert outs[0]["grid"] != outs[1]["grid"]
    every = tables.cell_curves(cell_root)
    assert set(every["seed"]) >= {0, 1}
    for seed, out in outs.items():
        drawn = __import__("pandas").read_csv(cell_root / "figures" / out["grid"] / "learning_curves.csv")
        assert set(drawn["cell_id"]) == {cell_id(tiny_cell(seed=seed))} and set(drawn["seed"]) == {seed}
        (score,) = [s["score"] for s in out["scores"]]
        _, rows = latest_artifact(f"grid-scores-{out['grid']}")
        assert rows[0]["td3_bc/cabi"] == f"{score:.1f} ± 0.0"  # still this grid's own table
        _, markdown = latest_artifact(f"grid-figures-{out['grid']}")
        assert str(cell_root / "figures" / out["grid"] / "learning_curves.png") in markdown
        # the log says each cell's result and progress as it ends, and the table at the end
        lines = [
            f"cell {tiny_cell(seed=seed).label} done: score {score:.1f} (mean of the last evaluations",
            "; 1 / 1 cells done, ETA 0 s",
            f"grid {out['grid']}: normalised scores (mean ± std over seeds)",
        ]
        log = run_log(runs[seed], lines)
        assert all(line in log for line in lines), log[-3000:]


def test_a_sweeps_curves_are_one_line_per_k(cell_root):
    """Curves are grouped by every setting that tells the grid's cells apart, here k."""
    from cabi_core.reporting import tables
    from flows.grid import grid_curves

    for cfg in (tiny_cell(seed=0), tiny_cell(seed=0, k=50)):
        run_cell(cfg, cell_root)
    results = tables.cell_results(cell_root)
    sweep = results[(results["seed"] == 0) & (results["method"] == "cabi") & results["k"].isin([20, 50])]
    curves, by = grid_curves(str(cell_root), sweep.to_dict(orient="records"))
    assert by == ("base", "method", "k")
    assert set(curves["k"]) == {20.0, 50.0} and curves["cell_id"].nunique() == 2


def test_a_failed_grid_does_not_replace_the_last_complete_table(cell_root, shared_dir, monkeypatch, tmp_path):
    """The same grid twice, the second time without its data: it fails with one line naming the
    cell and the problem, and the grid's keyed table stays the complete one; the partial table
    is attached to the failed run only."""
    from prefect.client.orchestration import get_client
    from prefect.client.schemas.filters import ArtifactFilter, ArtifactFilterFlowRunId

    grid = {"datasets": ["door-human"], "seeds": [0], "methods": ["none"], "root": str(cell_root)}
    monkeypatch.setenv("CABI_DOWNLOAD", "0")
    monkeypatch.setenv("CABI_DATASET_DIR", str(shared_dir / "data" / "d4rl"))
    good = run_grid_state(**grid)
    assert good.is_completed(), good
    name = good.result()["grid"]
    for var, value in (
        ("CABI_DATASET_DIR", tmp_path / "nothing"),
        ("D4RL_DATASET_DIR", tmp_path / "nothing"),
        ("MINARI_DATASETS_PATH", tmp_path / "nothing"),
        ("CABI_REBUILT_DIR", tmp_path / "nothing"),
    ):
        monkeypatch.setenv(var, str(value))
    failed = run_grid_state(**grid)
    assert failed.is_failed()
    assert failed.message.startswith("1 of 1 cells failed: door-human/bcq/none/seed0: DatasetNotFoundError: ")
    assert failed.message.endswith("not found.") and "\n" not in failed.message
    _, rows = latest_artifact(f"grid-scores-{name}")
    assert rows[0]["dataset"] == "door-human" and "±" in rows[0]["bcq/none"]
    with get_client(sync_client=True) as client:
        attached = client.read_artifacts(
            artifact_filter=ArtifactFilter(flow_run_id=ArtifactFilterFlowRunId(any_=[failed.state_details.flow_run_id]))
        )
    table_artifacts = [a for a in attached if a.type == "table"]
    assert table_artifacts and all(a.key is None and "INCOMPLETE" in (a.description or "") for a in table_artifacts)


def test_a_grids_k_sweep_rolls_out_once_per_seed(cell_root, tmp_path):
    """Two k values of one seed: the first cell's imagine stage rolls out once for both and
    commits both buffers; the second cell finds its own Cached, equal to what it makes alone."""
    from flows.grid import grid_flow

    state = grid_flow(
        datasets=["riskworld-random"],
        seeds=[3],
        k=[20, 100],
        preset="quick",
        overrides=CELL_OVERRIDES,
        root=str(cell_root),
        return_state=True,
    )
    assert state.is_completed(), state
    cells = store.open_root(str(cell_root / "riskworld-random" / "seed3.zarr"), mode="r")
    imagined = {g.attrs["config"]["keep_percent"]: g for _, g in cells["imagine"].groups()}
    assert set(imagined) == {20.0, 100.0}
    assert imagined[20.0].attrs["rolled_out_with"] == ["cabi k=100"]
    assert imagined[100.0].attrs["rolled_out_with"] == ["cabi k=20"]
    assert imagined[20.0].attrs["started_at"] == imagined[100.0].attrs["started_at"]  # one computation

    alone, run = run_cell(tiny_cell(seed=3, k=100), tmp_path / "alone")
    assert Counter(task_states(run, STAGES))[("imagine", "Completed")] == 1
    solo = store.open_root(alone["store"], mode="r")
    (slot,) = list(solo["imagine"].group_keys())
    shared, own = store.read_transitions(imagined[100.0]), store.read_transitions(solo[f"imagine/{slot}"])
    assert f"imagine/{slot}" == imagined[100.0].path  # the group the cell's own stage uses
    np.testing.assert_array_equal(shared.next_observations, own.next_observations)
    np.testing.assert_array_equal(shared.rewards, own.rewards)
    np.testing.assert_array_equal(shared.extras["deviation"], own.extras["deviation"])
    assert alone["score"] == pytest.approx(next(s["score"] for s in state.result()["scores"] if s["k"] == 100))


def test_a_plan_prices_only_the_stages_a_store_does_not_hold(cell_root, tmp_path, monkeypatch):
    """A grid started before: its committed models, buffers and agents cost nothing in ``--plan``;
    a stage downstream of one the store lost is priced again, one beside it is not, and a cell
    whose result was written before the loss is no longer done."""
    from cabi_core.pipeline.layout import cell_id
    from flows.grid import GridParams
    from flows.grid.cli import print_plan
    from flows.grid.committed import held_shares
    from flows.grid.pricing import plan

    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    run_cell(tiny_cell(seed=4), cell_root)
    root = tmp_path / "root"
    shutil.copytree(cell_root / "riskworld-random", root / "riskworld-random")
    fits = {f"fit-{kind}-{d}" for kind in ("dynamics", "cvae") for d in ("forward", "backward")}

    def committed_stages(cell) -> set[str]:
        held = held_shares(cell, str(root))
        assert set(held.values()) <= {1.0}  # no checkpoint of a stage in flight: only committed stages
        return set(held)

    assert committed_stages(tiny_cell(seed=4)) == fits | {"imagine", "train-agent", "evaluate"}
    assert committed_stages(tiny_cell(seed=4, k=37)) == fits  # a new k: its models only
    assert committed_stages(tiny_cell(seed=8)) == set()

    params = GridParams(
        datasets=["riskworld-random"], seeds=[4], k=[20, 37], preset="quick", overrides=CELL_OVERRIDES, root=str(root)
    )
    cells = params.cells()
    assert cells[1].imagination.keep_percent == 37

    def statuses() -> list[str]:
        # not capsys: a Prefect console handler made while it captures would outlive it
        with contextlib.redirect_stdout(io.StringIO()) as out:
            assert print_plan(params) == 0
        table = out.getvalue().split("minutes per stage")[1].splitlines()
        rows = [line.split() for line in table if "riskworld-random/td3_bc/cabi/seed4" in line]
        return ["done" if row[-1] == "done" else " ".join(row[-3:]) for row in rows]

    def prices() -> list[dict[str, float]]:
        """Each cell's price of its fits and rollout (the table rounds a quick cell's seconds away)."""
        held = {cell_id(c): held_shares(c, str(root)) for c in cells}
        done = {c for c, stages in held.items() if stages.get("evaluate") == 1.0}
        priced = plan(cells, parallelism=1, cache=tmp_path / "rates.json", progress=held, done=done, log=lambda _: None)
        return [{k: v for k, v in e.stages.items() if k.startswith("fit-") or k == "imagine"} for e in priced["cells"]]

    assert statuses() == ["done", "4 stages held"]
    k37 = prices()[1]  # its own rollout: the done k = 20 cell claims none of that work
    assert k37.pop("imagine") > 0 and set(k37.values()) == {0.0}

    seed4 = root / "riskworld-random" / "seed4.zarr"
    (ensemble,) = [p for p in (seed4 / "dynamics-backward").iterdir() if p.is_dir()]
    shutil.rmtree(ensemble)
    assert committed_stages(tiny_cell(seed=4)) == fits - {"fit-dynamics-backward"}
    # the k = 20 cell's result record stands, but its run would refit, imagine and train again
    assert statuses() == ["3 stages held", "3 stages held"]
    k20, k37 = prices()
    assert k20.pop("fit-dynamics-backward") > 0 and k20.pop("imagine") > 0 and set(k20.values()) == {0.0}
    assert set(k37.values()) == {0.0}  # the refit and the rollout are k = 20's, shared
