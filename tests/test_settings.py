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
