"""Rebuild recipes on tiny budgets, their D4RL layout and metadata, and the cached stages/flow."""

import json

import numpy as np
import pytest

from cabi_core.datasets import load_dataset
from cabi_core.datasets.d4rl import read_d4rl_file
from cabi_core.datasets.rebuilding.recipes import (
    RebuildError,
    concat_rows,
    cut_at_last_episode_end,
    episode_returns,
    rebuild,
    rebuild_medium_expert,
    recipe_for,
    tile_rows,
)
from cabi_core.datasets.registry import normalized_score


def _policy(shared_dir, name):
    p = shared_dir / "policies" / name
    if not p.is_file():
        pytest.skip(f"{name} missing")
    return p


def test_recipes():
    assert recipe_for("hopper-random") == "random"
    assert recipe_for("hopper-expert-v0") == "policy"
    assert recipe_for("walker2d-medium-expert") == "medium-expert"
    assert recipe_for("door-expert") == "adroit-expert"
    assert recipe_for("pen-cloned") == "cloned"
    assert recipe_for("halfcheetah-medium-replay") == "medium-replay"
    with pytest.raises(RebuildError, match=r"cannot be rebuilt.*human demos"):
        recipe_for("door-human")


def test_random_hopper(tmp_path):
    res = rebuild("hopper-random", steps=600, out=tmp_path, seed=3)
    assert res.path == tmp_path / "hopper-random.hdf5" and res.rows == 600
    raw = read_d4rl_file(res.path, obs_dim=11, act_dim=3)
    assert raw.has_timeouts and raw.terminals.sum() > 5  # random hopper falls quickly
    assert set(raw.infos) == {"qpos", "qvel"} and raw.infos["qpos"].shape == (600, 6)
    md = raw.metadata
    assert md["cabi_recipe"] == "random" and md["env_id"] == "Hopper-v4" and md["seed"] == 3
    assert md["stands_for"] == "hopper-random-v0" and md["rows"] == 600
    ds = load_dataset("hopper-random", dataset_dir=tmp_path, download=False)
    assert ds.source == "rebuilt" and len(ds.transitions) == 599 - raw.timeouts[:-1].sum()
    again = read_d4rl_file(rebuild("hopper-random", steps=600, out=tmp_path / "b", seed=3).path)
    for name in ("observations", "actions", "rewards", "terminals", "timeouts"):  # seeded: the same bytes
        np.testing.assert_array_equal(getattr(again, name), getattr(raw, name))


def test_expert_hopper_from_policy(tmp_path, shared_dir):
    res = rebuild("hopper-expert", policy=_policy(shared_dir, "hopper-tqc.npz"), steps=1100, out=tmp_path)
    md = read_d4rl_file(res.path).metadata
    assert md["cabi_recipe"] == "policy" and md["stochastic"] in (True, 1)
    assert "rl-trained-agents" in md["policy_source"] and len(md["policy_sha256"]) == 64
    assert res.episodes >= 1 and res.normalized_mean_return > 60


def test_door_expert_fixed_length_episodes(tmp_path, shared_dir):
    res = rebuild("door-expert", policy=_policy(shared_dir, "door-dapg.npz"), steps=400, out=tmp_path)
    raw = read_d4rl_file(res.path, obs_dim=39, act_dim=28)
    np.testing.assert_array_equal(np.nonzero(raw.terminals)[0], [199, 399])  # v0: terminal at horizon
    assert raw.timeouts.sum() == 0
    assert {"qpos", "qvel", "door_body_pos"} <= set(raw.infos)
    assert raw.metadata["cabi_recipe"] == "adroit-expert"
    assert res.episodes == 2 and res.normalized_mean_return > 80


def test_policy_errors(tmp_path, shared_dir):
    with pytest.raises(RebuildError, match="needs --policy"):
        rebuild("hopper-expert", steps=10, out=tmp_path)
    with pytest.raises(RebuildError, match="dims"):
        rebuild("hopper-expert", policy=_policy(shared_dir, "door-dapg.npz"), steps=10, out=tmp_path)
    with pytest.raises(RebuildError, match="--expert-policy"):
        rebuild("hopper-medium-expert", policy=_policy(shared_dir, "hopper-sac.npz"), steps=10, out=tmp_path)


def _rows(n, ends, timeouts=()):
    r = {
        "observations": np.arange(n, dtype=np.float32)[:, None],
        "actions": np.zeros((n, 1), np.float32),
        "rewards": np.ones(n, np.float32),
        "terminals": np.zeros(n, bool),
        "timeouts": np.zeros(n, bool),
    }
    r["terminals"][list(ends)] = True
    r["timeouts"][list(timeouts)] = True
    return r


def test_medium_expert_concat_cuts_medium_at_episode_end():
    med = _rows(10, ends=[3], timeouts=[6])  # rows 7..9 are an unfinished episode
    exp = _rows(5, ends=[4])
    me = rebuild_medium_expert(med, exp)
    assert len(me["observations"]) == 7 + 5
    np.testing.assert_array_equal(me["observations"][:7, 0], np.arange(7))
    assert me["timeouts"][6] and me["terminals"][11]
    assert len(cut_at_last_episode_end(_rows(4, ends=[]))["observations"]) == 4
    np.testing.assert_allclose(episode_returns(med), [4, 3])  # the unfinished episode is left out
    assert len(concat_rows([med, exp])["rewards"]) == 15


def test_tile_rows():
    t = tile_rows(_rows(3, ends=[2]), 7)
    np.testing.assert_array_equal(t["observations"][:, 0], [0, 1, 2, 0, 1, 2, 0])
    assert t["timeouts"][-1]


def test_cloned_from_human_file(tmp_path, shared_dir):
    human = shared_dir / "data" / "d4rl" / "door-v0_demos_clipped.hdf5"
    if not human.is_file():
        pytest.skip("door-human missing")
    from cabi_core.datasets.rebuilding.recipes import rebuild_cloned, write_rebuilt
    from cabi_core.datasets.registry import get_spec

    spec = get_spec("door-cloned")
    rows, meta = rebuild_cloned(spec, human, 800, bc_steps=30, policy_out=tmp_path / "bc.npz")
    assert len(rows["observations"]) == 800
    assert rows["terminals"][:400].sum() == 2  # two fixed-length BC episodes of 200
    h = read_d4rl_file(human)
    np.testing.assert_array_equal(rows["observations"][400:], h.observations[:400])
    assert meta["cabi_recipe"] == "cloned" and meta["human_sha256"].startswith("9df6345e")
    res = write_rebuilt(tmp_path / "door-cloned.hdf5", spec, rows, meta, seed=0)
    ds = load_dataset("door-cloned", dataset_dir=tmp_path, download=False)
    assert ds.source == "rebuilt" and res.rows == 800
    from cabi_core.datasets.rebuilding.behaviour_policies import load_policy

    assert load_policy(tmp_path / "bc.npz").act_dim == 28


def test_collect_stage_is_cached(tmp_path):
    pytest.importorskip("prefect")
    from tasks.rebuild import collect_stage, committed_key

    out = tmp_path / "hopper-random.hdf5"
    a = collect_stage.fn("hopper-random", str(out), steps=200, seed=0)
    assert not a["cached"] and committed_key(out) == a["key"]
    b = collect_stage.fn("hopper-random", str(out), steps=200, seed=0)
    assert b["cached"] and b["key"] == a["key"] and b["rows"] == 200
    assert b["mean_return"] == pytest.approx(a["mean_return"])
    c = collect_stage.fn("hopper-random", str(out), steps=200, seed=1)
    assert not c["cached"] and c["key"] != a["key"]


def test_flow_medium_expert_end_to_end(tmp_path, shared_dir):
    pytest.importorskip("prefect")
    from prefect.testing.utilities import prefect_test_harness

    from flows.rebuild import rebuild_flow

    med, exp = _policy(shared_dir, "hopper-a2c.npz"), _policy(shared_dir, "hopper-tqc.npz")
    with prefect_test_harness(server_startup_timeout=120):  # a loaded machine starts it slowly
        ref = rebuild_flow(
            task="hopper-medium-expert", policy=str(med), expert_policy=str(exp), steps=300, out=str(tmp_path)
        )
        again = rebuild_flow(
            task="hopper-medium-expert", policy=str(med), expert_policy=str(exp), steps=300, out=str(tmp_path)
        )
    assert not ref["cached"] and again["cached"]
    assert (tmp_path / ".stages" / "hopper-medium.hdf5").is_file()
    ds = load_dataset("hopper-medium-expert", dataset_dir=tmp_path, download=False)
    assert ds.source == "rebuilt" and ds.metadata["cabi_recipe"] == "medium-expert"


def test_medium_replay_sac_tiny_budget(tmp_path):
    res = rebuild(
        "hopper-medium-replay",
        out=tmp_path,
        seed=0,
        sac_kwargs={
            "total_steps": 300,
            "start_steps": 100,
            "batch_size": 32,
            "hidden": 32,
            "eval_every": 300,
            "eval_episodes": 1,
            "policy_out": str(tmp_path / "sac.npz"),
        },
    )
    raw = read_d4rl_file(res.path, obs_dim=11, act_dim=3)
    assert len(raw) == 300 and raw.metadata["cabi_recipe"] == "medium-replay"
    assert raw.metadata["sac_env_steps"] == 300
    assert raw.terminals.sum() >= 1  # early SAC hopper falls
    assert "qpos" in raw.infos
    from cabi_core.datasets.rebuilding.behaviour_policies import load_policy

    pol = load_policy(tmp_path / "sac.npz")
    assert pol.act_dim == 3 and pol.squash == "tanh"
    assert np.all(np.abs(pol.mean_action(raw.observations[:5])) <= 1)


def test_medium_replay_stops_at_target_score(tmp_path):
    # any score reaches -1e9: the run must stop at the first evaluation and keep only those rows
    res = rebuild(
        "hopper-medium-replay",
        out=tmp_path,
        seed=0,
        sac_kwargs={
            "total_steps": 600,
            "target_score": -1e9,
            "start_steps": 100,
            "batch_size": 32,
            "hidden": 32,
            "eval_every": 200,
            "eval_episodes": 1,
        },
    )
    raw = read_d4rl_file(res.path, obs_dim=11, act_dim=3)
    assert res.rows == 200 and raw.metadata["sac_env_steps"] == 200
    assert raw.metadata["sac_target_score"] == -1e9
    ((step, score),) = json.loads(raw.metadata["sac_evaluations"])  # lists are stored as JSON
    ((step_r, ret),) = json.loads(raw.metadata["sac_evaluation_returns"])
    assert step == step_r == 200
    assert score == pytest.approx(normalized_score("hopper", ret), abs=0.1)


def test_medium_replay_stage_writes_policy_and_caches(tmp_path):
    from cabi_core.datasets.rebuilding.behaviour_policies import load_policy
    from tasks.rebuild import medium_replay_stage

    sac = {
        "total_steps": 200,
        "start_steps": 100,
        "batch_size": 32,
        "hidden": 16,
        "eval_every": 200,
        "eval_episodes": 1,
    }
    out = tmp_path / "hopper-medium-replay.hdf5"
    ref = medium_replay_stage.fn("hopper-medium-replay", str(out), sac_kwargs=sac)
    assert not ref["cached"] and ref["rows"] == 200
    assert load_policy(tmp_path / "hopper-medium-replay.sac-policy.npz").act_dim == 3
    # where the policy goes is not part of the stage key
    again = medium_replay_stage.fn(
        "hopper-medium-replay", str(out), sac_kwargs={**sac, "policy_out": str(tmp_path / "elsewhere.npz")}
    )
    assert again["cached"] and again["key"] == ref["key"]


def test_sac_update_keeps_critics_trainable():
    import torch

    from cabi_core.datasets.rebuilding.sac import SAC

    torch.set_num_threads(1)
    agent = SAC(11, 3, hidden=16, seed=0)
    rng = np.random.default_rng(0)
    batch = {
        "obs": rng.normal(size=(8, 11)).astype(np.float32),
        "act": rng.uniform(-1, 1, (8, 3)).astype(np.float32),
        "rew": rng.normal(size=8).astype(np.float32),
        "obs2": rng.normal(size=(8, 11)).astype(np.float32),
        "done": np.zeros(8, np.float32),
    }
    before = [p.detach().clone() for p in agent.q1.parameters()]
    for _ in range(2):
        agent.update(batch)
    assert all(p.requires_grad for p in [*agent.q1.parameters(), *agent.q2.parameters()])
    assert any(not torch.equal(b, p) for b, p in zip(before, agent.q1.parameters(), strict=False))


def test_random_for_adroit_tasks(tmp_path):
    from cabi_core.datasets.registry import PAPER_DATASETS, get_spec

    assert "pen-random" not in PAPER_DATASETS and get_spec("pen-random").url is None
    res = rebuild("pen-random", steps=250, out=tmp_path)
    raw = read_d4rl_file(res.path, obs_dim=45, act_dim=24)
    assert raw.terminals.sum() >= 1  # a random hand drops the pen: D4RL's pen ends there
    ends = np.nonzero(raw.terminals | raw.timeouts)[0]
    assert np.all(np.diff(np.concatenate([[-1], ends])) <= 100)  # never longer than pen's horizon
    assert load_dataset("pen-random", dataset_dir=tmp_path, download=False).source == "rebuilt"
