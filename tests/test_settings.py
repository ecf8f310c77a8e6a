"""Every setting beside the paper's: --show-settings, and the generated docs/settings.md."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from cabi_core.datasets.registry import TABLE7
from cabi_core.reporting import settings_page

DOCS = Path(__file__).resolve().parents[1] / "docs" / "settings.md"


def test_docs_settings_table_is_not_stale():
    assert DOCS.read_text() == settings_page.settings_markdown(), (
        "docs/settings.md is stale: run python -m cabi_core.reporting.settings_page --write docs/settings.md"
    )


def show(capsys, *argv: str) -> dict:
    from flows import single

    assert single.main(["--show-settings", *argv]) == 0
    return json.loads(capsys.readouterr().out)


def test_show_settings_agrees_with_table7_for_every_listed_pair(capsys):
    pairs = 0
    for task, (horizon, etas) in TABLE7.items():
        for base, eta in etas.items():
            shown = show(capsys, "--task", task, "--base", base)
            assert (shown["forward_horizon"], shown["backward_horizon"], shown["real_ratio"]) == (horizon, horizon, eta)
            assert shown["real_ratio_source"] == shown["horizon_source"] == "paper: appendix Table 7"
            assert shown["k"] == 20.0 and shown["base"] == base
            pairs += 1
    assert pairs == 54


def test_show_settings_resolves_everything_and_runs_nothing(capsys, monkeypatch, tmp_path):
    from flows import single

    def refuse(*_a, **_k):
        raise AssertionError("--show-settings must not run a stage or read a dataset")

    monkeypatch.setattr(single, "cell_flow", refuse)
    monkeypatch.setattr(single, "dataset_fingerprint", refuse)
    monkeypatch.setattr(single, "check_root", refuse)
    root = tmp_path / "never"
    shown = show(capsys, "--task", "pen-human", "--root", str(root), "--eta", "0.3", "--horizon", "2")
    assert not root.exists()
    assert (shown["real_ratio"], shown["real_ratio_source"]) == (0.3, "set by the user")
    assert (shown["forward_horizon"], shown["horizon_source"]) == (2, "set by the user")
    learner = shown["learner"]
    assert (shown["base"], learner["preset"], learner["phi"], learner["kl_weight"]) == ("bcq", "cabi_code", 0.001, 0.5)
    assert shown["dynamics"]["loss_form"] == "authors" and shown["dynamics"]["epochs"] == 80
    assert shown["dynamics"]["precision_here"] in ("fp32", "bf16")
    plain = show(capsys, "--task", "hopper-medium", "--method", "none")
    assert (plain["k"], plain["real_ratio"], plain["imagination"]) == (None, 1.0, None)
    outside = show(capsys, "--task", "hopper-medium", "--base", "bcq")
    assert outside["real_ratio_source"].startswith("not in the paper")


def test_a_difference_without_a_reason_is_refused(monkeypatch):
    bad = settings_page.PaperSetting("dynamics.hidden_units", 200, "made up for the test")
    monkeypatch.setattr(settings_page, "PAPER_SETTINGS", (bad,))
    with pytest.raises(ValueError, match="no reason"):
        settings_page.settings_rows()


def test_a_cells_settings_page_marks_what_the_cell_changes_and_keeps_to_its_learner_and_domain():
    from cabi_core.pipeline.config import CellRequest

    cfg = CellRequest(task="halfcheetah-random", overrides={"dynamics": {"epochs": 30}}).resolve()
    rows = {(r["stage"], r["setting"]): r for r in settings_page.cell_setting_rows(cfg)}
    assert rows[("dynamics", "epochs")]["ours vs paper"] == "differs — set for this cell"
    assert rows[("dynamics", "fused_adam")]["ours vs paper"].startswith("differs — speed")  # the default's reason
    assert rows[("imagination", "reward_penalty")]["ours vs paper"] == "same"
    assert rows[("train", "real_ratio")]["paper"] == "0.7"  # halfcheetah-random's Table 7 value
    assert rows[("learner", "n_hidden")]["ours"] == "3" and not any(s == "phi" for _, s in rows)
    door = CellRequest(task="door-human", base="iql").resolve()
    door_rows = {(r["stage"], r["setting"]): r for r in settings_page.cell_setting_rows(door)}
    assert door_rows[("learner", "beta")]["paper"] == "0.5" and ("learner", "reward_scaling") not in door_rows
    assert door_rows[("train", "real_ratio")]["paper"] == "0.5"
    plain = CellRequest(task="hopper-medium", method="none").resolve()
    assert not any(r["stage"] == "imagination" for r in settings_page.cell_setting_rows(plain))


def test_a_finished_command_says_the_score_beside_the_papers():
    from cabi_core.pipeline.config import CellRequest
    from cabi_core.reporting.cell_page import paper_score, terminal_summary

    cabi = CellRequest(task="halfcheetah-random").resolve()
    alone = CellRequest(task="halfcheetah-random", k=0).resolve()
    assert (paper_score(cabi), paper_score(alone)) == (15.1, 10.2)
    text = terminal_summary(cabi, {"score": 12.34, "store": "/x/seed0.zarr"}, "http://127.0.0.1:4200/runs/flow-run/1")
    assert text.splitlines() == [
        "halfcheetah-random/td3_bc/cabi/seed0: score 12.3 (the paper's 15.1)",
        "artefacts: /x/seed0.zarr",
        "run: http://127.0.0.1:4200/runs/flow-run/1",
    ]
    riskworld = CellRequest(task="riskworld-random").resolve()
    assert "no paper score" in terminal_summary(riskworld, {"score": 1.0, "store": "s"}, None)


def test_a_finished_learner_run_says_each_seeds_score_beside_the_papers_learner_alone():
    from cabi_core.reporting.cell_page import train_summary

    seed = {"dataset": "door-human", "base": "iql", "seed": 2, "imagined": None, "out": "/o/seed2"}
    text = train_summary([{**seed, "final_score": 4.04, "last_mean_score": 3.96}], "http://h/runs/flow-run/9")
    assert text.splitlines() == [
        "iql on door-human seed 2: final score 4.0, mean of the last evaluations 4.0 (the paper's 3.3)",
        "  results: /o/seed2",
        "run: http://h/runs/flow-run/9",
    ]
    with_buffer = {**seed, "imagined": "/b/imagine", "final_score": 9.0, "last_mean_score": 8.0}
    assert "paper" not in train_summary([with_buffer], None)  # a buffer of ours: not the paper's arm
