"""A study's results as data: the page is rebuilt from the two exported files alone."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from cabi_core.reporting import beside_paper, study_data

SCORES = {0: [10.0, 11.0, 12.0], 20: [14.0, 15.0, 16.5], 100: [9.0, 8.0, 10.0]}


def _write_files(stem) -> None:
    cells, evaluations = [], []
    for k, scores in SCORES.items():
        for seed, score in enumerate(scores):
            cell_id = f"hc-k{k}-s{seed}"
            cells.append(
                {
                    "cell_id": cell_id,
                    "task": "halfcheetah-random",
                    "seed": seed,
                    "base": "td3_bc",
                    "method": "cabi",
                    "k": float(k),
                    "eta": 1.0 if k == 0 else 0.7,
                    "horizon": 3,
                    "preset": "paper",
                    "score": score,
                    "last_mean_score": score,
                    "final_episodes": 100,
                    "steps": 40_000,
                    "data_source": "rebuilt",
                    "data_rows": 100_000,
                    "elite_mse_forward": 0.1 + seed,
                    "elite_mse_backward": 0.2 + seed,
                    "git_commit": "abc1234def",
                    "cpu": "AMD EPYC",
                    "torch": "2.13.0",
                    "settings": json.dumps({"task": "halfcheetah-random", "seed": seed}),
                }
            )
            evaluations += [  # the score grows to its final value
                {"cell_id": cell_id, "step": step, "score": score * step / 40_000} for step in range(5000, 40_001, 5000)
            ]
    pd.DataFrame(cells, columns=study_data.CELL_COLUMNS).to_csv(f"{stem}-cells.csv", index=False)
    pd.DataFrame(evaluations).to_csv(f"{stem}-evaluations.csv", index=False)


def test_the_page_is_rebuilt_from_the_files_alone(tmp_path):
    stem = tmp_path / "results" / "toy"
    stem.parent.mkdir()
    _write_files(stem)
    out = tmp_path / "results.md"
    written = study_data.write_page(stem, out, "python -m flows.report --from-files toy --results results.md", "Toy")
    page = out.read_text()
    assert page.startswith("# Toy\n")
    x, cabi, bomi = (np.array(SCORES[k]) for k in (0, 20, 100))
    row = next(line for line in page.splitlines() if line.startswith("| halfcheetah-random | td3_bc"))
    assert beside_paper.mean_std(x) in row and beside_paper.mean_std(cabi) in row and beside_paper.mean_std(bomi) in row
    assert f"{cabi.mean() - x.mean():+.1f}" in row
    assert f"{beside_paper.permutation_p_value(cabi, x):.3f}" in row
    assert "10.2" in row and "15.1" in row  # the paper's TD3_BC -> CABI+TD3_BC on halfcheetah-random
    sweep_head = next(line for line in page.splitlines() if line.startswith("| dataset | k=0"))
    assert sweep_head.startswith("| dataset | k=0 | k=20 | k=100 |") and "paper k=20" in sweep_head
    against = page[page.index("## Each arm against X alone") :].split("\n## ")[0]
    arm_rows = [line for line in against.splitlines() if line.startswith("| halfcheetah-random")]
    assert [row.split(" | ")[2:4] for row in arm_rows] == [["CABI+X", "20"], ["BOMI+X", "100"]]  # by k
    for row, scores, paper_value, paper_diff in (
        (arm_rows[0], cabi, "15.1", "+4.9"),
        (arm_rows[1], bomi, "11.4", "+1.2"),
    ):
        assert f"| {scores.mean() - x.mean():+.1f} | {beside_paper.permutation_p_value(scores, x):.3f} |" in row
        assert row.endswith(f"| {paper_value} | {paper_diff} |") and "| 3 / 3 |" in row
    at_section = page[page.index("## The same runs at 20,000 updates") :].split("\n## ")[0]
    at_mark = next(line for line in at_section.splitlines() if line.startswith("| halfcheetah-random | td3_bc"))
    assert beside_paper.mean_std(cabi / 2) in at_mark  # 20k of 40k updates: half the final score
    assert "abc1234def"[:10] in page and "AMD EPYC" in page and "40,000" in page
    held = page[page.index("## The cells these files hold") :].split("\n## ")[0]
    assert "| halfcheetah-random | td3_bc | cabi | 20 | 0 1 2 | abc1234def | AMD EPYC | — |" in held
    assert len([line for line in held.splitlines() if line.startswith("| halfcheetah-random")]) == len(SCORES)
    assert (tmp_path / "results-curves.png").stat().st_size > 1000 and written["figure"].endswith("-curves.png")


def test_the_model_tables_are_read_back_onto_the_page_beside_the_papers(tmp_path):
    """Tables 8 and 9 travel as two more files (computed from the models at export) and stand on
    the page with the paper's columns beside ours (blank where the paper has no row)."""
    stem = tmp_path / "toy"
    _write_files(stem)
    pd.DataFrame(
        {"task": ["halfcheetah-random"], "fwd_model": [0.4321], "bwd_model": [0.5], "fwd_admitted": [0.1]}
    ).to_csv(f"{stem}-prediction-error.csv", index=False)
    pd.DataFrame({"task": ["halfcheetah-random"] * 2, "method": ["cabi", "bomi"], "f1": [0.0123, 1.5]}).to_csv(
        f"{stem}-disagreement.csv", index=False
    )
    tables = study_data.read_model_tables(stem)
    assert tables["disagreement"].index.names == ["task", "method"]
    assert tables["prediction-error"].loc["halfcheetah-random", "fwd_model"] == pytest.approx(0.4321)
    page = study_data.results_page(stem, tmp_path / "curves.png", "cmd")
    table8 = page[page.index("(Table 8)") :].split("\n## ")[0]
    assert "0.4321" in table8 and "paper fwd_model" in table8 and "rebuilt" in table8
    table9 = page[page.index("(Table 9") :].split("\n## ")[0]
    assert "| halfcheetah-random | cabi |" in table9 and "0.0123" in table9 and "paper f1" in table9
    bare = tmp_path / "bare"  # a study without models: no model sections
    _write_files(bare)
    assert "(Table 8)" not in study_data.results_page(bare, tmp_path / "bare.png", "cmd")


def test_a_missing_file_is_one_error(tmp_path):
    with pytest.raises(FileNotFoundError):
        study_data.read_study(tmp_path / "absent")


@pytest.mark.parametrize("layout", ["empty", "not-a-store"])
def test_a_report_of_a_folder_that_holds_no_store_is_refused_and_writes_nothing(tmp_path, layout, capsys):
    from flows.report import main

    root = tmp_path / "root"
    root.mkdir()
    if layout == "not-a-store":
        (root / "notes.txt").write_text("a folder, but not an artefact root")
        (root / "hopper-medium").mkdir()
    assert main(["--root", str(root)]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"error: {root} holds no cell store") and len(err.strip().splitlines()) == 1
    assert not (root / "report").exists()


def test_an_arm_run_twice_for_a_seed_counts_the_seed_once():
    """BOMI as the method and as CABI at k = 100 for the same seeds: two seeds, not four."""
    base = {"task": "halfcheetah-random", "base": "td3_bc", "eta": 0.7, "data_source": "rebuilt", "data_rows": 10}
    cells = pd.DataFrame(
        [
            {**base, "seed": 0, "method": "bomi", "k": np.nan, "score": 3.0},
            {**base, "seed": 1, "method": "bomi", "k": np.nan, "score": 5.0},
            {**base, "seed": 0, "method": "cabi", "k": 100.0, "score": 3.5},
            {**base, "seed": 1, "method": "cabi", "k": 100.0, "score": 5.5},
            {**base, "seed": 0, "method": "cabi", "k": 0.0, "score": 1.0},
            {**base, "seed": 1, "method": "cabi", "k": 0.0, "score": 2.0},
        ]
    )
    row = study_data.arms_table(cells).loc["halfcheetah-random"]
    assert row["seeds"] == "2 / 0 / 2"
    assert row["BOMI+X"] == beside_paper.mean_std(np.array([3.0, 5.0]))  # the method's own cells
    assert row["X"] == beside_paper.mean_std(np.array([1.0, 2.0]))


def _store_export(k_scores: dict[int, list[float]], data_rows: int = 100_000) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Cells and evaluations as a store of these k values would export them (ids as in the files)."""
    cells = pd.DataFrame(
        [
            {
                "cell_id": f"hc-k{k}-s{seed}",
                "task": "halfcheetah-random",
                "seed": seed,
                "base": "td3_bc",
                "method": "cabi",
                "k": float(k),
                "score": score,
                "steps": 40_000,
                "data_source": "rebuilt",
                "data_rows": str(data_rows),  # tables.data_sources joins a dataset's values as text
                "data_digest": "0123456789012345",  # digits only: a CSV reader would take it for a number
            }
            for k, scores in k_scores.items()
            for seed, score in enumerate(scores)
        ]
    ).reindex(columns=study_data.CELL_COLUMNS)
    evaluations = pd.DataFrame(
        [{"cell_id": c, "step": 40_000, "score": s} for c, s in zip(cells["cell_id"], cells["score"], strict=True)]
    )
    return cells, evaluations


def test_an_export_onto_a_studys_files_keeps_the_cells_its_store_lacks(tmp_path, monkeypatch):
    """A study resumed on a new machine: the cells committed as data from the lost store stay,
    with their evaluations; a cell in both takes the store's rows; the store's new k is added."""
    stem = tmp_path / "study"
    _write_files(stem)  # k = 0, 20, 100 from the first machine (no digest column yet)
    pd.DataFrame({"task": ["halfcheetah-random"], "fwd_model": [0.5]}).to_csv(
        f"{stem}-prediction-error.csv", index=False
    )
    old_evaluations = pd.read_csv(f"{stem}-evaluations.csv")
    cells, evaluations = _store_export({10: [13.0, 13.5, 14.0], 20: [20.0, 21.0, 22.0]})
    monkeypatch.setattr(study_data, "export_study", lambda root: (cells, evaluations))
    models = {"prediction-error": pd.DataFrame({"fwd_model": [0.25]}, index=pd.Index(["hopper-medium"], name="task"))}
    notes: list[str] = []
    study_data.write_study("unused-root", stem, models=models, log=notes.append)
    assert notes == [f"{stem}-cells.csv: 6 cells kept from the file (not in this store), 6 from the store"]
    merged, merged_evaluations = study_data.read_study(stem)
    by_k = merged.groupby("k")["score"].apply(list).to_dict()
    assert by_k == {0.0: SCORES[0], 10.0: [13.0, 13.5, 14.0], 20.0: [20.0, 21.0, 22.0], 100.0: SCORES[100]}
    kept_ids = {f"hc-k{k}-s{s}" for k in (0, 100) for s in range(3)}
    kept_curves = merged_evaluations[merged_evaluations["cell_id"].isin(kept_ids)].reset_index(drop=True)
    old_curves = old_evaluations[old_evaluations["cell_id"].isin(kept_ids)].sort_values(["cell_id", "step"])
    assert kept_curves.equals(old_curves.reset_index(drop=True))  # the kept cells' curves, whole
    assert set(merged_evaluations.loc[merged_evaluations["cell_id"].str.contains("k20"), "score"]) == {20.0, 21.0, 22.0}
    table8 = study_data.read_model_tables(stem)["prediction-error"]["fwd_model"].to_dict()
    assert table8 == {"halfcheetah-random": 0.5, "hopper-medium": 0.25}  # the file's row stays beside the store's

    study_data.write_study("unused-root", stem, models=models, keep=False, log=notes.append)
    assert set(study_data.read_study(stem)[0]["cell_id"]) == set(cells["cell_id"])  # replaced: the store's only


def test_cells_of_other_data_are_not_merged_and_nothing_is_written(tmp_path, monkeypatch):
    stem = tmp_path / "study"
    _write_files(stem)
    before = {p.name: p.read_bytes() for p in tmp_path.iterdir()}
    monkeypatch.setattr(study_data, "export_study", lambda root: _store_export({10: [1.0]}, data_rows=1_000_000))
    computed = []
    monkeypatch.setattr(study_data, "model_tables", lambda root: computed.append(root) or {})
    with pytest.raises(study_data.StudyMergeError, match="halfcheetah-random: the files' cells read data_rows 100000"):
        study_data.write_study("unused-root", stem)
    assert {p.name: p.read_bytes() for p in tmp_path.iterdir()} == before and computed == []


def test_the_files_and_the_store_spell_the_same_data_alike(tmp_path, monkeypatch):
    """A blank row count elsewhere in the file makes the column float (99900.0), and a digest of
    digits reads back as a number unless read as text: neither may refuse the same data."""
    stem = tmp_path / "study"
    cells, evaluations = _store_export({10: [13.0, 13.5]})
    blank = cells.iloc[[0]].assign(cell_id="door", task="door-human", data_rows=None, data_digest=None)
    pd.concat([cells, blank]).to_csv(f"{stem}-cells.csv", index=False)
    evaluations.to_csv(f"{stem}-evaluations.csv", index=False)
    more, more_evaluations = _store_export({20: [20.0, 21.0]})
    monkeypatch.setattr(study_data, "export_study", lambda root: (more, more_evaluations))
    study_data.write_study("unused-root", stem, models={}, log=lambda _: None)
    merged = study_data.read_study(stem)[0]
    assert len(merged) == 5 and set(merged["data_digest"].dropna()) == {"0123456789012345"}
    study_data.write_study("unused-root", stem, models={}, log=lambda _: None)  # and again, from its own output
    assert len(study_data.read_study(stem)[0]) == 5


def test_a_generated_dataset_is_compared_seed_by_seed(tmp_path, monkeypatch):
    """RiskWorld draws its data per seed: other seeds' digests differ and still merge; the same
    seed's must agree."""
    stem = tmp_path / "study"
    cells, evaluations = _store_export({0: [1.0, 2.0]})
    cells = cells.assign(task="riskworld-random", data_source="generated", data_digest=["aa", "bb"])
    cells.to_csv(f"{stem}-cells.csv", index=False)
    evaluations.to_csv(f"{stem}-evaluations.csv", index=False)
    later = cells.assign(cell_id=["c2", "c3"], seed=[2, 3], data_digest=["cc", "dd"])
    monkeypatch.setattr(study_data, "export_study", lambda root: (later, evaluations.iloc[:0]))
    study_data.write_study("unused-root", stem, models={}, log=lambda _: None)
    assert sorted(study_data.read_study(stem)[0]["seed"]) == [0, 1, 2, 3]
    redrawn = cells.assign(cell_id=["c4", "c5"], data_digest=["aa", "zz"])  # seed 1 drew other data
    monkeypatch.setattr(study_data, "export_study", lambda root: (redrawn, evaluations.iloc[:0]))
    with pytest.raises(study_data.StudyMergeError, match="riskworld-random seed 1: the files' cells read data_digest"):
        study_data.write_study("unused-root", stem, models={})


def test_replace_drops_the_replaced_studys_model_tables(tmp_path, monkeypatch):
    stem = tmp_path / "study"
    _write_files(stem)
    pd.DataFrame({"task": ["halfcheetah-random"], "method": ["cabi"], "f1": [9.9]}).to_csv(
        f"{stem}-disagreement.csv", index=False
    )
    monkeypatch.setattr(study_data, "export_study", lambda root: _store_export({10: [1.0]}))
    study_data.write_study("unused-root", stem, models={"disagreement": pd.DataFrame()}, keep=False)
    assert study_data.read_model_tables(stem) == {}
    assert "(Table 9" not in study_data.results_page(stem, tmp_path / "c.png", "cmd")


def test_the_report_flags_that_go_together(tmp_path, capsys):
    from flows.report import main

    for argv, message in (
        (["--root", str(tmp_path), "--replace"], "--replace goes with --export"),
        (["--root", str(tmp_path), "--title", "T"], "--title goes with --from-files"),
    ):
        with pytest.raises(SystemExit) as stop:
            main(argv)
        assert stop.value.code == 2 and message in capsys.readouterr().err
    stem = tmp_path / "toy"
    _write_files(stem)
    assert main(["--from-files", str(stem), "--results", str(tmp_path / "page.md"), "--title", "Toy study"]) == 0
    page = (tmp_path / "page.md").read_text()
    assert page.startswith("# Toy study\n") and "--title 'Toy study'" in page


def test_an_empty_store_exported_onto_the_files_leaves_them_as_they_were(tmp_path, monkeypatch):
    """A new machine's store before its first cell: the export keeps every row, written as before."""
    stem = tmp_path / "study"
    monkeypatch.setattr(study_data, "export_study", lambda root: _store_export({0: [1.25, 2.5]}))
    study_data.write_study("unused-root", stem, models={}, log=lambda _: None)
    before = {p.name: p.read_bytes() for p in tmp_path.iterdir()}
    empty = (pd.DataFrame(columns=study_data.CELL_COLUMNS), pd.DataFrame(columns=study_data.EVALUATION_COLUMNS))
    monkeypatch.setattr(study_data, "export_study", lambda root: empty)
    study_data.write_study("unused-root", stem, models={}, log=lambda _: None)
    assert {p.name: p.read_bytes() for p in tmp_path.iterdir()} == before


def test_the_curves_go_in_ks_order_and_an_arm_keeps_its_colour_on_every_dataset(tmp_path):
    """k = 100 after k = 20 (not after k = 10 as text sorts), BOMI as a method counted at 100, and
    a one-directional rollout, which has no k, last."""
    stem = tmp_path / "toy"
    _write_files(stem)
    cells, evaluations = study_data.read_study(stem)
    hopper = cells[cells["k"].isin([0.0, 100.0])].assign(task="hopper-medium", cell_id=lambda f: "h" + f["cell_id"])
    hopper.loc[hopper["k"] == 100.0, ["method", "k"]] = ["bomi", np.nan]
    forward = hopper[hopper["method"] == "bomi"].assign(method="forward", cell_id=lambda f: "f" + f["cell_id"])
    cells = pd.concat([cells, hopper, forward], ignore_index=True)
    hopper_evaluations = evaluations.assign(cell_id="h" + evaluations["cell_id"])
    forward_evaluations = hopper_evaluations.assign(cell_id="f" + hopper_evaluations["cell_id"])
    lines = study_data.curve_lines(cells, pd.concat([evaluations, hopper_evaluations, forward_evaluations]))
    labels = {task: [(label, colour) for label, colour, _ in curves] for task, curves in lines.items()}
    assert labels["halfcheetah-random"] == [("X alone", 0), ("k = 20", 1), ("k = 100", 2)]
    assert labels["hopper-medium"] == [("X alone", 0), ("k = 100", 2), ("forward", 3)]
    _, _, bomi = lines["hopper-medium"][1]
    final = cells[(cells["task"] == "hopper-medium") & (cells["method"] == "bomi")]["score"].mean()
    assert bomi.loc[40_000] == pytest.approx(final)  # the mean over seeds at the last evaluation


def test_each_seeds_models_stand_beside_that_seeds_scores(tmp_path):
    """The seed's hold-out MSE, then its final score in every arm, X's included, in k's order."""
    stem = tmp_path / "toy"
    _write_files(stem)
    cells, _ = study_data.read_study(stem)
    cells.loc[cells["k"] == 0.0, ["elite_mse_forward", "elite_mse_backward"]] = np.nan  # X fits no model
    table = study_data.models_table(cells)
    assert list(table.columns) == ["elite_mse_forward", "elite_mse_backward", "X", "k=20", "k=100"]
    row = table.loc[("halfcheetah-random", "td3_bc", 2)]
    assert row["elite_mse_forward"] == pytest.approx(2.1) and row["elite_mse_backward"] == pytest.approx(2.2)
    assert (row["X"], row["k=20"], row["k=100"]) == ("12.0", "16.5", "10.0")  # SCORES' third seed
    assert study_data.models_table(cells[cells["k"] == 0.0]).empty  # no seed fitted a model


def test_the_committed_study_page_is_what_its_committed_files_give(tmp_path):
    """`docs/results.md` is regenerated from `docs/results/study2-*` by the command its header names.

    A page edited by hand, or files re-exported without regenerating the page, differ here.
    """
    docs = Path(__file__).resolve().parents[1] / "docs"
    committed = (docs / "results.md").read_text()
    command = committed.splitlines()[2].split("by `", 1)[1].split("`;", 1)[0]
    title = committed.splitlines()[0].removeprefix("# ")
    out = tmp_path / "results.md"
    study_data.write_page(docs / "results" / "study2", out, command, title=title)
    assert out.read_text() == committed
    assert (tmp_path / "results-curves.png").stat().st_size > 0
