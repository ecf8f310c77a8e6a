"""The D4RL HDF5 reader: qlearning_dataset semantics on hand-made files, clear errors, the CLI."""

import json
import subprocess
import sys

import numpy as np
import pytest

from cabi_core.datasets import DatasetFormatError, describe, load_dataset
from cabi_core.datasets.d4rl import qlearning_transitions, read_d4rl_file
from tests.data_helpers import adroit_human_arrays, mujoco_v0_arrays, write_h5


def test_mujoco_v0_layout_counts(tmp_path):
    arrays = mujoco_v0_arrays()
    path = write_h5(tmp_path / "hopper_medium.hdf5", arrays)
    ds = load_dataset("hopper-medium", file=path, download=False)
    tr = ds.transitions
    assert len(tr) == 10  # rows 0..10, minus the timeout row 8
    assert tr.terminals.sum() == 1
    rows = tr.extras["row"]
    np.testing.assert_array_equal(rows, [0, 1, 2, 3, 4, 5, 6, 7, 9, 10])
    obs = arrays["observations"]
    np.testing.assert_array_equal(tr.observations, obs[rows])
    np.testing.assert_array_equal(tr.next_observations, obs[rows + 1])  # stored next_obs ignored
    np.testing.assert_array_equal(tr.terminals, (rows == 3).astype(np.float32))
    np.testing.assert_array_equal(tr.rewards, rows.astype(np.float32))
    # episodes split at terminals or timeouts: [0..3], [4..8], [9..11]
    np.testing.assert_array_equal(tr.extras["episode"], [0, 0, 0, 0, 1, 1, 1, 1, 2, 2])
    np.testing.assert_array_equal(np.nonzero(tr.extras["timeouts"])[0], [7])  # row 7 precedes timeout row 8
    np.testing.assert_allclose(ds.episode_returns, [0 + 1 + 2 + 3, 4 + 5 + 6 + 7 + 8, 9 + 10 + 11])
    assert ds.source == "d4rl-file" and ds.rows == 12 and ds.raw_timeouts == 1


@pytest.mark.parametrize("column_flags,float_flags", [(True, False), (False, True), (True, True)])
def test_column_and_float_flags(tmp_path, column_flags, float_flags):
    path = write_h5(tmp_path / "f.hdf5", mujoco_v0_arrays(column_flags=column_flags, float_flags=float_flags))
    tr = load_dataset("hopper-medium", file=path).transitions
    assert len(tr) == 10 and tr.terminals.sum() == 1
    assert tr.rewards.shape == (10,)


def test_no_timeouts_key_uses_d4rl_step_counter(tmp_path):
    """Without 'timeouts' D4RL counts steps against the env limit (1000 for hopper)."""
    arrays = mujoco_v0_arrays()
    del arrays["timeouts"]
    path = write_h5(tmp_path / "f.hdf5", arrays)
    ds = load_dataset("hopper-random", file=path)
    assert len(ds.transitions) == 11  # episodes far shorter than 1000: only the last row drops


def _d4rl_loop_counter(terminals, max_steps):
    """Literal transcription of qlearning_dataset's loop without timeouts: kept row indices."""
    kept, episode_step = [], 0
    for i in range(len(terminals) - 1):
        final_timestep = episode_step == max_steps - 1
        if final_timestep:
            episode_step = 0
            continue
        if bool(terminals[i]) or final_timestep:
            episode_step = 0
        kept.append(i)
        episode_step += 1
    return kept


def test_step_counter_fallback_matches_d4rl_loop(tmp_path):
    from cabi_core.datasets.d4rl import implied_timeouts

    rng = np.random.default_rng(1)
    n = 60
    arrays = {
        "observations": rng.standard_normal((n, 11)).astype(np.float32),
        "actions": rng.uniform(-1, 1, (n, 3)).astype(np.float32),
        "rewards": rng.standard_normal(n).astype(np.float32),
        "terminals": rng.random(n) < 0.08,
    }
    path = write_h5(tmp_path / "f.hdf5", arrays)
    raw = read_d4rl_file(path)
    assert not raw.has_timeouts
    tr = qlearning_transitions(raw, max_episode_steps=7)
    np.testing.assert_array_equal(tr.extras["row"], _d4rl_loop_counter(arrays["terminals"], 7))
    assert implied_timeouts(np.zeros(20, bool), 5).nonzero()[0].tolist() == [4, 9, 14]


def test_adroit_human_layout_mid_demo_timeouts(tmp_path):
    arrays = adroit_human_arrays()
    path = write_h5(tmp_path / "door-v0_demos_clipped.hdf5", arrays)
    ds = load_dataset("door-human", file=path)
    tr = ds.transitions
    assert ds.rows == 13
    assert len(tr) == 10  # 12 candidates minus timeout rows 4 and 11
    assert tr.terminals.sum() == 1  # row 6; row 12's terminal is the dropped last row
    assert 4 not in tr.extras["row"] and 11 not in tr.extras["row"] and 12 not in tr.extras["row"]
    # whole-demo returns (split at terminals only) vs D4RL episodes (also split at timeouts)
    r = arrays["rewards"].astype(np.float64)
    np.testing.assert_allclose(ds.terminal_split_returns, [r[:7].sum(), r[7:].sum()], rtol=1e-6)
    assert len(ds.episode_returns) == 4
    raw = read_d4rl_file(path)
    assert set(raw.infos) == {"qpos", "qvel"} and raw.infos["qpos"].shape == (13, 30)


def test_qlearning_matches_reference_loop(tmp_path):
    """Cross-check against a literal transcription of d4rl.qlearning_dataset's loop."""
    rng = np.random.default_rng(3)
    n = 200
    arrays = mujoco_v0_arrays()
    arrays = {
        "observations": rng.standard_normal((n, 11)).astype(np.float32),
        "actions": rng.uniform(-1, 1, (n, 3)).astype(np.float32),
        "rewards": rng.standard_normal(n).astype(np.float32),
        "terminals": rng.random(n) < 0.05,
        "timeouts": rng.random(n) < 0.05,
    }
    path = write_h5(tmp_path / "f.hdf5", arrays)
    tr = qlearning_transitions(read_d4rl_file(path))
    obs_, next_, done_ = [], [], []
    for i in range(n - 1):
        if arrays["timeouts"][i]:
            continue
        obs_.append(arrays["observations"][i])
        next_.append(arrays["observations"][i + 1])
        done_.append(bool(arrays["terminals"][i]))
    np.testing.assert_array_equal(tr.observations, np.array(obs_))
    np.testing.assert_array_equal(tr.next_observations, np.array(next_))
    np.testing.assert_array_equal(tr.terminals.astype(bool), np.array(done_))


# ---- bad files -----------------------------------------------------------------------------


def _bad(tmp_path, mutate, name="hopper-medium"):
    arrays = mujoco_v0_arrays()
    mutate(arrays)
    path = write_h5(tmp_path / "bad.hdf5", arrays)
    with pytest.raises(DatasetFormatError) as exc:
        load_dataset(name, file=path)
    assert str(path) in str(exc.value)
    return str(exc.value)


def test_missing_key(tmp_path):
    msg = _bad(tmp_path, lambda a: a.pop("actions"))
    assert "missing required keys ['actions']" in msg


def test_wrong_obs_dims(tmp_path):
    msg = _bad(tmp_path, lambda a: None, name="halfcheetah-medium")
    assert "observations have 11 dims, the task expects 17" in msg


def test_wrong_act_dims(tmp_path):
    def m(a):
        a["actions"] = np.zeros((12, 5), np.float32)

    assert "actions have 5 dims, the task expects 3" in _bad(tmp_path, m)


def test_mismatched_lengths(tmp_path):
    def m(a):
        a["rewards"] = a["rewards"][:-2]

    assert "different row counts" in _bad(tmp_path, m)


def test_nan_values(tmp_path):
    def m(a):
        a["observations"][5, 2] = np.nan

    msg = _bad(tmp_path, m)
    assert "NaN/inf" in msg and "'observations'" in msg and "[5]" in msg


def test_actions_outside_the_action_space(tmp_path):
    def m(a):
        a["actions"] = np.clip(a["actions"], -1, 1)
        a["actions"][3, 1] = 3.0  # e.g. actions scaled by 3: every learner squashes into [-1, 1]

    msg = _bad(tmp_path, m)
    assert "1 rows hold actions outside hopper-medium's action space [-1, 1]" in msg and "first rows: [3]" in msg


def test_actions_at_the_bound_after_float32_rounding_are_taken(tmp_path):
    arrays = mujoco_v0_arrays()
    arrays["actions"] = np.clip(arrays["actions"], -1, 1).astype(np.float32)
    arrays["actions"][0, 0] = np.float32(1.0000001)
    assert load_dataset("hopper-medium", file=write_h5(tmp_path / "edge.hdf5", arrays)).transitions.act_dim == 3


def test_inf_reward(tmp_path):
    def m(a):
        a["rewards"] = a["rewards"].copy()
        a["rewards"][1] = np.inf

    assert "'rewards' holds 1 NaN/inf" in _bad(tmp_path, m)


def test_bad_flag_values(tmp_path):
    def m(a):
        t = a["terminals"].astype(np.float32)
        t[2] = 2.0
        a["terminals"] = t

    assert "'terminals' must hold only 0/1" in _bad(tmp_path, m)


def test_bad_reward_shape(tmp_path):
    def m(a):
        a["rewards"] = np.zeros((12, 2), np.float32)

    assert "'rewards' has shape (12, 2)" in _bad(tmp_path, m)


def test_too_few_rows(tmp_path):
    path = write_h5(tmp_path / "one.hdf5", {k: v[:1] for k, v in mujoco_v0_arrays().items()})
    with pytest.raises(DatasetFormatError, match="at least 2"):
        load_dataset("hopper-medium", file=path)


def test_truncated_file(tmp_path):
    rng = np.random.default_rng(0)
    n = 5000
    arrays = {
        "observations": rng.standard_normal((n, 11)).astype(np.float32),
        "actions": rng.standard_normal((n, 3)).astype(np.float32),
        "rewards": rng.standard_normal(n).astype(np.float32),
        "terminals": np.zeros(n, bool),
        "timeouts": np.zeros(n, bool),
    }
    full = write_h5(tmp_path / "full.hdf5", arrays, compression=None)
    data = full.read_bytes()
    cut = tmp_path / "hopper_medium.hdf5"
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(DatasetFormatError) as exc:
        load_dataset("hopper-medium", file=cut)
    assert str(cut) in str(exc.value)
    assert "truncated" in str(exc.value)


def test_not_hdf5(tmp_path):
    p = tmp_path / "hopper_medium.hdf5"
    p.write_text("<html>404 Not Found</html>")
    with pytest.raises(DatasetFormatError, match=r"not an HDF5 file.*HTML"):
        load_dataset("hopper-medium", file=p)


def test_empty_file(tmp_path):
    p = tmp_path / "hopper_medium.hdf5"
    p.write_bytes(b"")
    with pytest.raises(DatasetFormatError, match="empty"):
        load_dataset("hopper-medium", file=p)


# ---- Minari -----------------------------------------------------------------------------------


def test_minari_layout(tmp_path, monkeypatch):
    from tests.data_helpers import write_minari

    for var in ("CABI_DATASET_DIR", "D4RL_DATASET_DIR", "CABI_REBUILT_DIR"):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    write_minari(tmp_path / "minari", version=1, episodes=(2, 2))
    write_minari(tmp_path / "minari", version=2, episodes=(5, 3))
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    ds = load_dataset("door-human", download=False)
    assert ds.source == "minari" and "human-v2" in str(ds.path)
    tr = ds.transitions
    assert len(tr) == 8  # every step is a transition (Minari keeps the final observation)
    assert tr.terminals.sum() == 1 and tr.extras["timeouts"].sum() == 1
    np.testing.assert_allclose(ds.episode_returns, [5.0, 3.0])
    info = describe(ds)
    assert info["source"] == "minari" and info["episodes"] == 2


# ---- CLI ------------------------------------------------------------------------------------------


def _cli(*args):
    return subprocess.run(
        [sys.executable, "-m", "cabi_core.datasets", *args], capture_output=True, text=True, timeout=120
    )


def test_cli_info_synthetic_and_bad(tmp_path):
    good = write_h5(tmp_path / "door-v0_demos_clipped.hdf5", adroit_human_arrays())
    bad = tmp_path / "bad.hdf5"
    bad.write_text("nope")
    res = _cli("info", "door-human", "--file", str(good))
    assert res.returncode == 0, res.stderr
    info = json.loads(res.stdout)
    assert (info["transitions"], info["terminals"], info["timeouts"]) == (10, 1, 2)
    assert info["id"] == "door-human-v0" and info["source"] == "d4rl-file"
    assert (info["obs_dim"], info["act_dim"]) == (39, 28)
    for key in ("path", "episodes", "return", "reward"):
        assert key in info
    res = _cli("info", "door-human", "--file", str(bad))
    assert res.returncode == 2 and str(bad) in res.stderr and "not an HDF5 file" in res.stderr
    res = _cli("info", "door-human", "--dataset-dir", str(tmp_path / "empty"), "--no-download")
    assert res.returncode == 2 and "not found" in res.stderr and "Tried" in res.stderr


def test_real_door_human(shared_dir):
    d = shared_dir / "data" / "d4rl"
    if not (d / "door-v0_demos_clipped.hdf5").is_file():
        pytest.skip("door-human file not in shared data")
    res = _cli("info", "door-human", "--dataset-dir", str(d))
    assert res.returncode == 0, res.stderr
    info = json.loads(res.stdout)
    assert info["transitions"] == 6703 and info["terminals"] == 24
    assert info["rows"] == 6729 and info["timeouts"] == 25
    assert info["episodes_split_at_terminals_only"] == 25
    assert info["return_split_at_terminals_only"]["mean"] == pytest.approx(795.7, abs=0.05)


def test_riskworld_random_is_generated():
    pytest.importorskip("cabi_core.datasets.riskworld")
    ds = load_dataset("riskworld-random", seed=0)
    assert ds.source == "generated" and ds.path is None
    assert len(ds.transitions) == 10_000 and ds.spec.obs_dim == ds.transitions.obs_dim
    assert np.isclose(ds.episode_returns.sum(), ds.transitions.rewards.sum(), atol=1e-3)
    info = describe(ds)
    assert info["source"] == "generated" and info["transitions"] == 10_000


def test_a_file_without_usable_transitions_is_refused_with_the_count(tmp_path, capsys):
    from cabi_core.datasets import load_file
    from cabi_core.datasets.__main__ import main as datasets_main
    from cabi_core.datasets.errors import DatasetFormatError
    from cabi_core.datasets.registry import get_spec
    from tests.data_helpers import mujoco_v0_arrays, write_h5

    arrays = mujoco_v0_arrays()
    arrays["timeouts"][:] = True  # every row ends by time: none has a next observation
    arrays["terminals"][:] = False
    path = write_h5(tmp_path / "hopper_medium.hdf5", arrays)
    with pytest.raises(DatasetFormatError, match="0 usable transitions from 12 rows"):
        load_file(get_spec("hopper-medium"), path)
    assert datasets_main(["info", "hopper-medium", "--file", str(path)]) == 2  # info's exit code for bad data
    assert "0 usable transitions" in capsys.readouterr().err
