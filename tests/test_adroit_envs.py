"""Evaluation envs: horizons, D4RL's Adroit rewards, pen's end-on-drop, the door-human replay."""

import numpy as np
import pytest

from cabi_core.envs import make_env, resolve_task
from cabi_core.envs.adroit import d4rl_reward, pen_dropped, replay_demos


@pytest.mark.parametrize(
    "name,env_id,horizon,obs_dim",
    [
        ("pen", "AdroitHandPen-v1", 100, 45),
        ("door-human", "AdroitHandDoor-v1", 200, 39),
        ("hammer-expert-v0", "AdroitHandHammer-v1", 200, 46),
        ("relocate", "AdroitHandRelocate-v1", 200, 39),
        ("hopper-medium", "Hopper-v4", 1000, 11),
        ("HalfCheetah-v4", "HalfCheetah-v4", 1000, 17),
        ("walker2d", "Walker2d-v4", 1000, 17),
    ],
)
def test_make_env_ids_and_horizons(name, env_id, horizon, obs_dim):
    env = make_env(name, seed=0)
    assert env.spec.id == env_id and env.spec.max_episode_steps == horizon
    obs, _ = env.reset(seed=1)
    assert obs.shape == (obs_dim,)
    env.close()


def test_resolve_task_errors():
    assert resolve_task("walker2d-medium-replay-v0") == "walker2d"
    with pytest.raises(ValueError, match="unknown task"):
        resolve_task("cartpole")


def _palm_target_distance(task, u):
    palm = u.data.site_xpos[u.grasp_site_id if task == "door" else u.S_grasp_site_id]
    other = u.data.site_xpos[u.handle_site_id] if task == "door" else u.data.xpos[u.obj_body_id]
    return float(np.linalg.norm(palm - other))


@pytest.mark.parametrize("task", ["door", "hammer", "relocate", "pen"])
def test_d4rl_reward_vs_gymnasium(task):
    """gymnasium-robotics 1.4.2 adds +0.1·distance where D4RL subtracts it; pen agrees."""
    env = make_env(task, seed=0)
    rng = np.random.default_rng(0)
    for _ in range(15):
        _, r, term, _, info = env.step(rng.uniform(-1, 1, env.action_space.shape))
        assert r == pytest.approx(d4rl_reward(task, env))
        if task == "pen":
            assert r == pytest.approx(info["env_reward"])
        else:
            expected = info["env_reward"] - 0.2 * _palm_target_distance(task, env.unwrapped)
            assert r == pytest.approx(expected, abs=1e-9)
        if term:
            break
    env.close()


def test_pen_ends_when_dropped():
    env = make_env("pen", seed=0)
    rng = np.random.default_rng(0)
    for t in range(100):  # noqa: B007 - t is read after the loop
        _, r, term, trunc, info = env.step(rng.uniform(-1, 1, 24))
        if term:
            break
    assert term and not trunc and t < 99
    assert info["pen_dropped"] and pen_dropped(env)
    assert env.unwrapped.data.xpos[env.unwrapped.obj_body_id][2] < 0.075
    assert r < -3  # D4RL's −5 drop penalty is in the reward


def test_pen_not_ended_while_held():
    env = make_env("pen", seed=0)
    _, _, term, _, _ = env.step(np.zeros(24))
    assert not term and not pen_dropped(env)


def test_pen_episode_is_100_steps_when_not_dropped():
    env = make_env("pen", seed=0)
    u = env.unwrapped
    steps = 0
    trunc = term = False
    while not (term or trunc):
        # keep the pen aloft by resetting its pose each step: only the time limit can end it
        qpos, qvel = u.data.qpos.copy(), u.data.qvel.copy()
        qpos[-6:] = 0.0
        qvel[-6:] = 0.0
        u.set_state(qpos, qvel)
        _, _, term, trunc, _ = env.step(np.zeros(24))
        steps += 1
    assert trunc and not term and steps == 100


def test_door_human_replay_short(shared_dir):
    """The first demos of D4RL's door-human replayed from infos/qpos, qvel reproduce its rewards."""
    from cabi_core.datasets.d4rl import read_d4rl_file

    path = shared_dir / "data" / "d4rl" / "door-v0_demos_clipped.hdf5"
    if not path.is_file():
        pytest.skip("door-human file not in shared data")
    res = replay_demos(read_d4rl_file(path), "door", max_demos=3)
    np.testing.assert_allclose(res.onestep_returns, res.file_returns, rtol=1e-3)
    np.testing.assert_allclose(res.replay_returns, res.file_returns, rtol=0.05)


@pytest.mark.slow
def test_door_human_replay_all_25(shared_dir):
    from cabi_core.datasets.d4rl import read_d4rl_file

    path = shared_dir / "data" / "d4rl" / "door-v0_demos_clipped.hdf5"
    if not path.is_file():
        pytest.skip("door-human file not in shared data")
    res = replay_demos(read_d4rl_file(path), "door")
    assert len(res.file_returns) == 25
    assert res.file_returns.mean() == pytest.approx(795.66, abs=0.05)
    assert res.onestep_returns.mean() == pytest.approx(res.file_returns.mean(), rel=0.01)
    assert res.replay_returns.mean() == pytest.approx(res.file_returns.mean(), rel=0.02)
    # per demo: one-step replays within 1% (a float32 state can flip a bonus threshold once)
    np.testing.assert_allclose(res.onestep_returns, res.file_returns, rtol=0.011)


@pytest.mark.parametrize("task,policy", [("pen", "pen-dapg.npz"), ("hammer", "hammer-dapg.npz")])
def test_replay_of_rebuilt_files_with_full_state(tmp_path, shared_dir, task, policy):
    """Rebuilt Adroit files record the whole env state, so every task replays exactly."""
    from cabi_core.datasets.d4rl import read_d4rl_file
    from cabi_core.datasets.rebuilding.recipes import rebuild

    pol = shared_dir / "policies" / policy
    if not pol.is_file():
        pytest.skip(f"{policy} missing")
    res = rebuild(f"{task}-expert", policy=pol, steps=get_horizon(task), out=tmp_path)
    r = replay_demos(read_d4rl_file(res.path), task)
    np.testing.assert_allclose(r.onestep_returns, r.file_returns, rtol=1e-4)


def get_horizon(task):
    from cabi_core.datasets.registry import get_spec

    return get_spec(f"{task}-expert").horizon


def test_replay_cli(shared_dir):
    import json
    import subprocess
    import sys

    d = shared_dir / "data" / "d4rl"
    if not (d / "door-v0_demos_clipped.hdf5").is_file():
        pytest.skip("door-human missing")
    res = subprocess.run(
        [
            sys.executable,
            "-m",
            "cabi_core.datasets",
            "replay",
            "door-human",
            "--dataset-dir",
            str(d),
            "--max-demos",
            "1",
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert res.returncode == 0, res.stderr
    out = json.loads(res.stdout)
    assert out["demos"] == 1 and out["one_step_returns"][0] == pytest.approx(out["file_returns"][0], rel=1e-3)
    bad = subprocess.run(
        [sys.executable, "-m", "cabi_core.datasets", "replay", "hopper-medium"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert bad.returncode == 2 and "Adroit" in bad.stderr


NOTICE_PROBE = """
import builtins, sys
printed = []
builtins.print = lambda *args, **kwargs: printed.append(" ".join(map(str, args)))  # as log_prints does
from cabi_core.envs.adroit import make_adroit_env
make_adroit_env("door").close()
sys.stdout.write(repr(printed))
"""


def test_the_reward_notice_of_gymnasium_robotics_is_not_printed():
    """gymnasium-robotics prints a notice about the Adroit envs' changed reward when imported;
    a Prefect run with log_prints turns every print into a log line, so each Adroit cell logged
    it. The rewards here are D4RL's, recomputed, so the notice is dropped before the import."""
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-c", NOTICE_PROBE], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert "reward functions were updated" not in out.stdout, out.stdout
