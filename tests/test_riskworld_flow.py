"""The RiskWorld study flow end to end (quick preset) on a throw-away Prefect server."""

import numpy as np
import pandas as pd
import pytest

from cabi_core.methods import method_label
from cabi_core.reporting.riskworld import TABLE_COLUMNS
from cabi_core.storage import store
from flows.riskworld import main, quick_preset, riskworld_flow


@pytest.fixture(scope="module")
def study_out(tmp_path_factory, prefect_harness):
    out = tmp_path_factory.mktemp("riskworld")
    result = riskworld_flow(quick_preset(out=out, seed=3))
    return out, result


def test_writes_table_with_every_method(study_out):
    out, result = study_out
    table = pd.read_csv(out / "riskworld.csv")
    assert list(table.columns) == TABLE_COLUMNS
    assert list(table["method"]) == ["forward", "reverse", "bomi", "cabi", "ev20"]
    assert (table["samples"] == 2000).all() and (table["seed"] == 3).all()
    for col in ["danger_share", "outside_share", "gen_danger_share", "gen_outside_share"]:
        assert table[col].between(0, 1).all()
    assert (table["true_state_error"] > 0).all() and (table["true_reward_error"] >= 0).all()
    assert result["table"][3]["method"] == "cabi"


def test_writes_a_real_png(study_out):
    out, _ = study_out
    png = out / "riskworld.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    import matplotlib.image

    image = matplotlib.image.imread(png)
    assert image.shape[1] > 4 * image.shape[0]  # five panels side by side
    assert image[..., :3].std() > 0.05  # not blank


def only_group(root, stage):
    (slot,) = list(root[stage].group_keys())
    return root[f"{stage}/{slot}"]


def test_every_artefact_committed_with_provenance(study_out):
    out, _ = study_out
    root = store.open_root(out / "artefacts.zarr", mode="r")
    stages = [
        "dataset",
        "dynamics-forward",
        "dynamics-backward",
        "elites-forward",
        "elites-backward",
        "cvae-forward",
        "cvae-backward",
    ]
    for stage in stages:
        group = only_group(root, stage)
        assert group.attrs["complete"] is True, stage
        prov = group.attrs.get("provenance")
        assert prov and prov["torch"] and prov["cabi_version"]
    buffers = {}
    for slot in root["imagine"].group_keys():
        group = root[f"imagine/{slot}"]
        assert group.attrs["complete"] is True
        config = group.attrs["config"]
        label = method_label(config["method"], config.get("keep_percent"))
        buffers[label] = group
    assert sorted(buffers) == ["bomi", "cabi", "ev20", "forward", "reverse"]
    cabi = store.read_transitions(buffers["cabi"])
    assert len(cabi) == 2000 and (cabi.terminals == 0).all()
    assert set(np.unique(cabi.extras["direction"])) == {0, 1}
    assert buffers["cabi"].attrs["config"]["keep_percent"] == 20.0
    assert len(only_group(root, "elites-forward").attrs["elites"]) == 3


def test_a_rerun_reuses_every_stage(study_out):
    out, result = study_out
    root = store.open_root(out / "artefacts.zarr", mode="r")

    def tokens():
        return {
            f"{stage}/{slot}": root[f"{stage}/{slot}"].attrs["token"]
            for stage in ("dataset", "dynamics-forward", "cvae-backward", "imagine")
            for slot in root[stage].group_keys()
        }

    before = tokens()
    again = riskworld_flow(quick_preset(out=out, seed=3))
    assert again["table"] == result["table"]
    assert tokens() == before  # no group was recomputed


def test_cli_rejects_bad_settings(tmp_path, capsys):
    with pytest.raises(SystemExit) as stop:
        main(["--out", str(tmp_path / "x"), "--epochs", "0"])
    assert stop.value.code == 2
    assert "--epochs: must be a positive integer" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()
    assert main(["--out", "/proc/no-such"]) == 2
    assert "--out /proc/no-such is not a writable folder" in capsys.readouterr().err
