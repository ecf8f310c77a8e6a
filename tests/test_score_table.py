"""The score table's Total row: a sum only over the same datasets in every column it totals."""

from __future__ import annotations

import pandas as pd

from cabi_core.reporting import tables


def _results(rows: list[tuple[str, str, float]]) -> pd.DataFrame:
    return pd.DataFrame(
        [{"task": t, "base": "td3_bc", "method": m, "seed": i, "score": s} for i, (t, m, s) in enumerate(rows)]
    )


def test_total_sums_full_columns_only() -> None:
    results = _results(
        [
            ("hopper-medium", "cabi", 50.0),
            ("hopper-medium", "cabi", 60.0),
            ("walker2d-random", "cabi", 4.0),
            ("hopper-medium", "bomi", 10.0),  # bomi ran on hopper-medium only
        ]
    )
    table = tables.score_table(results)
    assert list(table.index) == ["hopper-medium", "walker2d-random", "Total"]
    assert table.loc["Total", "td3_bc/cabi"] == "59.0"  # 55 + 4
    assert table.loc["Total", "td3_bc/bomi"] == ""  # a sum over other datasets is not shown
    assert table.loc["walker2d-random", "td3_bc/bomi"] == ""
    assert table.loc["hopper-medium", "seeds"] == 2


def test_no_total_row_when_no_column_is_full() -> None:
    results = _results([("hopper-medium", "cabi", 50.0), ("walker2d-random", "bomi", 4.0)])
    table = tables.score_table(results)
    assert "Total" not in table.index
    assert list(table["seeds"]) == [1, 1]
