"""Kill anywhere: a quick cell is SIGKILLed at named moments in every stage (a group just wiped,
mid-array, between checksums and the committing attrs update, while a checkpoint is written,
between learner updates) and rerun each time. Every rerun completes, no committed stage is
recomputed, training resumes from its last checkpoint, and the final artefacts equal those of
an uninterrupted run.

The default run kills at 4 moments; ``-m slow`` runs all 21.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from cabi_core.storage import store
from tests.helpers import QUICK_CELL_ARGS, cli_env, committed_groups, last_json, run_quick_cell

QUICK = ["commit:5", "checkpoint:1", "update:200", "array:40"]
ALL = [
    "begin:1",
    "begin:2",
    "begin:4",
    "begin:8",
    "begin:9",
    "begin:10",
    "array:1",
    "array:12",
    "array:40",
    "array:70",
    "commit:1",
    "commit:3",
    "commit:5",
    "commit:8",
    "commit:9",
    "commit:10",
    "checkpoint:1",
    "checkpoint:2",
    "update:50",
    "update:200",
    "update:299",
]


@pytest.fixture(scope="module")
def api_url(prefect_harness) -> str:
    from prefect.settings import PREFECT_API_URL

    return PREFECT_API_URL.value()


@pytest.fixture(scope="module")
def reference(tmp_path_factory, api_url):
    tmp = tmp_path_factory.mktemp("reference")
    out = run_quick_cell(tmp / "root", cli_env(tmp, api_url))
    assert out.returncode == 0, out.stderr[-3000:]
    return last_json(out.stdout), committed_groups(tmp / "root")


def check_kill_and_rerun(
    point: str, tmp_path: Path, api_url: str, reference, env: dict[str, str] | None = None
) -> dict[str, dict]:
    """Kill a quick cell at ``point``, rerun it (both with ``env`` added) and check it; the
    groups committed before the kill."""
    expected_summary, expected_groups = reference
    root = tmp_path / "root"
    env = {**cli_env(tmp_path, api_url), **(env or {})}
    killed = run_quick_cell(root, {**env, "CABI_FAULT_AT": point})
    assert killed.returncode == -9, f"{point} was never reached (rc {killed.returncode})"
    before = committed_groups(root)
    rerun = run_quick_cell(root, env)
    assert rerun.returncode == 0, f"rerun after {point} failed:\n{rerun.stderr[-3000:]}"
    after = committed_groups(root)
    for group, state in before.items():  # nothing committed before the kill was recomputed
        assert after[group]["token"] == state["token"], (point, group)
    assert set(after) == set(expected_groups)
    for group, state in expected_groups.items():  # the same artefacts as an uninterrupted run
        assert after[group]["checksums"] == state["checksums"], (point, group)
    assert last_json(rerun.stdout)["score"] == expected_summary["score"]
    if point.startswith(("update:200", "checkpoint:2", "update:299")):
        train = store.open_root(root / "riskworld-random" / "seed0.zarr", mode="r")["train"]
        (slot,) = list(train.group_keys())
        assert train[slot].attrs["summary"]["resumed_from"] == 150, point  # from its last checkpoint
    return before


@pytest.mark.parametrize("point", QUICK)
def test_kill_and_rerun(point, tmp_path, api_url, reference):
    check_kill_and_rerun(point, tmp_path, api_url, reference)


@pytest.mark.slow
@pytest.mark.parametrize("point", [p for p in ALL if p not in QUICK])
def test_kill_and_rerun_everywhere(point, tmp_path, api_url, reference):
    check_kill_and_rerun(point, tmp_path, api_url, reference)


def test_a_dynamics_fit_killed_mid_way_continues_from_its_checkpoint(tmp_path, api_url, reference):
    """With a checkpoint after every batch, a kill while the third is written (the first
    ensemble's fit) leaves the second; the rerun continues the fit from it, to the artefacts of
    the uninterrupted run (whose fits, at the default interval, wrote none)."""
    before = check_kill_and_rerun("checkpoint:3", tmp_path, api_url, reference, {"CABI_FIT_CHECKPOINT_SECONDS": "0"})
    assert not any(group.split("/")[1].startswith("dynamics") for group in before)
    root = tmp_path / "root"
    seed = store.open_root(root / "riskworld-random" / "seed0.zarr", mode="r")
    resumed = {
        stage: seed[f"{stage}/{slot}"].attrs["report"]["resumed_from"]
        for stage in ("dynamics-forward", "dynamics-backward")
        for slot in seed[stage].group_keys()
    }
    assert resumed["dynamics-forward"] == [[0, 2]] and resumed["dynamics-backward"] == []
    assert not list((root / "riskworld-random" / "checkpoints").rglob("dynamics-*.pt"))  # dropped once kept


def test_a_plan_counts_what_a_killed_cells_checkpoints_hold(tmp_path, api_url):
    """``--plan`` after a kill prices only what is left: killed between learner updates (its last
    checkpoint at step 150 of 300), the cell's models and buffer are held and half its updates
    done; killed while its first ensemble fits (a checkpoint after every batch), that fit's
    batches so far are done."""
    from flows.grid.committed import held_shares
    from flows.single import MAPPING_FLAGS, CellJob, build_parser, given_fields

    cfg = CellJob(**given_fields(build_parser().parse_args(QUICK_CELL_ARGS), CellJob, MAPPING_FLAGS)).resolve()
    env = cli_env(tmp_path, api_url)
    root = tmp_path / "learner"
    assert run_quick_cell(root, {**env, "CABI_FAULT_AT": "update:200"}).returncode == -9
    progress = held_shares(cfg, str(root))
    assert progress.pop("train-agent") == pytest.approx(150 / 300)
    assert progress == dict.fromkeys(progress, 1.0) and len(progress) == 5  # four fits and the buffer

    root = tmp_path / "fit"
    killed = run_quick_cell(root, {**env, "CABI_FAULT_AT": "checkpoint:3", "CABI_FIT_CHECKPOINT_SECONDS": "0"})
    assert killed.returncode == -9
    progress = held_shares(cfg, str(root))
    rows = store.open_root(root / "riskworld-random" / "data.zarr", mode="r")["dataset"]
    (slot,) = list(rows.group_keys())
    n = rows[slot].attrs["summary"]["transitions"] - 1000  # the hold-out: 1000 rows of 10 000
    batches = -(-n // cfg.dynamics.batch_size)
    # the third checkpoint was killed before its rename: the second, after two batches of epoch 0
    assert progress.pop("fit-dynamics-forward") == pytest.approx(2 / (cfg.dynamics.epochs * batches))
    assert set(progress.values()) <= {1.0}
