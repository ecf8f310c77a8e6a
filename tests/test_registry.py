import dataclasses
import math

import numpy as np
import pytest

from cabi_core.datasets.registry import (
    PAPER_DATASETS,
    all_specs,
    get_spec,
    normalized_score,
    ref_scores,
)

EXPECTED = {
    f"{t}-{k}"
    for t in ("halfcheetah", "hopper", "walker2d")
    for k in ("random", "medium", "medium-replay", "medium-expert", "expert")
} | {f"{t}-{k}" for t in ("pen", "door", "relocate", "hammer") for k in ("human", "cloned", "expert")}


def test_the_27_paper_datasets():
    assert len(PAPER_DATASETS) == 27
    assert set(PAPER_DATASETS) == EXPECTED
    assert [s.name for s in all_specs()] == list(PAPER_DATASETS)


def test_get_spec_accepts_d4rl_ids_and_paper_names():
    a = get_spec("hopper-medium")
    assert get_spec("hopper-medium-v0") is a
    assert get_spec("Hopper-Medium-V0") is a
    assert (a.task, a.kind, a.domain, a.d4rl_id) == ("hopper", "medium", "mujoco", "hopper-medium-v0")


def test_unknown_name_lists_valid_names():
    with pytest.raises(ValueError) as exc:
        get_spec("hopper-mediocre")
    msg = str(exc.value)
    assert "hopper-mediocre" in msg and "hopper-medium" in msg and "pen-human" in msg


@pytest.mark.parametrize(
    "name,file_name",
    [
        ("hopper-medium", "hopper_medium.hdf5"),
        ("halfcheetah-medium-replay", "halfcheetah_mixed.hdf5"),
        ("walker2d-medium-replay", "walker_mixed.hdf5"),
        ("hopper-medium-expert", "hopper_medium_expert.hdf5"),
        ("door-human", "door-v0_demos_clipped.hdf5"),
        ("door-expert", "door-v0_expert_clipped.hdf5"),
        ("pen-cloned", "pen-demos-v0-bc-combined.hdf5"),
    ],
)
def test_d4rl_file_names_and_urls(name, file_name):
    s = get_spec(name)
    assert s.file_name == file_name
    assert s.url.startswith("http://rail.eecs.berkeley.edu/datasets/offline_rl/")
    assert s.url.endswith("/" + file_name)


@pytest.mark.parametrize(
    "task,obs,act,horizon,env_id",
    [
        ("hopper", 11, 3, 1000, "Hopper-v4"),
        ("halfcheetah", 17, 6, 1000, "HalfCheetah-v4"),
        ("walker2d", 17, 6, 1000, "Walker2d-v4"),
        ("pen", 45, 24, 100, "AdroitHandPen-v1"),
        ("door", 39, 28, 200, "AdroitHandDoor-v1"),
        ("hammer", 46, 26, 200, "AdroitHandHammer-v1"),
        ("relocate", 39, 30, 200, "AdroitHandRelocate-v1"),
    ],
)
def test_dims_horizons_env_ids(task, obs, act, horizon, env_id):
    for s in all_specs():
        if s.task == task:
            assert (s.obs_dim, s.act_dim, s.horizon, s.env_id) == (obs, act, horizon, env_id)


def test_table7_horizons_and_ratios():
    for s in all_specs():
        for learner in ("td3_bc", "bcq", "iql"):
            ls = s.settings(learner)
            assert ls.forward_horizon == ls.backward_horizon
            assert 0 < ls.real_ratio < 1
    assert get_spec("pen-human").forward_horizon("td3_bc") == 1
    assert get_spec("pen-cloned").backward_horizon("iql") == 1
    assert get_spec("hammer-expert").forward_horizon("bcq") == 1
    assert get_spec("hammer-human").forward_horizon("td3_bc") == 5
    assert get_spec("hopper-medium").forward_horizon("TD3_BC") == 3
    assert get_spec("door-cloned").backward_horizon("bcq") == 3
    with pytest.raises(ValueError):
        get_spec("hopper-medium").settings("cql")


# Appendix Table 7, typed here from the paper's layout (dataset, H, eta of the first learner,
# eta of IQL) so that the registry is checked against an independent copy.
TABLE7_ADROIT = """
pen-human 1 0.7 0.5 | door-human 3 0.7 0.5 | relocate-human 3 0.9 0.5 | hammer-human 5 0.5 0.7
pen-cloned 1 0.5 0.5 | door-cloned 3 0.5 0.7 | relocate-cloned 3 0.3 0.5 | hammer-cloned 3 0.5 0.7
pen-expert 1 0.7 0.9 | door-expert 3 0.7 0.9 | relocate-expert 3 0.9 0.7 | hammer-expert 1 0.9 0.5
"""
TABLE7_MUJOCO = """
halfcheetah-random 3 0.7 0.7 | hopper-random 3 0.1 0.7 | walker2d-random 3 0.1 0.7
halfcheetah-medium 3 0.7 0.7 | hopper-medium 3 0.9 0.7 | walker2d-medium 3 0.7 0.9
halfcheetah-medium-replay 3 0.5 0.7 | hopper-medium-replay 3 0.7 0.7 | walker2d-medium-replay 3 0.5 0.9
halfcheetah-medium-expert 3 0.7 0.9 | hopper-medium-expert 3 0.9 0.9 | walker2d-medium-expert 3 0.7 0.9
halfcheetah-expert 3 0.7 0.9 | hopper-expert 3 0.9 0.9 | walker2d-expert 3 0.7 0.9
"""


def _table7_rows(text: str, first: str):
    for cell in text.replace("\n", " | ").split("|"):
        if cell.strip():
            name, h, eta_first, eta_iql = cell.split()
            yield name, int(h), {first: float(eta_first), "iql": float(eta_iql)}


def test_table7_eta_and_horizons_for_all_54_pairs():
    rows = [*_table7_rows(TABLE7_ADROIT, "bcq"), *_table7_rows(TABLE7_MUJOCO, "td3_bc")]
    assert sorted(name for name, _, _ in rows) == sorted(PAPER_DATASETS)
    pairs = 0
    for name, horizon, etas in rows:
        for learner, eta in etas.items():
            ls = get_spec(name).settings(learner)
            assert (ls.forward_horizon, ls.backward_horizon, ls.real_ratio) == (horizon, horizon, eta), (name, learner)
            assert ls.eta_in_paper and "Table 7" in ls.eta_source
            pairs += 1
    assert pairs == 54


def test_pairs_outside_table7_say_so():
    from cabi_core.datasets import registry

    for name in ("hopper-medium", "walker2d-random"):
        ls = get_spec(name).settings("bcq")
        assert ls.real_ratio == 0.9 and not ls.eta_in_paper and ls.eta_source.startswith("not in the paper")
    for name in ("door-human", "pen-expert"):
        ls = get_spec(name).settings("td3_bc")
        assert ls.real_ratio == 0.7 and ls.eta_source.startswith("not in the paper")
    for name in registry.EXTRA_DATASETS:
        assert not any(get_spec(name).settings(b).eta_in_paper for b in ("td3_bc", "bcq", "iql"))


def test_reference_scores():
    assert ref_scores("hopper") == (-20.272305, 3234.3)
    assert ref_scores("hopper-medium-v0") == (-20.272305, 3234.3)
    assert get_spec("pen-expert").ref_max == pytest.approx(3076.8331017826877)
    assert get_spec("walker2d-random").ref_min == pytest.approx(1.629008)


def test_normalized_score():
    lo, hi = ref_scores("door")
    assert normalized_score("door", lo) == pytest.approx(0.0)
    assert normalized_score("door-human", hi) == pytest.approx(100.0)
    assert normalized_score("door-human-v0", (lo + hi) / 2) == pytest.approx(50.0)
    arr = normalized_score("hopper", np.array([-20.272305, 3234.3]))
    np.testing.assert_allclose(arr, [0.0, 100.0])
    assert isinstance(normalized_score("hopper", 1000.0), float)
    assert math.isclose(get_spec("hopper-expert").normalized_score(3234.3), 100.0)


def test_rebuild_hints():
    assert get_spec("door-human").rebuild == ""
    assert "flows.rebuild" in get_spec("hopper-expert").rebuild
    assert "--human-file" in get_spec("door-cloned").rebuild


def test_riskworld_entry():
    pytest.importorskip("cabi_core.envs.riskworld")
    s = get_spec("riskworld-random")
    assert s.domain == "toy" and s.task == "riskworld"
    assert s.ref_max > s.ref_min
    assert normalized_score("riskworld", s.ref_max) == pytest.approx(100.0)
    assert "riskworld-random" not in PAPER_DATASETS


def test_specs_are_hashable_and_frozen():
    s = get_spec("hopper-medium")
    assert {s: 1}[get_spec("hopper-medium-v0")] == 1
    with pytest.raises(dataclasses.FrozenInstanceError):
        s.name = "x"
