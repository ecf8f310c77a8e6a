"""Our tables beside the paper's: the exact permutation test and the comparison table."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from cabi_core.reporting.beside_paper import method_comparison, permutation_p_value, prediction_error_beside_paper


def test_permutation_p_value_is_exact():
    # fully separated groups of 5: only the observed split and its mirror are as extreme
    assert permutation_p_value([10, 11, 12, 13, 14], [0, 1, 2, 3, 4]) == pytest.approx(2 / 252)
    assert permutation_p_value([1, 2, 3], [1, 2, 3]) == 1.0  # equal means: every split is as extreme
    # 2 against 2, pooled (0, 1, 2, 4): the six splits' |mean difference| are 2.5 ({0,1}|{2,4}),
    # 1.5 ({0,2}|{1,4}), 0.5 ({0,4}|{1,2}) and their mirrors; observed {1,4}|{0,2} = 1.5 -> 4/6
    assert permutation_p_value([1, 4], [0, 2]) == pytest.approx(4 / 6)


def results(task: str, base: str, alone: list[float], cabi: list[float]) -> pd.DataFrame:
    rows = [
        {"task": task, "base": base, "method": "none", "k": None, "seed": i, "score": v} for i, v in enumerate(alone)
    ]
    rows += [
        {"task": task, "base": base, "method": "cabi", "k": 20.0, "seed": i, "score": v} for i, v in enumerate(cabi)
    ]
    rows += [{"task": task, "base": base, "method": "bomi", "k": 100.0, "seed": 0, "score": 99.0}]
    return pd.DataFrame(rows)


def test_method_comparison_puts_the_paper_beside_ours():
    frame = pd.concat(
        [
            results("door-human", "iql", [2.0, 3.0, 4.0, 3.0, 3.0], [10.0, 12.0, 11.0, 13.0, 9.0]),
            results("hopper-random", "bcq", [1.0, 2.0], [1.0, 2.0]),
        ]
    )
    sources = pd.DataFrame({"source": ["d4rl-file"], "transitions": [6703]}, index=["door-human"])
    table = method_comparison(frame, sources)
    door = table.loc["door-human"]
    assert (door["ours X"], door["ours CABI+X"], door["ours Δ"]) == ("3.0 ± 0.7", "11.0 ± 1.6", "+8.0")
    assert door["p"] == f"{2 / 252:.3f}"
    assert (door["paper X"], door["paper CABI+X"], door["paper Δ"]) == ("3.3 ± 1.3", "11.5 ± 3.6", "+8.2")
    assert door["data"] == "d4rl-file, 6703 transitions" and door["seeds"] == "5 / 5"
    # BCQ on MuJoCo is not in the paper: ours alone, and the source unknown
    hopper = table.loc["hopper-random"]
    assert hopper["paper X"] == "—" and hopper["data"].startswith("?")
    # k = 0 counts as the learner alone
    k0 = frame.assign(
        method=np.where(frame["method"] == "none", "cabi", frame["method"]),
        k=np.where(frame["method"] == "none", 0.0, frame["k"]),
    )
    assert method_comparison(k0, sources).loc["door-human", "ours X"] == "3.0 ± 0.7"


def test_prediction_error_beside_paper():
    ours = pd.DataFrame(
        {"fwd_model": [5.0], "bwd_model": [6.0], "fwd_admitted": [1.0], "bwd_admitted": [2.0]}, index=["door-human"]
    )
    table = prediction_error_beside_paper(ours)
    assert table.loc["door-human", "paper fwd_model"] == 18.2 and table.loc["door-human", "paper bwd_admitted"] == 6.0
