"""The chaos soak, short (``-m slow``, several minutes): 4 quick cells on the PostgreSQL stack
with 2 workers, two worker kills, a server restart and a database crash, against the same grid
undisturbed (``python -m deployments.chaos`` runs the long one)."""

from __future__ import annotations

import pytest

from deployments import chaos, postgres


@pytest.mark.slow
def test_a_disturbed_grid_ends_identical_to_an_undisturbed_one(tmp_path):
    try:
        postgres.binaries()
    except postgres.DatabaseError as err:
        pytest.skip(str(err))
    short = ["--seeds", "2", "--kills", "2", "--server-restarts", "1", "--database-crashes", "1", "--gap", "10", "25"]
    args = chaos.build_parser().parse_args([*short, "--workdir", str(tmp_path)])
    report = chaos.chaos(args)
    assert report["disturbed"]["disturbances"] == {"worker": 2, "server": 1, "database": 1}
    assert report["groups_identical"] == report["groups_in_reference"] > 0, report
    assert not report["stages_recomputed_after_commit"] and not report["left_unfinished"], report
    assert report["passed"], report
