"""mlp-policy/1 loader: the formula, both squashes, both std kinds, bad files, the shared policies."""

import json

import numpy as np
import pytest

from cabi_core.datasets.rebuilding.behaviour_policies import PolicyFormatError, load_policy, save_policy
from cabi_core.datasets.registry import get_spec


def _write(path, meta, arrays):
    np.savez(path, meta=np.array(json.dumps(meta)), **arrays)
    return path


def _arrays(rng, obs=4, hid=5, act=2, head=False, out=False):
    a = {
        "obs_shift": rng.standard_normal(obs).astype(np.float32),
        "obs_scale": rng.uniform(0.5, 2, obs).astype(np.float32),
        "W0": rng.standard_normal((hid, obs)).astype(np.float32),
        "b0": rng.standard_normal(hid).astype(np.float32),
        "W1": rng.standard_normal((hid, hid)).astype(np.float32),
        "b1": rng.standard_normal(hid).astype(np.float32),
        "W_mean": rng.standard_normal((act, hid)).astype(np.float32),
        "b_mean": rng.standard_normal(act).astype(np.float32),
    }
    if head:
        a["W_log_std"] = rng.standard_normal((act, hid)).astype(np.float32) * 10
        a["b_log_std"] = rng.standard_normal(act).astype(np.float32)
    else:
        a["log_std"] = np.full(act, -1.0, np.float32)
    if out:
        a["out_scale"] = np.full(act, 2.0, np.float32)
        a["out_shift"] = np.full(act, 0.1, np.float32)
    return a


@pytest.mark.parametrize("activation,squash,obs_clip,out", [("relu", "tanh", None, False), ("tanh", "clip", 0.5, True)])
def test_mean_action_formula(tmp_path, activation, squash, obs_clip, out):
    rng = np.random.default_rng(0)
    a = _arrays(rng, out=out)
    meta = {
        "format": "mlp-policy/1",
        "task": "x",
        "env_id": "X-v0",
        "activation": activation,
        "squash": squash,
        "obs_clip": obs_clip,
    }
    p = load_policy(_write(tmp_path / "p.npz", meta, a))
    obs = rng.standard_normal(4) * 3
    f = (lambda v: np.maximum(v, 0)) if activation == "relu" else np.tanh
    x = (obs - a["obs_shift"]) / a["obs_scale"]
    if obs_clip:
        x = np.clip(x, -obs_clip, obs_clip)
    h = f(a["W1"] @ f(a["W0"] @ x + a["b0"]) + a["b1"])
    mean = a["W_mean"] @ h + a["b_mean"]
    if out:
        mean = mean * 2.0 + 0.1
    want = np.tanh(mean) if squash == "tanh" else np.clip(mean, -1, 1)
    np.testing.assert_allclose(p.mean_action(obs), want, rtol=1e-5, atol=1e-6)
    batch = p.mean_action(np.stack([obs, obs]))
    assert batch.shape == (2, 2)
    s = p.sample(obs, np.random.default_rng(1))
    assert s.shape == (2,) and np.all(np.abs(s) <= 1)
    assert (p.obs_dim, p.act_dim, p.task, p.env_id) == (4, 2, "x", "X-v0")


def test_state_dependent_std_is_clamped(tmp_path):
    rng = np.random.default_rng(0)
    meta = {"format": "mlp-policy/1", "activation": "relu", "squash": "tanh", "log_std_range": [-3.0, 0.5]}
    p = load_policy(_write(tmp_path / "p.npz", meta, _arrays(rng, head=True)))
    _, log_std = p.mean_and_log_std(rng.standard_normal((50, 4)) * 5)
    assert log_std.min() >= -3.0 and log_std.max() <= 0.5
    assert np.isclose(log_std.min(), -3.0) or np.isclose(log_std.max(), 0.5)


def test_sampling_noise_scale(tmp_path):
    rng = np.random.default_rng(0)
    a = _arrays(rng)
    a["W_mean"][:] = 0
    a["b_mean"][:] = 0
    a["log_std"] = np.log(np.array([0.1, 0.2], np.float32))
    meta = {"format": "mlp-policy/1", "activation": "relu", "squash": "clip"}
    p = load_policy(_write(tmp_path / "p.npz", meta, a))
    s = p.sample(np.zeros((20000, 4)), np.random.default_rng(0))
    np.testing.assert_allclose(s.std(0), [0.1, 0.2], rtol=0.05)


def test_save_load_roundtrip(tmp_path):
    rng = np.random.default_rng(0)
    meta = {"format": "mlp-policy/1", "activation": "tanh", "squash": "clip", "task": "door"}
    p = load_policy(_write(tmp_path / "p.npz", meta, _arrays(rng, out=True)))
    q = load_policy(save_policy(tmp_path / "q.npz", p))
    obs = rng.standard_normal((3, 4))
    np.testing.assert_allclose(p.mean_action(obs), q.mean_action(obs), rtol=1e-6)
    assert q.task == "door"


@pytest.mark.parametrize(
    "mutate,match",
    [
        (lambda m, a: m.update(format="other/2"), "format is 'other/2'"),
        (lambda m, a: a.pop("W_mean"), "missing array 'W_mean'"),
        (lambda m, a: a.update(W1=np.zeros((5, 3), np.float32)), "layer 1"),
        (lambda m, a: a.pop("log_std"), "needs 'log_std'"),
        (lambda m, a: m.update(activation="gelu"), "unknown activation"),
    ],
)
def test_bad_policy_files(tmp_path, mutate, match):
    rng = np.random.default_rng(0)
    meta = {"format": "mlp-policy/1", "activation": "relu", "squash": "tanh"}
    a = _arrays(rng)
    mutate(meta, a)
    with pytest.raises(PolicyFormatError, match=match):
        load_policy(_write(tmp_path / "p.npz", meta, a))


def test_not_npz_and_no_meta(tmp_path):
    (tmp_path / "x.npz").write_text("hello")
    with pytest.raises(PolicyFormatError):
        load_policy(tmp_path / "x.npz")
    np.savez(tmp_path / "y.npz", W0=np.zeros(3))
    with pytest.raises(PolicyFormatError, match="no 'meta'"):
        load_policy(tmp_path / "y.npz")


def test_pickled_npz_refused(tmp_path):
    np.save(tmp_path / "obj.npy", np.array([{"a": 1}], dtype=object), allow_pickle=True)
    import zipfile

    with zipfile.ZipFile(tmp_path / "z.npz", "w") as z:
        z.write(tmp_path / "obj.npy", "meta.npy")
    with pytest.raises(PolicyFormatError):
        load_policy(tmp_path / "z.npz")


def test_shared_policies_load_with_registry_dims(shared_dir):
    files = sorted((shared_dir / "policies").glob("*.npz"))
    if not files:
        pytest.skip("no shared policies")
    for f in files:
        p = load_policy(f)
        spec = get_spec(f"{p.task}-expert")
        assert (p.obs_dim, p.act_dim) == (spec.obs_dim, spec.act_dim), f
        assert p.env_id == spec.env_id


def test_hopper_tqc_scores_like_its_readme(shared_dir):
    from cabi_core.datasets.rebuilding.behaviour_policies import evaluate_policy
    from cabi_core.envs import make_env

    path = shared_dir / "policies" / "hopper-tqc.npz"
    if not path.is_file():
        pytest.skip("hopper-tqc.npz missing")
    r = evaluate_policy(load_policy(path), make_env("hopper"), episodes=1, deterministic=True)
    assert r[0] > 2500  # README: 3412 ± 412 with the mean action
