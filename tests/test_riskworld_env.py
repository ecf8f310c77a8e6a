"""RiskWorld's rules at their boundaries (appendix A plus our documented readings)."""

import numpy as np
import pytest

from cabi_core.datasets.riskworld import collect_random_dataset
from cabi_core.envs import riskworld as rw


def step(state, action, **cfg):
    nxt, rew, done = rw.true_step(np.array([state]), np.array([action]), rw.RiskWorldConfig(**cfg))
    return nxt[0], float(rew[0]), bool(done[0])


def test_move_by_action_in_open_space():
    nxt, rew, done = step([-1.0, 1.0], [0.3, -0.2])
    np.testing.assert_allclose(nxt, [-0.7, 0.8], atol=1e-6)
    assert rew == 0.0 and not done


def test_actions_are_clipped_to_the_box():
    nxt, _, _ = step([-1.0, 1.0], [2.0, -2.0])
    np.testing.assert_allclose(nxt, [-0.5, 0.5], atol=1e-6)


def test_cannot_leave_domain_clip_and_stay():
    nxt, _, _ = step([1.4, -1.3], [0.5, -0.5])
    np.testing.assert_allclose(nxt, [1.5, -1.5], atol=1e-6)  # clipped onto the edge
    nxt, _, _ = step([1.4, -1.3], [0.5, -0.5], boundary="stay")
    np.testing.assert_allclose(nxt, [1.4, -1.3], atol=1e-6)  # refused move


def test_danger_disc_is_open_and_terminal():
    _, rew, done = step([0.0, -0.9], [0.0, 0.45])  # lands at distance 0.45 < 0.5
    assert rew == -3.0 and done
    _, rew, done = step([0.0, -1.0], [0.0, 0.5])  # lands exactly on the rim: outside
    assert rew == 0.0 and not done


def test_goal_reward_inside_goal_disc_only():
    _, rew, done = step([1.0, 1.0], [0.2, 0.2])  # distance to (1.5,1.5) = 0.42
    assert rew == 1.0 and not done
    _, rew, _ = step([0.5, 0.5], [0.1, 0.1])  # distance 0.85 > 0.8
    assert rew == 0.0


def test_reward_on_current_state_setting():
    # From inside the goal, stepping out: "next" pays 0, "current" pays +1.
    assert step([1.2, 1.2], [-0.5, -0.5])[1] == 0.0
    assert step([1.2, 1.2], [-0.5, -0.5], reward_on="current")[1] == 1.0
    # From outside danger into it: "current" does not end the episode.
    assert step([0.0, -0.9], [0.0, 0.45], reward_on="current")[2] is False


def test_region_predicates_on_points():
    assert rw.in_goal(np.array([1.5, 1.5])) and not rw.in_goal(np.array([1.6, 1.6]))  # outside D
    assert rw.inside_domain(np.array([1.5, -1.5])) and not rw.inside_domain(np.array([1.51, 0.0]))


def test_start_states_uniform_in_quarter_disc():
    starts = rw.sample_start(np.random.default_rng(0), 20_000)
    dist = np.linalg.norm(starts - rw.START_CORNER, axis=1)
    assert (dist <= 1.0 + 1e-6).all() and (starts < 0).all() and (starts >= -1.5).all()
    # Uniform in area: P(dist < 0.5) = 0.25.
    assert abs((dist < 0.5).mean() - 0.25) < 0.015


def test_episode_truncates_at_300_steps():
    env = rw.RiskWorldEnv()
    env.reset(seed=0, options={"state": [-1.5, 1.5]})
    for t in range(300):
        _, _, terminated, truncated, _ = env.step(np.array([-0.5, 0.5]))  # pushes into the corner
        assert not terminated
        assert truncated == (t == 299)


def test_random_dataset_shapes_and_consistency():
    data = collect_random_dataset(3000, seed=1)
    assert len(data) == 3000 and data.obs_dim == 2 and data.act_dim == 2
    nxt, rew, done = rw.true_step(data.observations, data.actions)
    np.testing.assert_allclose(data.next_observations, nxt, atol=1e-6)
    np.testing.assert_allclose(data.rewards, rew)
    np.testing.assert_array_equal(data.terminals, done.astype(np.float32))
    # After a terminal the next row starts a new episode from D1.
    after = np.flatnonzero(data.terminals[:-1]) + 1
    assert (np.linalg.norm(data.observations[after] - rw.START_CORNER, axis=1) <= 1.0 + 1e-6).all()


def test_reference_returns_match_constants():
    random_ret, expert_ret = rw.reference_returns(200, 0)
    assert random_ret == pytest.approx(rw.RISKWORLD_REF_MIN, abs=1e-6)
    assert expert_ret == pytest.approx(rw.RISKWORLD_REF_MAX, abs=1e-6)
    assert expert_ret > 280  # the scripted path reaches D3 within a few steps and stays
